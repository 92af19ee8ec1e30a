#!/usr/bin/env bash
# Runs every test of the project: the Rust workspace (in release: the numeric code is ~30x
# slower in debug) and the cross-checks against real Blender (bpy 5.0.1 venv, made by
# scripts/setup_bpy.sh when missing). Reads real data from ../shared/data (or $MAB_DATA).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
"$root/scripts/setup_bpy.sh"
export MAB_BPY_PYTHON="${MAB_BPY_PYTHON:-$root/.venv-bpy50/bin/python}"
export MAB_REQUIRE_BPY=1
cargo test --workspace --profile test-release "$@"
