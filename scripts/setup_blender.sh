#!/usr/bin/env bash
# Installs the Blenders the add-on is tested on (BLENDER_NOTES.md):
#   - Debian's Blender 3.4 (`blender` on PATH) with numpy and pytest for its system Python,
#     and Xvfb with Mesa's software OpenGL for the checks that need a real window;
#   - bpy 4.2 LTS from PyPI in <repo>/.venv-bpy42 (with pytest);
#   - bpy 5.0.1 in <repo>/.venv-bpy50, made by scripts/setup_bpy.sh (pytest added here).
#
# Idempotent: whatever is already in place is left alone.
#
# Environment:
#   MAB_SKIP_APT=1        do not touch apt (Blender 3.4 must then already be installed)
#   MAB_BPY42_VERSION     bpy 4.2 LTS version (default 4.2.23)
#   PYTHON311             the Python 3.11 the venvs are built from (default python3.11)
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
python="${PYTHON311:-python3.11}"
bpy42="${MAB_BPY42_VERSION:-4.2.23}"

have_blender34() {
    command -v blender >/dev/null 2>&1 && command -v xvfb-run >/dev/null 2>&1 \
        && /usr/bin/python3 -c 'import numpy, pytest' >/dev/null 2>&1
}

if ! have_blender34; then
    if [ "${MAB_SKIP_APT:-0}" = 1 ]; then
        echo "setup_blender.sh: blender (with python3-numpy, python3-pytest) missing and MAB_SKIP_APT=1" >&2
        exit 1
    fi
    if [ "$(id -u)" != 0 ]; then
        sudo=sudo
    else
        sudo=
    fi
    $sudo apt-get update -qq
    # dpkg lists every one of Blender's ~200 dependencies: keep that out of CI's log.
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends \
        blender python3-numpy python3-pytest xvfb xauth libgl1-mesa-dri >"${TMPDIR:-/tmp}/mab-apt-blender.log" 2>&1 \
        || { cat "${TMPDIR:-/tmp}/mab-apt-blender.log" >&2; exit 1; }
fi
echo "setup_blender.sh: $(blender --version 2>/dev/null | head -n 1)"

# The 5.0.1 venv is the one the FK cross-checks use: made by its own script.
"$repo/scripts/setup_bpy.sh"

# The 4.2 venv. setup_bpy.sh compares `bpy.app.version_string`, which reads "4.2.23 LTS" on an
# LTS wheel and so never matches; compare the numeric version here instead.
venv42="$repo/.venv-bpy42"
numeric_version() {
    BLENDER_USER_RESOURCES="${TMPDIR:-/tmp}/mab-bpy-setup-resources" "$1/bin/python" -c \
        'import bpy; print(".".join(map(str, bpy.app.version)))' 2>/dev/null | tail -n 1
}
numpy_below_2() {
    "$1/bin/python" -c 'import numpy, sys; sys.exit(int(numpy.__version__.split(".")[0]) >= 2)' 2>/dev/null
}
if [ "$(numeric_version "$venv42" || true)" != "$bpy42" ] || ! numpy_below_2 "$venv42"; then
    [ -x "$venv42/bin/python" ] || "$python" -m venv "$venv42"
    "$venv42/bin/python" -m pip install --quiet --upgrade pip
    # Blender 4.2 itself ships numpy 1.26; the wheel's unpinned dependency would pull numpy 2.
    "$venv42/bin/python" -m pip install --quiet "bpy==$bpy42" "numpy<2"
    got="$(numeric_version "$venv42" || true)"
    if [ "$got" != "$bpy42" ]; then
        echo "setup_blender.sh: bpy $bpy42 did not import from $venv42 (got '${got:-nothing}')" >&2
        exit 1
    fi
fi
echo "setup_blender.sh: $venv42 has bpy $bpy42"

for venv in "$repo/.venv-bpy50" "$repo/.venv-bpy42"; do
    if ! "$venv/bin/python" -c 'import pytest' >/dev/null 2>&1; then
        "$venv/bin/python" -m pip install --quiet pytest
    fi
done
echo "setup_blender.sh: ready (blender 3.4, .venv-bpy42, .venv-bpy50)"
