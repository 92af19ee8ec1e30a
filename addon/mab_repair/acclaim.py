"""ASF/AMC (Acclaim, CMU's own format) into an armature with an action, through libmab's reader:
Blender has no importer for it.

The library gives the skeleton in metres, y up, each joint with its rest orientation (the ASF
`axis`) and its end (the bone's direction times its length), and per frame each joint's
rotation relative to that orientation. A Blender bone's rest frame is fixed by its head, tail
and roll instead, so each rotation is carried over by the change of frame E = B^-1 A (B the
bone's matrix_local rotation, A the ASF axis, both in armature space): q_blender = E q E^-1.
"""

import os

import numpy as np

import bpy
from mathutils import Quaternion, Vector

from . import compat, native, rotations

# The library's y-up space into Blender's z-up one: (x, y, z) -> (x, -z, y).
Y_UP_TO_Z_UP = rotations.from_axis(0, np.pi / 2)
ROOT_TAIL_M = 0.1


def import_acclaim(amc_path, asf_path=None, name=None):
    """Make an armature object (and its action) from an AMC take; returns the object."""
    motion = native.Motion(amc_path, asf_path)
    name = name or os.path.splitext(os.path.basename(amc_path))[0]
    J = len(motion.names)
    off = rotations.rotate(Y_UP_TO_Z_UP, motion.offsets.astype(np.float64))
    ends = rotations.rotate(Y_UP_TO_Z_UP, motion.ends.astype(np.float64))
    axes = rotations.multiply(Y_UP_TO_Z_UP, rotations.normalize(motion.orientations))
    heads = np.zeros((J, 3))
    for j, p in enumerate(motion.parents):
        heads[j] = off[j] if p < 0 else heads[p] + off[j]

    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    ebones = []
    for j, bone_name in enumerate(motion.names):
        eb = arm.edit_bones.new(bone_name)
        head = Vector(heads[j])
        end = Vector(ends[j])
        if end.length < 1e-6:
            # No end (the root, or a zero-length bone): a short tail along the joint's y axis.
            end = Quaternion(axes[j]) @ Vector((0.0, ROOT_TAIL_M, 0.0))
        eb.head = head
        eb.tail = head + end
        # The roll that brings the bone's z axis closest to the joint's own z axis.
        eb.align_roll(Quaternion(axes[j]) @ Vector((0.0, 0.0, 1.0)))
        p = motion.parents[j]
        if p >= 0:
            eb.parent = ebones[p]
        ebones.append(eb)
    bpy.ops.object.mode_set(mode="OBJECT")

    rest = np.array([rotations.from_matrix(np.array(arm.bones[n].matrix_local.to_3x3()))
                     for n in motion.names])
    # E = B^-1 A per joint, then q_b = E q E^-1 for every frame at once.
    change = rotations.multiply(rotations.conjugate(rest), axes)
    q = rotations.normalize(motion.rotations.astype(np.float64))
    qb = rotations.multiply(rotations.multiply(change[None], q), rotations.conjugate(change)[None])
    # Root location: its displacement, taken in the root bone's rest frame.
    d = rotations.rotate(Y_UP_TO_Z_UP, motion.translations.astype(np.float64))
    loc = rotations.rotate(rotations.conjugate(rest[0]), d)

    action = bpy.data.actions.new(name)
    compat.assign_action(obj, action)
    T = qb.shape[0]
    frames = np.arange(1, T + 1, dtype=np.float32)
    for j, bone_name in enumerate(motion.names):
        pb = obj.pose.bones[bone_name]
        pb.rotation_mode = "QUATERNION"
        base = f'pose.bones["{bpy.utils.escape_identifier(bone_name)}"].'
        channels = [("rotation_quaternion", i, qb[:, j, i]) for i in range(4)]
        if j == 0:
            channels += [("location", i, loc[:, i]) for i in range(3)]
        for path, i, values in channels:
            fc = compat.new_fcurve(obj, action, base + path, i, bone_name)
            fc.keyframe_points.add(T)
            fc.keyframe_points.foreach_set(
                "co", np.stack((frames, values.astype(np.float32)), -1).ravel())
            fc.keyframe_points.foreach_set(
                "interpolation", np.full(T, compat.LINEAR_VALUE, dtype=np.uint8))
            fc.update()
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, T
    scene.render.fps, scene.render.fps_base = int(round(motion.fps)), 1.0
    obj["mab_source_fps"] = motion.fps
    return obj
