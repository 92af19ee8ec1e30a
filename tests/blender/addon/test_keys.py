"""Reading takes and writing keys: agreement with Blender's own pose, detection of missing and
frozen keys, and writes that leave every other key bit for bit as it was."""

import bpy
import numpy as np
import pytest

from conftest import (FIXTURE_NAMES, bone_heads, curve_arrays, import_clip, open_fixture,
                      positions, require_data)
from mab_repair import compat, keyio, rotations


@pytest.mark.parametrize("name", FIXTURE_NAMES)
def test_take_forward_kinematics_matches_blender(name, tmp_path, lib):
    """libmab's forward kinematics of the keys read from the curves is Blender's own pose."""
    obj, record = open_fixture(name, tmp_path)
    heads, take, skel = positions(obj, obj.animation_data.action)
    scene = bpy.context.scene
    # Frames inside a deleted range too: there the take holds what Blender interpolates.
    check = [take.frame_start, take.frame_start + 45, take.frame_start + 110, take.frame_end]
    for f in check:
        scene.frame_set(f)
        blender = np.array([list(obj.pose.bones[n].head) for n in take.names])
        assert np.abs(blender - heads[f - take.frame_start]).max() < 1e-4, f


@pytest.mark.parametrize("name", FIXTURE_NAMES)
def test_missing_and_frozen_keys_are_found_exactly(name, tmp_path):
    obj, record = open_fixture(name, tmp_path)
    take = keyio.Take(obj, obj.animation_data.action)
    found = {(take.names[j], a, b, "missing") for j, a, b in take.missing_ranges()}
    found |= {(take.names[j], a, b, "frozen") for j, a, b in take.frozen_ranges(8)}
    injected = {(r["bone"], r["frame_start"], r["frame_end"], r["kind"])
                for r in record["ranges"] if r["kind"] in ("missing", "frozen")}
    assert found == injected


def test_clean_clips_have_no_missing_or_frozen_keys():
    obj = import_clip(require_data("cmu/bvh/08_01_1.bvh"))
    take = keyio.Take(obj, obj.animation_data.action)
    assert take.keyed.all()
    assert take.missing_ranges() == []
    assert take.frozen_ranges(8) == []


def _truth_into_ranges(obj, record):
    """Write the truth rotations over every injected range; returns the written mask."""
    take = keyio.Take(obj, obj.animation_data.action)
    truth = keyio.Take(obj, bpy.data.actions[record["truth_action"]])
    write = np.zeros((take.frames, len(take.names)), dtype=bool)
    index = {n: j for j, n in enumerate(take.names)}
    for r in record["ranges"]:
        write[r["frame_start"]:r["frame_end"] + 1, index[r["bone"]]] = True
    before = curve_arrays(obj, obj.animation_data.action)
    keyio.write_bones(take, truth.rotations, truth.locations, write)
    return take, truth, write, before


def test_written_keys_restore_the_truth_and_nothing_else_moves(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    take, truth, write, before = _truth_into_ranges(obj, record)
    after = curve_arrays(obj, obj.animation_data.action)
    assert set(before) <= set(after)
    first = take.frame_start
    for key, (co, kt) in before.items():
        co2, kt2 = after[key]
        bone = key[0].split('"')[1]
        j = take.names.index(bone)
        frames = co[0::2]
        outside = ~write[np.clip(np.rint(frames).astype(int) - first, 0, take.frames - 1), j]
        frames2 = co2[0::2]
        outside2 = ~write[np.clip(np.rint(frames2).astype(int) - first, 0, take.frames - 1), j]
        # Keys outside the written frames: same frames, same values, same types, to the bit.
        assert np.array_equal(co.reshape(-1, 2)[outside], co2.reshape(-1, 2)[outside2]), key
        assert np.array_equal(kt[outside], kt2[outside2]), key
        inside2 = ~outside2
        assert np.all(kt2[inside2] == compat.GENERATED_KEY_VALUE), key
    # Every written frame has a key now, holding the truth.
    again = keyio.Take(obj, obj.animation_data.action)
    assert again.keyed.all()
    q = rotations.align_signs(again.rotations, truth.rotations)
    assert np.abs(q - truth.rotations)[write].max() < 1e-5
    assert np.abs(bone_heads(obj, again) - bone_heads(obj, truth)).max() < 1e-3


def test_written_keys_continue_euler_curves_without_jumps(tmp_path):
    obj, record = open_fixture("walk_08_01", tmp_path)
    take, truth, write, _ = _truth_into_ranges(obj, record)
    again = keyio.Take(obj, obj.animation_data.action)
    for j in np.flatnonzero(write.any(axis=0)):
        step = np.abs(np.diff(again.channels[j], axis=0)).max()
        ref = np.abs(np.diff(truth.channels[j], axis=0)).max()
        assert step <= ref + 1e-4, take.names[j]


@pytest.mark.parametrize("mode", ["QUATERNION", "AXIS_ANGLE", "XYZ"])
def test_other_rotation_modes_round_trip(mode):
    obj = import_clip(require_data("cmu/bvh/08_01_1.bvh"))
    bpy.ops.object.mode_set(mode="POSE")
    pb = obj.pose.bones["LeftForeArm"]
    original = keyio.Take(obj, obj.animation_data.action)
    j = original.names.index("LeftForeArm")
    # Re-key the bone in another mode from the same rotations (what a rig set up by hand has).
    action = obj.animation_data.action
    for fc in list(compat.fcurves(obj, action)):
        if fc.data_path == 'pose.bones["LeftForeArm"].rotation_euler':
            if compat.LAYERED_ACTIONS:
                compat.channelbag(obj, action).fcurves.remove(fc)
            else:
                action.fcurves.remove(fc)
    pb.rotation_mode = mode
    path, count = keyio.rotation_path(mode)
    q = original.rotations[:, j]
    chans = {"QUATERNION": q, "AXIS_ANGLE": rotations.to_axis_angle(q)}.get(mode)
    if chans is None:
        chans = rotations.to_euler_near(q, mode, np.zeros_like(q[:, :3]))
    frames = np.arange(original.frame_start, original.frame_end + 1, dtype=np.float32)
    for i in range(count):
        fc = compat.new_fcurve(obj, action, f'pose.bones["LeftForeArm"].{path}', i, "LeftForeArm")
        fc.keyframe_points.add(len(frames))
        fc.keyframe_points.foreach_set("co", np.stack((frames, chans[:, i]), -1).astype(np.float32).ravel())
        fc.update()
    bpy.ops.object.mode_set(mode="OBJECT")
    take = keyio.Take(obj, action)
    assert np.abs(np.abs(np.sum(take.rotations[:, j] * q, -1)) - 1).max() < 1e-5
    write = np.zeros((take.frames, len(take.names)), dtype=bool)
    write[100:130, j] = True
    target = take.rotations.copy()
    target[100:130, j] = rotations.multiply(rotations.from_axis(0, 0.3), target[100:130, j])
    keyio.write_bones(take, target, take.locations, write)
    back = keyio.Take(obj, action)
    assert np.abs(np.abs(np.sum(back.rotations[:, j] * target[:, j], -1)) - 1).max() < 1e-5
