#!/usr/bin/env bash
# Does a run's memory stay flat? Runs a procedure on the simulator (by default issue 31's: the thesis on an
# 8-unit fixture, 20 s dwells, time scale 20), samples the process's resident memory every PERIOD seconds,
# and prints the peak, the start-up level and the slope after start-up in MB per hour of table time (wall
# time × the time scale). A measurement, not part of CI: about 2 min on 2 cores at the defaults.
#
#   scripts/run-memory.sh                                   # the defaults
#   BIN=/tmp/old/ratectl scripts/run-memory.sh              # another build, for a comparison in the same run
#   UNITS=1 DWELL=100 scripts/run-memory.sh                 # one IMU, long dwells
#   OUT=/tmp/mem scripts/run-memory.sh                      # keep the samples (rss.csv) and the run's output
set -euo pipefail
cd "$(dirname "$0")/.."
PROCEDURE=${PROCEDURE:-thesis}
UNITS=${UNITS:-8}
SCALE=${SCALE:-20}
DWELL=${DWELL:-20}
PERIOD=${PERIOD:-2}
SEED=${SEED:-1}
OUT=${OUT:-$(mktemp -d /tmp/ratectl-run-memory.XXXXXX)}
mkdir -p "$OUT"
if [ -z "${BIN:-}" ]; then
    cargo build --release -q -p ratectl
    BIN=target/release/ratectl
fi
units=()
[ "$UNITS" -gt 1 ] && units=(--sim-units "$UNITS")
"$BIN" run "$PROCEDURE" --sim "${units[@]}" --time-scale "$SCALE" --dwell-s "$DWELL" --seed "$SEED" \
    --record "$OUT/run.mcap" --json >"$OUT/run.json" 2>"$OUT/run.err" &
pid=$!
start=$(date +%s.%N)
echo "t_s,rss_kb" >"$OUT/rss.csv"
while kill -0 "$pid" 2>/dev/null; do
    rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || true)
    [ -n "$rss" ] && echo "$(awk -v a="$(date +%s.%N)" -v b="$start" 'BEGIN { print a - b }'),$rss" >>"$OUT/rss.csv"
    sleep "$PERIOD"
done
if ! wait "$pid"; then
    echo "the run failed; see $OUT/run.err" >&2
    tail -5 "$OUT/run.err" >&2
    exit 1
fi
python3 - "$OUT/rss.csv" "$SCALE" <<'EOF'
import csv, sys
rows = [(float(r["t_s"]), int(r["rss_kb"]) / 1024) for r in csv.DictReader(open(sys.argv[1]))]
scale = float(sys.argv[2])
if len(rows) < 6:
    sys.exit(f"only {len(rows)} memory samples: run longer (DWELL) or sample faster (PERIOD)")
# Start-up: the first tenth of the run (the simulator, the links and the recorder come up).
body = rows[len(rows) // 10:]
n = len(body)
mt = sum(t for t, _ in body) / n
mm = sum(m for _, m in body) / n
slope = sum((t - mt) * (m - mm) for t, m in body) / sum((t - mt) ** 2 for t, _ in body)
print(f"samples {len(rows)} over {rows[-1][0]:.0f} s wall ({rows[-1][0] * scale / 3600:.2f} h of table time)")
print(f"resident memory: after start-up {body[0][1]:.1f} MB, peak {max(m for _, m in rows):.1f} MB, "
      f"end {rows[-1][1]:.1f} MB")
print(f"slope after start-up: {slope * 3600 / scale:.2f} MB per hour of table time")
EOF
echo "samples and output: $OUT"
