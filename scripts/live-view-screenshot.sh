#!/usr/bin/env bash
# The README's picture of the live view (docs/src/images/live-view.png): a simulated thesis run served with
# --foxglove, received by Foxglove's client library (tests/foxglove/live-view-page.mjs), drawn as the shipped
# layout's panels in an HTML page, and photographed by headless Chromium. Needs Node and npm, and Chromium
# (Debian's `chromium`, installed here if missing). Not part of CI.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v chromium >/dev/null || { apt-get install -y chromium || { apt-get update && apt-get install -y chromium; }; }
[ -d tests/foxglove/node_modules/@foxglove/ws-protocol ] || npm ci --prefix tests/foxglove --no-audit --no-fund
cargo build --release -p ratectl
target="${CARGO_TARGET_DIR:-target}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$target/release/ratectl" run thesis --sim --time-scale 20 --foxglove 127.0.0.1:0 --no-progress \
    --record "$tmp/run.mcap" 2> "$tmp/log" > /dev/null &
run=$!
for _ in $(seq 100); do grep -q "ws://" "$tmp/log" 2>/dev/null && break; sleep 0.1; done
url=$(grep -o "ws://127.0.0.1:[0-9]*" "$tmp/log" | head -1)
node tests/foxglove/live-view-page.mjs "$url" "$tmp/page.html"
wait "$run"
mkdir -p docs/src/images
chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking \
    --disable-component-update --disable-sync --user-data-dir="$tmp/chrome" --hide-scrollbars \
    --window-size=1320,960 --screenshot=docs/src/images/live-view.png "file://$tmp/page.html"
echo "wrote docs/src/images/live-view.png"
