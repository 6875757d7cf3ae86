#!/usr/bin/env bash
# Procedure time on the simulator: runs the thesis procedure, then compares the recording's simulated
# duration with the schedule model (`procedure plan`'s prediction) and the physical minimum (dwells plus
# time-optimal moves under the table limits). Simulated time throughout. A benchmark, not part of CI.
#
#   scripts/bench-procedure-time.sh                 # thesis at time scale 50, seed 1
#   K=10 scripts/bench-procedure-time.sh            # another time scale (the controller's latency is wall
#                                                   # time, so it costs K times as many samples)
#   PROCEDURE=six-position STEPS=1 scripts/bench-procedure-time.sh   # another procedure, per-step rows
set -euo pipefail
cd "$(dirname "$0")/.."
K=${K:-50}
SEED=${SEED:-1}
PROCEDURE=${PROCEDURE:-thesis}
OUT=${OUT:-$(mktemp -d /tmp/ratectl-bench-time.XXXXXX)}
cargo build --release -q -p ratectl
rec="$OUT/$PROCEDURE-k$K-seed$SEED.mcap"
target/release/ratectl run "$PROCEDURE" --sim --time-scale "$K" --seed "$SEED" --record "$rec" >"$OUT/run.txt" 2>"$OUT/run.log"
extra=()
if [ -n "${STEPS:-}" ]; then extra+=(--steps); fi
if [ -n "${JSON:-}" ]; then extra+=(--json); fi
target/release/ratectl bench procedure-time --recording "$rec" "${extra[@]}"
echo "recording: $rec"
