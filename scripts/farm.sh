#!/usr/bin/env bash
# Repairs a whole folder of takes on Dask (farm/mab_farm; docs in README "Repair a whole shoot"):
#   scripts/farm.sh repair INPUT_DIR --out OUT_DIR [--method ...] [--detect | --ranges-dir DIR]
#       [--workers N] [--scheduler tcp://HOST:PORT] [--report R.json] [--html R.html] ...
#   scripts/farm.sh selftest [pytest args]   the farm's tests (run by scripts/test.sh)
#   scripts/farm.sh python ...               the farm venv's Python (e.g. for dask-worker)
#
# Creates <repo>/.venv-farm on first run (pinned dask[distributed], tqdm, pytest; the farm
# package itself runs from farm/ through PYTHONPATH, which local workers inherit). Builds
# target/release/mab if missing (or uses $MAB_BIN), and target/release/libmab.so when
# INPUT_DIR holds .blend takes (or uses $MAB_LIBRARY).
#
# Environment:
#   MAB_FARM_VENV   where the venv lives (default <repo>/.venv-farm)
#   MAB_FARM_PYTHON the Python it is built from (default python3; 3.10 or newer)
#   MAB_BIN         the mab binary;  MAB_LIBRARY  libmab for the add-on;  MAB_BLENDER  Blender
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${MAB_FARM_VENV:-$repo/.venv-farm}"
python="${MAB_FARM_PYTHON:-python3}"
# Keep in step with farm/pyproject.toml.
pins=("dask[distributed,diagnostics]==2026.11.0" "tqdm==4.70.2" "pytest==9.2.0")
stamp="$venv/.mab-farm-pins"

if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "${pins[*]}" ]; then
    echo "farm.sh: creating $venv (${pins[*]})" >&2
    "$python" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)' || {
        echo "farm.sh: $python is $("$python" -V 2>&1); the farm needs Python 3.10 or newer" >&2
        exit 1
    }
    [ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --upgrade pip
    "$venv/bin/python" -m pip install --quiet "${pins[@]}"
    echo "${pins[*]}" > "$stamp"
fi

export PYTHONPATH="$repo/farm${PYTHONPATH:+:$PYTHONPATH}"
cmd="${1:-}"
case "$cmd" in
    selftest)
        shift
        if [ -z "${MAB_BIN:-}" ]; then
            [ -x "$repo/target/test-release/mab" ] \
                || (cd "$repo" && cargo build --profile test-release -p mab-cli)
            export MAB_BIN="$repo/target/test-release/mab"
        fi
        if [ -z "${MAB_LIBRARY:-}" ]; then
            [ -f "$repo/target/test-release/libmab.so" ] \
                || (cd "$repo" && cargo build --profile test-release -p mab-ffi)
            export MAB_LIBRARY="$repo/target/test-release/libmab.so"
        fi
        export MAB_DATA="${MAB_DATA:-$repo/../shared/data}"
        exec "$venv/bin/python" -m pytest "$repo/farm/tests" -q -p no:cacheprovider "$@" ;;
    python)
        shift
        exec "$venv/bin/python" "$@" ;;
    repair)
        if [ -z "${MAB_BIN:-}" ] && [ ! -x "$repo/target/release/mab" ]; then
            echo "farm.sh: building target/release/mab" >&2
            (cd "$repo" && cargo build --release -p mab-cli)
        fi
        input="${2:-}"
        if [ -z "${MAB_LIBRARY:-}" ] && [ ! -f "$repo/target/release/libmab.so" ] \
            && [ -d "$input" ] && [ -n "$(find -L "$input" -iname '*.blend' -print -quit)" ]; then
            echo "farm.sh: building target/release/libmab.so for the .blend takes" >&2
            (cd "$repo" && cargo build --release -p mab-ffi)
        fi
        exec "$venv/bin/python" -m mab_farm "$@" ;;
    *)
        exec "$venv/bin/python" -m mab_farm "$@" ;;
esac
