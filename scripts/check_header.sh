#!/usr/bin/env bash
# Regenerates cbindings/mab.h from native/mab-ffi with cbindgen and fails if it differs from
# the committed header (CI). With --write, updates the header instead.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
mode="--check"
if [ "${1:-}" = "--write" ]; then mode=""; fi
cargo run --quiet --profile test-release -p mab-abi-tests --bin mab-header -- $mode
