#!/usr/bin/env bash
# Runs the Blender add-on's tests (tests/blender/addon) on every supported Blender:
#   bpy 5.0.1 (.venv-bpy50), bpy 4.2 LTS (.venv-bpy42), Debian's Blender 3.4 (`blender -b`),
# then the real-window checks on 3.4 under Xvfb (undo, and a screenshot of the panel).
# Installs what is missing first (scripts/setup_blender.sh) and builds libmab if needed.
#
# Environment:
#   MAB_DATA              real data (default <repo>/../shared/data)
#   MAB_LIBRARY           libmab to test against (default: built here, see MAB_CARGO_PROFILE)
#   MAB_BIN               the mab binary to compare Detect with (default: built here likewise)
#   MAB_CARGO_PROFILE     cargo profile to build libmab with (default test-release, which the
#                         workspace tests already built; `release` for the shipped one)
#   MAB_BLENDER_VERSIONS  which to run, any of "50 42 34 window" (default all)
#   extra arguments go to pytest
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

"$root/scripts/setup_blender.sh"

profile="${MAB_CARGO_PROFILE:-test-release}"
if [ -z "${MAB_LIBRARY:-}" ]; then
    cargo build --profile "$profile" -p mab-ffi
    export MAB_LIBRARY="$root/target/$profile/libmab.so"
fi
# The mab binary: test_detect.py holds the add-on's Detect to `mab repair --detect`.
if [ -z "${MAB_BIN:-}" ]; then
    cargo build --profile "$profile" -p mab-cli
    export MAB_BIN="$root/target/$profile/mab"
fi
# The zips as a user installs them (test_package.py installs them in each Blender).
export MAB_ADDON_DIST="$root/target/addon-test"
MAB_CARGO_PROFILE="$profile" "$root/scripts/build_addon.sh" "$MAB_ADDON_DIST"
export MAB_REQUIRE_LIBRARY=1 MAB_REQUIRE_PACKAGE=1 MAB_REQUIRE_DATA=1
export MAB_DATA="${MAB_DATA:-$root/../shared/data}"
versions="${MAB_BLENDER_VERSIONS:-50 42 34 window}"
suite="$root/tests/blender/addon"
status=0

run() {
    local label="$1"
    shift
    echo "== Blender add-on tests: $label"
    # Each run gets its own user folder, so nothing reaches ~/.config/blender.
    if BLENDER_USER_RESOURCES="$(mktemp -d)" "$@"; then
        echo "== $label: passed"
    else
        echo "== $label: FAILED"
        status=1
    fi
}

for v in $versions; do
    case "$v" in
        50|42)
            run "bpy ${v:0:1}.${v:1}" "$root/.venv-bpy$v/bin/python" "$suite/run_pytest.py" \
                "$suite" -q -p no:cacheprovider "$@" ;;
        34)
            run "Blender 3.4 (blender -b)" blender -b --factory-startup --python-exit-code 1 \
                --python "$suite/run_pytest.py" -- "$suite" -q -p no:cacheprovider "$@" ;;
        window)
            run "Blender 3.4 in a window (Xvfb)" "$root/tests/blender/addon/window/run.sh" ;;
        *)
            echo "test_blender.sh: unknown version '$v' (use 50 42 34 window)" >&2
            exit 2 ;;
    esac
done
exit "$status"
