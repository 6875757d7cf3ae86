#!/usr/bin/env bash
# File-to-result speed of the noise analysis: `ratectl allan --csv` end to end against pandas `read_csv` plus
# allantools `oadev` on the same file, in the same run, with the results compared. Installs pandas,
# allantools and numpy into a private venv; none is a dependency of the project.
#
#   scripts/bench-analysis.sh              # 2 million rows, 6 channels at 1 kHz (about 150 MB of CSV)
#   ROWS=200000 scripts/bench-analysis.sh  # a quicker look
set -euo pipefail
cd "$(dirname "$0")/.."
ROWS=${ROWS:-2000000}
VENV=${VENV:-/tmp/ratectl-bench-venv}
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
"$VENV/bin/pip" install -q allantools numpy pandas
cargo build --release -q -p ratectl
"$VENV/bin/python" scripts/bench_analysis.py --rows "$ROWS" --ratectl target/release/ratectl
