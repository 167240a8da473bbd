#!/usr/bin/env bash
# The test command: installs system packages if missing, then runs every test of the
# workspace in the project's single (release) profile.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/impedance-lfd-target}"
bash scripts/install-deps.sh
cargo test --release --workspace "$@"
