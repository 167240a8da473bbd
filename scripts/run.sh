#!/usr/bin/env bash
# Runs the simulator (or any subcommand: `bash scripts/run.sh lasa list`), installing the
# system packages first if they are missing.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/impedance-lfd-target}"
bash scripts/install-deps.sh
exec cargo run --release --quiet -- "$@"
