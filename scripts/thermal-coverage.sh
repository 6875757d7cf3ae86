#!/usr/bin/env bash
# Does the thermal model's σ cover the truth as often as it claims? Runs the example soak
# (procedures/examples/thermal-soak.toml) on the simulator for SEEDS seeds under each profile of
# scripts/thermal-coverage/ (the default coefficients, no temperature dependence, cubic terms), and pools
# the z of every parameter at every block temperature, z = (model − truth)/σ, from the run's
# `thermal.truth_comparison`. A statistics check, not part of CI: about a minute per run on 2 cores.
#
#   scripts/thermal-coverage.sh                     # 20 seeds × 3 profiles, two runs at a time
#   SEEDS=5 PROFILES=cubic scripts/thermal-coverage.sh
#   OUT=/tmp/cov scripts/thermal-coverage.sh        # keep the runs' JSON there; a second call re-uses them
#   python3 scripts/thermal_coverage.py /tmp/cov    # the figures again, from the runs kept
set -euo pipefail
cd "$(dirname "$0")/.."
SEEDS=${SEEDS:-20}
PROFILES=${PROFILES:-default constant cubic}
JOBS=${JOBS:-2}
K=${K:-200}
OUT=${OUT:-$(mktemp -d /tmp/ratectl-thermal-coverage.XXXXXX)}
mkdir -p "$OUT"
# BIN: a ratectl binary to use instead of building one (a copy keeps a long campaign from a rebuild).
if [ -z "${BIN:-}" ]; then
    cargo build --release -q -p ratectl
    BIN=target/release/ratectl
fi
one() {
    local profile=$1 seed=$2 json="$OUT/$1-seed$2.json"
    [ -s "$json" ] && return 0
    local rec="$OUT/$profile-seed$seed.mcap"
    if "$BIN" run procedures/examples/thermal-soak.toml --sim \
        --sim-profile "scripts/thermal-coverage/$profile.toml" --time-scale "$K" --seed "$seed" \
        --record "$rec" --no-progress --json >"$json.part" 2>"$OUT/$profile-seed$seed.log"; then
        mv "$json.part" "$json"
    else
        echo "run $profile seed $seed failed: $OUT/$profile-seed$seed.log" >&2
    fi
    rm -f "$rec" "${rec%.mcap}".report.* "${rec%.mcap}".thermal.*
}
export -f one
export OUT K BIN
for p in $PROFILES; do for s in $(seq 1 "$SEEDS"); do echo "$p $s"; done; done |
    xargs -P "$JOBS" -n 2 bash -c 'one "$0" "$1"'
python3 scripts/thermal_coverage.py "$OUT" $PROFILES
echo "runs: $OUT"
