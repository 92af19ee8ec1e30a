"""Shared set-up of the add-on's tests: they run inside real Blender (the bpy 5.0.1 and 4.2 LTS
wheels, or Debian's Blender 3.4 through run_pytest.py), reset to factory settings per test.

MAB_REQUIRE_LIBRARY=1 (set by scripts/test_blender.sh) turns "libmab not built" from a skip
into a failure, so CI cannot pass without exercising the library.
"""

import json
import os
import shutil
import sys
import tempfile

# Before bpy is imported: keep Blender from writing into the user's ~/.config/blender.
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="mab-addon-tests-"))

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))
ADDON_PARENT = os.path.join(REPO, "addon")
FIXTURES = os.path.join(REPO, "blend_fixtures")
# The committed fixtures: cgspeed BVH in both namings (Euler curves), and CMU ASF/AMC
# (quaternion curves).
FIXTURE_NAMES = ["walk_08_01", "max_131_01", "acclaim_16_11"]
if ADDON_PARENT not in sys.path:
    sys.path.insert(0, ADDON_PARENT)

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import mab_repair  # noqa: E402
from mab_repair import compat, keyio, native, rig  # noqa: E402


def data_dir():
    return os.environ.get("MAB_DATA") or os.path.join(os.path.dirname(REPO), "shared", "data")


def require_data(rel):
    path = os.path.join(data_dir(), rel)
    if not os.path.isfile(path):
        if os.environ.get("MAB_REQUIRE_DATA") == "1":
            pytest.fail(f"{path} is missing (MAB_REQUIRE_DATA=1)")
        pytest.skip(f"{path} not present")
    return path


def ensure_registered():
    if not hasattr(bpy.types.Object, "mab"):
        try:
            mab_repair.register()
        except ValueError:
            mab_repair.unregister()
            mab_repair.register()


@pytest.fixture(autouse=True)
def factory():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ensure_registered()
    yield


@pytest.fixture
def lib():
    if not native.available():
        message = native.load_error()
        if os.environ.get("MAB_REQUIRE_LIBRARY") == "1":
            pytest.fail(message)
        pytest.skip(message)
    return native.library()


def truth_record(name):
    with open(os.path.join(FIXTURES, f"{name}.json")) as f:
        return json.load(f)


def open_fixture(name, tmp_path):
    """Open a copy of a committed fixture (tests never write the committed file)."""
    src = os.path.join(FIXTURES, f"{name}.blend")
    dst = os.path.join(str(tmp_path), f"{name}.blend")
    shutil.copyfile(src, dst)
    bpy.ops.wm.open_mainfile(filepath=dst)
    ensure_registered()
    obj = bpy.data.objects[name]
    bpy.context.view_layer.objects.active = obj
    return obj, truth_record(name)


def import_clip(path):
    result = compat.import_bvh(path, update_scene_fps=True, update_scene_duration=True)
    assert "FINISHED" in result
    obj = bpy.context.active_object
    assert obj is not None and obj.type == "ARMATURE"
    return obj


def mark_truth_ranges(obj, record):
    from mab_repair import core

    obj.mab.ranges.clear()
    for r in record["ranges"]:
        core.add_range(obj, r["bone"], r["scene_frame_start"], r["scene_frame_end"], "manual")


def bone_heads(obj, take):
    """Bone heads (T, J, 3) in armature units (z up) of a take on obj's rig, by libmab's
    forward kinematics of its keys (mab_skeleton_positions): each bone's origin point."""
    from mab_repair import core, rotations

    skel = rig.Skeleton(obj, take.names, take.parents)
    with native.Skeleton(core.abi_skeleton(skel, 1.0)) as handle:
        pos = core.point_positions(skel, take, handle, 1.0).astype(np.float64)
        origins = [handle.point_names.index(n) for n in take.names]
    return rotations.rotate(rotations.conjugate(core.Z_UP_TO_Y_UP), pos[:, origins])


def positions(obj, action):
    """Bone heads (T, J, 3) in armature units for `action` on obj's rig (bone_heads), the take
    and its rest skeleton."""
    take = keyio.Take(obj, action)
    return bone_heads(obj, take), take, rig.Skeleton(obj, take.names, take.parents)


def curve_arrays(obj, action):
    """{(data_path, index): (co, type)} of every curve, as float32/int32 arrays."""
    out = {}
    for fc in compat.fcurves(obj, action):
        n = len(fc.keyframe_points)
        co = np.empty(2 * n, dtype=np.float32)
        kt = np.empty(n, dtype=np.int32)
        fc.keyframe_points.foreach_get("co", co)
        fc.keyframe_points.foreach_get("type", kt)
        out[(fc.data_path, fc.array_index)] = (co, kt)
    return out
