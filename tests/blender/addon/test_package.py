"""The built zips install the way a user installs them and load libmab from their own lib/:
the extension zip in 4.2+ (Install from Disk), the legacy zip in 3.x (Install add-on). Runs
when scripts/build_addon.sh has built them (target/addon/, or $MAB_ADDON_DIST); in a fresh
Blender process, since this one already has the add-on registered from the source tree."""

import glob
import json
import os
import subprocess
import sys

import bpy
import pytest

from conftest import REPO

DIST = os.environ.get("MAB_ADDON_DIST") or os.path.join(REPO, "target", "addon")

SCRIPT = r'''
import json, os, sys
import bpy
zip_path, out = sys.argv[-2], sys.argv[-1]
bpy.ops.wm.read_factory_settings(use_empty=True)
if bpy.app.version >= (4, 2, 0):
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                             enable_on_install=True)
    module = "bl_ext.user_default.mab_repair"
else:
    bpy.ops.preferences.addon_install(filepath=zip_path)
    bpy.ops.preferences.addon_enable(module="mab_repair")
    module = "mab_repair"
native = sys.modules[module + ".native"]
info = {
    "module": module,
    "panel": hasattr(bpy.types, "MAB_PT_VIEW3D_main") and hasattr(bpy.types, "MAB_PT_GRAPH_main"),
    "library": native.library_path() if native.available() else native.load_error(),
    "package_dir": os.path.dirname(sys.modules[module].__file__),
    "models_dir": sys.modules[module + ".models"].user_models_dir(),
}
with open(out, "w") as f:
    json.dump(info, f)
'''


def _zip(kind):
    found = sorted(glob.glob(os.path.join(DIST, f"mab_repair-*-{kind}.zip")))
    if not found:
        if os.environ.get("MAB_REQUIRE_PACKAGE") == "1":
            pytest.fail(f"no {kind} zip in {DIST} (scripts/build_addon.sh)")
        pytest.skip(f"no {kind} zip in {DIST}: run scripts/build_addon.sh")
    return found[-1]


def test_zip_installs_and_loads_its_own_library(tmp_path):
    kind = "extension" if bpy.app.version >= (4, 2, 0) else "legacy"
    zip_path = _zip(kind)
    script = tmp_path / "install.py"
    script.write_text(SCRIPT)
    out = tmp_path / "info.json"
    env = dict(os.environ)
    env.pop("MAB_LIBRARY", None)  # the installed add-on must find its own lib/
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "user")
    binary = bpy.app.binary_path or ""
    if os.path.basename(binary).startswith("blender"):
        cmd = [binary, "-b", "--factory-startup", "--python-exit-code", "1", "--python",
               str(script), "--", zip_path, str(out)]
    else:
        cmd = [sys.executable, str(script), zip_path, str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    info = json.loads(out.read_text())
    assert info["panel"], info
    assert info["package_dir"].startswith(str(tmp_path / "user")), info
    assert info["library"] == os.path.join(info["package_dir"], "lib", "libmab.so"), info
    # Fine-tuned models go to the user's extension (4.2+) or config (3.x) folder, never into
    # the installed add-on.
    models = info["models_dir"]
    assert models.startswith(str(tmp_path / "user")), info
    assert not models.startswith(info["package_dir"]), info
    if kind == "extension":
        assert os.sep + "extensions" + os.sep in models, info
    else:
        assert os.sep + "config" + os.sep in models, info
