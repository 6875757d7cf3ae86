#!/usr/bin/env bash
# Speed benchmark of the overlapping Allan deviation: ratectl against allantools' oadev on the same data, in
# the same run. Installs allantools (and numpy) into a private venv; neither is a dependency of the project.
#
#   scripts/bench-allan.sh            # 6 channels × 10^7 samples at 1 kHz, octave τ
#   N=1000000 scripts/bench-allan.sh  # a quicker look
set -euo pipefail
cd "$(dirname "$0")/.."
N=${N:-10000000}
VENV=${VENV:-/tmp/ratectl-bench-venv}
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
"$VENV/bin/pip" install -q allantools numpy
cargo build --release -q -p ratectl
"$VENV/bin/python" scripts/bench_allan.py --samples "$N" --channels 6 --ratectl target/release/ratectl
