#!/usr/bin/env bash
# Runs every test of the project:
#   1. the Rust workspace in release (the numeric code is ~30x slower in debug): readers,
#      kinematics (incl. the cross-check against Blender's BVH importer in bpy 5.0.1), fillers,
#      the network, the CLI, and the ABI tests (libloading, ctypes, the C example under valgrind);
#   2. the Blender add-on's tests on bpy 5.0.1, bpy 4.2 LTS and Debian's Blender 3.4;
#   3. the farm batch (scripts/farm.sh selftest: a real 2-worker Dask LocalCluster).
# Installs what is missing first (the bpy venvs, Debian's Blender, the farm's venv). Reads real data from
# ../shared/data (or $MAB_DATA). Extra arguments go to `cargo test`.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
"$root/scripts/setup_bpy.sh"
export MAB_BPY_PYTHON="${MAB_BPY_PYTHON:-$root/.venv-bpy50/bin/python}"
export MAB_REQUIRE_BPY=1
cargo test --workspace --profile test-release "$@"
"$root/scripts/test_blender.sh"
"$root/scripts/farm.sh" selftest
