#!/usr/bin/env bash
# Runs every cargo-fuzz target for a bounded time, one at a time, and prints executions and crashes.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET]      (default 60; FUZZ_TARGETS="t1 t2" for only those)
#
# Needs cargo-fuzz (`cargo install cargo-fuzz`) and a nightly toolchain (`rustup toolchain install nightly`);
# without nightly it falls back to RUSTC_BOOTSTRAP=1 on the default toolchain. Each target starts from its
# seed corpus in fuzz/corpus/<target>/ (committed) and grows a working corpus in fuzz/target/corpus/<target>/
# (ignored). Crash and timeout inputs land in fuzz/artifacts/<target>/; reproduce one with
#   cargo +nightly fuzz run <target> fuzz/artifacts/<target>/<file>
# Exit status: 0 when no target crashed, 1 when any did, 2 on a usage or build error. Not run by CI.
set -euo pipefail

secs="${1:-60}"
if ! [[ "$secs" =~ ^[0-9]+$ ]] || [ "$secs" -lt 1 ]; then
    echo "usage: $0 [SECONDS_PER_TARGET]   (a whole number ≥ 1, got '$secs')" >&2
    exit 2
fi
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root/fuzz"

if ! cargo fuzz --version >/dev/null 2>&1; then
    echo "cargo-fuzz is not installed: cargo install cargo-fuzz" >&2
    exit 2
fi
if rustup toolchain list 2>/dev/null | grep -q '^nightly'; then
    fuzz=(cargo +nightly fuzz)
else
    echo "no nightly toolchain: using RUSTC_BOOTSTRAP=1 on the default one" >&2
    export RUSTC_BOOTSTRAP=1
    fuzz=(cargo fuzz)
fi

targets=(acl_reply sim_acl_command sim_vendor_command bridge_decoder stim300_decoder xsens_decoder vectornav_decoder
    kvh_decoder epson_decoder procedure_toml csv_import can_frames dbc_text)
# FUZZ_TARGETS="a b" runs only those.
[ -n "${FUZZ_TARGETS:-}" ] && read -r -a targets <<< "$FUZZ_TARGETS"
"${fuzz[@]}" build -O >&2 || { echo "fuzz build failed" >&2; exit 2; }

logs="$root/fuzz/target/fuzz-logs"
mkdir -p "$logs"
declare -A execs crashes
failed=0
for t in "${targets[@]}"; do
    work="$root/fuzz/target/corpus/$t"
    mkdir -p "$work" "$root/fuzz/artifacts/$t"
    echo "== $t: ${secs} s" >&2
    log="$logs/$t.log"
    # One process, one target at a time (the machine is shared). A crash stops the run, so the table counts
    # at most one crash per target per run; -timeout makes a hang (> 10 s per input) a crash.
    # A dictionary of the format's words and awkward numbers, where the target has one.
    dict=()
    [ -f "$root/fuzz/dict/$t.dict" ] && dict=(-dict="$root/fuzz/dict/$t.dict")
    set +e
    "${fuzz[@]}" run -O "$t" "$work" "$root/fuzz/corpus/$t" -- "${dict[@]}" \
        -max_total_time="$secs" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 >"$log" 2>&1
    rc=$?
    set -e
    execs[$t]="$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)"
    # libFuzzer stops at the first crash, hang or out-of-memory input and exits non-zero.
    n=0
    [ "$rc" -ne 0 ] && n=1
    crashes[$t]=$n
    if [ "$n" -ne 0 ]; then
        failed=1
        echo "   $t crashed: see $log and fuzz/artifacts/$t/" >&2
        grep -m3 -E 'panicked at|ERROR: libFuzzer|Test unit written' "$log" >&2 || true
    fi
done

printf '%-18s %14s %8s\n' target executions crashes
for t in "${targets[@]}"; do
    printf '%-18s %14s %8s\n' "$t" "${execs[$t]:-?}" "${crashes[$t]}"
done
exit "$failed"
