#!/usr/bin/env bash
# Regenerates the book's command reference, docs/src/reference/commands.md, from the clap definitions of the
# ratectl binary (its hidden `command-reference` subcommand). Run it after changing a command, an option or a
# help text: tests/tests/docs.rs fails while the committed file differs from what the binary prints.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p ratectl
target="${CARGO_TARGET_DIR:-target}"
out=docs/src/reference/commands.md
mkdir -p "$(dirname "$out")"
"$target/release/ratectl" command-reference > "$out.tmp"
mv "$out.tmp" "$out"
echo "wrote $out ($(wc -l < "$out") lines)"
