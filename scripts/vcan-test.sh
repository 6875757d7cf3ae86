#!/usr/bin/env bash
# Runs the CAN integration tests (the `#[ignore]`d tests of tests/tests/<target>.rs that need a CAN interface)
# on virtual CAN.
#
#   scripts/vcan-test.sh [TARGET]... [-- TEST-ARGS...]      (default target: can)
#
# e.g. `scripts/vcan-test.sh can vcan_smoke`, or `scripts/vcan-test.sh vcan_smoke -- our_driver` for one test.
# Where this machine can create vcan0 itself (root and a kernel with CAN: `ip link add dev vcan0 type vcan`
# works), the tests run here, natively. Otherwise (the build and CI machines: their kernel has no CAN) the
# test binaries are built here and run in a qemu VM with vcan0 and vcan1, through scripts/vcan-vm.sh.
# Either way each target runs as `<test binary> --ignored --test-threads=1 TEST-ARGS` with RATECTL_VCAN=vcan0
# (and RATECTL_VCAN1=vcan1 in the VM), from tests/ as cargo test would. Exit status: 0 when every target
# passed, 1 when one failed, 2 on a usage or build error, 125 when the VM did not finish.
set -euo pipefail

targets=()
while [ $# -gt 0 ]; do
    case "$1" in
        --)
            shift
            break
            ;;
        -*)
            echo "usage: $0 [TARGET]... [-- TEST-ARGS...]   (unknown option $1)" >&2
            exit 2
            ;;
        *)
            targets+=("$1")
            shift
            ;;
    esac
done
[ ${#targets[@]} -gt 0 ] || targets=(can)
test_args=(--ignored --test-threads=1 "$@")
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
for t in "${targets[@]}"; do
    [ -f "tests/tests/$t.rs" ] || { echo "vcan-test: no test target $t (tests/tests/$t.rs)" >&2; exit 2; }
done

# A native vcan0: one that exists already, or one we may create (and then remove).
native=0
created=0
if ip link show vcan0 >/dev/null 2>&1; then
    native=1
elif { modprobe vcan 2>/dev/null || true; ip link add dev vcan0 type vcan 2>/dev/null; }; then
    native=1
    created=1
fi
if [ "$native" = 1 ]; then
    trap '[ "$created" = 1 ] && ip link del dev vcan0' EXIT
    ip link set vcan0 mtu 72 && ip link set up vcan0 || {
        echo "vcan-test: cannot set vcan0 up with mtu 72 (CAN FD)" >&2
        exit 2
    }
    echo "vcan-test: running on this machine's vcan0" >&2
    cargo build --release --workspace --bins --tests || exit 2
    rc=0
    for t in "${targets[@]}"; do
        RATECTL_VCAN=vcan0 cargo test --release -p ratectl-tests --test "$t" -- "${test_args[@]}" || rc=1
    done
    exit "$rc"
fi

echo "vcan-test: this kernel has no vcan: running the tests in a qemu VM (scripts/vcan-vm.sh)" >&2
# One build of the workspace's binaries (the tests run them from beside their own executable) and its test
# executables, with the features `cargo test --release --workspace` unifies: built apart, or with `-p`, cargo
# resolves features differently and builds much of the workspace again.
cargo build --release --workspace --bins --tests --message-format=json-render-diagnostics \
    >"$root/target/vcan-build.json" || exit 2
# executables bin|test: the built executables of that kind, one a line.
executables() {
    python3 - "$1" "$root/target/vcan-build.json" <<'PY'
import json, sys
kind, path = sys.argv[1], sys.argv[2]
for line in open(path):
    m = json.loads(line)
    if m.get("reason") != "compiler-artifact" or not m.get("executable"):
        continue
    is_test = m["profile"]["test"]
    if (kind == "test") == is_test and (kind == "test" or "bin" in m["target"]["kind"]):
        print(m["executable"])
PY
}
files=()
while read -r exe; do files+=(--files "$exe"); done < <(executables bin | sort -u)
cmd='rc=0'
for t in "${targets[@]}"; do
    exe="$(executables test | grep "/deps/$t-[0-9a-f]*$" || true)"
    [ -n "$exe" ] || { echo "vcan-test: cargo built no executable for test target $t" >&2; exit 2; }
    files+=(--files "$exe")
    cmd+="; echo \"vcan-test: $t\"; $(printf '%q ' "$exe" "${test_args[@]}") || rc=1"
done
cmd+='; exit $rc'
# The sources too: tests read their fixtures through CARGO_MANIFEST_DIR, and the procedures by path.
for d in tests procedures; do files+=(--files "$root/$d"); done
exec "$root/scripts/vcan-vm.sh" "${files[@]}" --cwd "$root/tests" -- bash -c "$cmd"
