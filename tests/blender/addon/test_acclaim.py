"""ASF/AMC through libmab into an armature: the armature plays exactly the library's own
forward kinematics of the take; the ABI sees the rig in metres, y up."""

import bpy
import numpy as np

from conftest import import_clip, require_data
from mab_repair import acclaim, core, keyio, native, rig, rotations


def test_acclaim_armature_plays_the_library_positions(lib):
    amc = require_data("cmu/subjects/16/16_11.amc")
    obj = acclaim.import_acclaim(amc)
    motion = native.Motion(amc)
    take = keyio.Take(obj, obj.animation_data.action)
    skel = rig.Skeleton(obj, take.names, take.parents)
    core.ensure_units(bpy.context.scene, obj)
    assert obj.mab.metres_per_unit == 1.0 and obj.mab.fps == 120.0
    with native.Skeleton(core.abi_skeleton(skel, 1.0)) as handle:
        ours = core.point_positions(skel, take, handle, 1.0).astype(np.float64)
        names = handle.point_names
    # The file's ASF points are the root, then each bone's end (a Blender bone's tail): on the
    # armature, a leaf bone's end point, else the origin of a child (ASF children start there).
    def end_of(j):
        n = take.names[j]
        if f"{n}_end" in names:
            return names.index(f"{n}_end")
        return names.index(take.names[skel.children(j)[0]])

    asf_points = [names.index(take.names[0])] + [end_of(j) for j in range(1, len(take.names))]
    ours = ours[:, asf_points]
    assert ours.shape == motion.positions.shape
    assert np.abs(ours - motion.positions).max() < 1e-5
    bpy.context.scene.frame_set(101)
    blender = np.array([list(obj.pose.bones[n].tail) for n in take.names[1:]])
    tails = rotations.rotate(rotations.conjugate(core.Z_UP_TO_Y_UP), ours[100, 1:])
    assert np.abs(blender - tails).max() < 1e-5


def test_abi_skeleton_is_metres_and_y_up(lib):
    obj = import_clip(require_data("cmu/bvh/08_01_1.bvh"))
    take = core.read_take(obj)
    skel = rig.Skeleton(obj, take.names, take.parents)
    core.ensure_units(bpy.context.scene, obj, skel)
    mpu = obj.mab.metres_per_unit
    with native.Skeleton(core.abi_skeleton(skel, mpu)) as handle:
        pos = core.point_positions(skel, take, handle, mpu)
        names = handle.point_names
    head, foot = pos[:, names.index("Head")], pos[:, names.index("LeftFoot")]
    # Standing upright: the head well above the feet along +y, about a body height apart.
    assert (head[:, 1] - foot[:, 1]).min() > 1.0
    assert 1.2 < float(np.median(head[:, 1] - foot[:, 1])) < 2.0
