#!/usr/bin/env bash
# The test command of the README: installs what the tests need on a fresh machine, builds, and runs every
# test. Needs only the Rust toolchain, Python and Debian's package manager to start with.
set -euo pipefail
cd "$(dirname "$0")/.."

# The official MCAP readers, which the recording tests read our files back with.
if ! python3 -c 'import mcap, mcap_ros2' 2>/dev/null; then
    python3 -m pip install --quiet 'mcap>=1.1' 'mcap-ros2-support>=0.5'
fi

# pymodbus, the independent Modbus client the chamber interop test drives the simulated chamber with.
if ! python3 -c 'import pymodbus' 2>/dev/null; then
    python3 -m pip install --quiet 'pymodbus>=3.6'
fi

# Eclipse Cyclone DDS (its Python package, with the C library in its wheel), the independent DDS publisher that
# tests/tests/ros2.rs feeds `--imu ros2:///…` from; ratectl itself reads DDS with RustDDS (pure Rust).
if ! python3 -c 'import cyclonedds.domain' 2>/dev/null; then
    python3 -m pip install --quiet 'cyclonedds>=0.10'
fi

# PyYAML, a YAML 1.1 reader as kalibr's own, which the kalibr imu.yaml test loads ratectl's files with.
if ! python3 -c 'import yaml' 2>/dev/null; then
    python3 -m pip install --quiet 'PyYAML>=5.1'
fi

# tmux, which the TUI's end-to-end tests drive `ratectl tui` under (they fail without it).
if ! command -v tmux >/dev/null; then
    apt-get install -y tmux || { apt-get update && apt-get install -y tmux; }
fi

# libiio's own clients (iio_info, iio_readdev) and server (iiod), which the IIO tests read the simulator with
# and serve a made-up sysfs tree through (tests/tests/iio.rs); ratectl itself needs no libiio.
if ! command -v iio_info >/dev/null || ! command -v iiod >/dev/null; then
    apt-get install -y libiio-utils iiod || { apt-get update && apt-get install -y libiio-utils iiod; }
fi

# Node.js and Foxglove's own client library (@foxglove/ws-protocol, @foxglove/cdr, pinned by
# tests/foxglove/package-lock.json), which tests/tests/foxglove.rs reads the live view (`--foxglove`) with.
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
    apt-get install -y nodejs npm || { apt-get update && apt-get install -y nodejs npm; }
fi
if [ ! -d tests/foxglove/node_modules/@foxglove/ws-protocol ]; then
    npm ci --prefix tests/foxglove --no-audit --no-fund
fi

# A TrueType font, which the plots' text is drawn with (ratectl looks for DejaVu Sans or $RATECTL_FONT).
if [ ! -e /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] && [ -z "${RATECTL_FONT:-}" ]; then
    apt-get install -y fonts-dejavu-core || { apt-get update && apt-get install -y fonts-dejavu-core; }
fi

# --- Results database: a local PostgreSQL for its tests (results/tests, tests/tests/db_cli.rs) ---------------
# Installs Debian's PostgreSQL if missing, starts the cluster, creates the test role and database, and prints
# `export RATECTL_TEST_POSTGRES_URL=...`, which the PostgreSQL tests read (they fail without it). A URL already
# set (another server) is kept.
if [ -z "${RATECTL_TEST_POSTGRES_URL:-}" ]; then
    pg_env=$(scripts/postgres-test-db.sh) # an assignment, so that set -e stops here if the script fails
    eval "$pg_env"
fi
export RATECTL_TEST_POSTGRES_URL
# ---------------------------------------------------------------------------------------------------------------

# The recordings crate is a file format: it takes only the plain types of ratectl-drivers (default-features =
# false), none of its transports. A transport crate in its tree means a feature leaked back in.
recordings_tree=$(cargo tree -p ratectl-recordings -e normal --prefix none)
for transport in tokio-serial serialport socketcan tokio-modbus can-dbc spidev gpiocdev; do
    if grep -q "^$transport v" <<<"$recordings_tree"; then
        echo "ratectl-recordings depends on the transport crate $transport (cargo tree -p ratectl-recordings -i $transport)" >&2
        exit 1
    fi
done

# The hardware build of ratectl has no simulator: the `sim` feature (default) is what brings sim-table in.
if cargo tree -p ratectl --no-default-features -e normal --prefix none | grep -q "^sim-table v"; then
    echo "ratectl --no-default-features depends on sim-table (cargo tree -p ratectl --no-default-features -i sim-table)" >&2
    exit 1
fi
cargo check --release -p ratectl --no-default-features

# The end-to-end tests run the real binaries, so build them first. With the test targets in the same build, so
# that the binaries get the features the tests' dev-dependencies unify in (jsonschema's regex features, for one)
# and `cargo test` then finds every crate built: built apart, each half rebuilds what the other built.
cargo build --release --workspace --bins --tests
# Every test binary, three at a time (most wait on the simulator's clock, not the CPU): what `cargo test
# --release --workspace` runs, in about half the time. Each binary's output is printed whole as it ends.
# `iio` runs alone: the thesis through iiod lost samples once under that load (a gap its test catches; see
# CHANGELOG), which is issue 26's to mend, not a reason to let the others wait.
scripts/run-tests.py --jobs "${RATECTL_TEST_JOBS:-3}" --alone iio --release --workspace

# The CAN tests need a kernel with vcan: natively where this machine has one, else in a qemu VM (a few minutes;
# installs qemu, busybox, cpio, can-utils and a Debian kernel on first use). See docs/src/development/vcan.md.
scripts/vcan-test.sh can vcan_smoke discover
