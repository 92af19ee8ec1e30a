#!/usr/bin/env bash
# Creates <repo>/.venv-bpy50: Python 3.11 with Blender's own `bpy` module (5.0.1), used by the
# Blender cross-checks (tests/blender/, native/mab-motion/tests/blender_fk.rs).
#
# Idempotent: a venv that already imports the pinned bpy is left alone. The wheel is about
# 375 MB and installs to about 970 MB.
#
# Environment:
#   MAB_BPY_VERSION  bpy version to install (default 5.0.1)
#   MAB_BPY_VENV     where to create the venv (default <repo>/.venv-bpy50)
#   PYTHON311        the Python 3.11 interpreter to build it from (default: python3.11 on PATH)
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
version="${MAB_BPY_VERSION:-5.0.1}"
venv="${MAB_BPY_VENV:-$repo/.venv-bpy50}"
python="${PYTHON311:-python3.11}"

# bpy is only published for one Python minor version per release (cp311 for 4.2 to 5.0).
if ! command -v "$python" >/dev/null 2>&1; then
    echo "setup_bpy.sh: $python not found; bpy $version needs Python 3.11 (set PYTHON311)" >&2
    exit 1
fi
if ! "$python" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)'; then
    echo "setup_bpy.sh: $python is $("$python" -V 2>&1), bpy $version needs Python 3.11" >&2
    exit 1
fi

installed_version() {
    # bpy writes to the user config folder on import unless told otherwise.
    BLENDER_USER_RESOURCES="${TMPDIR:-/tmp}/mab-bpy-setup-resources" \
        "$venv/bin/python" -c 'import bpy; print(bpy.app.version_string)' 2>/dev/null | tail -n 1
}

if [ -x "$venv/bin/python" ]; then
    have="$(installed_version || true)"
    if [ "$have" = "$version" ]; then
        echo "setup_bpy.sh: $venv already has bpy $have"
        exit 0
    fi
    echo "setup_bpy.sh: $venv has bpy '${have:-none}', installing $version"
else
    "$python" -m venv "$venv"
fi

"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install "bpy==$version"

have="$(installed_version || true)"
if [ "$have" != "$version" ]; then
    echo "setup_bpy.sh: bpy did not import from $venv (got '${have:-nothing}')" >&2
    exit 1
fi
echo "setup_bpy.sh: $venv ready, bpy $have"
