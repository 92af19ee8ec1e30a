"""Repairs through libmab on the fixtures: accuracy against the ground truth, keys outside the
ranges untouched, generated keys marked, the original kept, the report in millimetres."""

import bpy
import numpy as np
import pytest

from conftest import FIXTURE_NAMES, curve_arrays, mark_truth_ranges, open_fixture, positions
from mab_repair import compat, core, keyio, rig


def _affected(take, skel, record):
    """(frames, joints) bool: where an injected range hides a joint (the bone and below)."""
    out = np.zeros((take.frames, len(take.names)), dtype=bool)
    for r in record["ranges"]:
        j = take.names.index(r["bone"])
        for k in [j, *skel.descendants(j)]:
            out[r["frame_start"]:r["frame_end"] + 1, k] = True
    return out


def _linear_positions(truth_heads, record, take, skel):
    """The baseline: every hidden joint's position interpolated in a straight line between the
    frames just outside its range."""
    lin = truth_heads.copy()
    for r in record["ranges"]:
        j = take.names.index(r["bone"])
        a, b = r["frame_start"], r["frame_end"]
        lo, hi = max(a - 1, 0), min(b + 1, take.frames - 1)
        w = ((np.arange(a, b + 1) - lo) / max(hi - lo, 1))[:, None, None]
        joints = [j, *skel.descendants(j)]
        lin[a:b + 1, joints] = truth_heads[lo, joints] * (1 - w) + truth_heads[hi, joints] * w
    return lin


@pytest.mark.parametrize("name", FIXTURE_NAMES)
@pytest.mark.parametrize("method", ["spline"])
def test_repair_beats_the_corruption_and_linear_interpolation(name, method, tmp_path, lib):
    obj, record = open_fixture(name, tmp_path)
    truth_action = bpy.data.actions[record["truth_action"]]
    corrupted, take, skel = positions(obj, obj.animation_data.action)
    truth, _, _ = positions(obj, truth_action)
    mark_truth_ranges(obj, record)
    res = core.repair(bpy.context.scene, obj, method=method, keep_original=False,
                      report=lambda lvl, msg: None)
    assert res.frames_filled > 0
    repaired, _, _ = positions(obj, obj.animation_data.action)
    hidden = _affected(take, skel, record)
    # Joints that sit on their parent (zero offsets) carry no position of their own.
    parents = np.array(skel.parents)
    offsets = np.where((parents < 0)[:, None], skel.heads, skel.heads - skel.heads[parents])
    moving = np.linalg.norm(offsets, axis=-1) > 1e-6
    sel = hidden & moving[None, :]
    err = lambda p: float(np.linalg.norm(p - truth, axis=-1)[sel].mean())  # noqa: E731
    linear = _linear_positions(truth, record, take, skel)
    e_rep, e_cor, e_lin = err(repaired), err(corrupted), err(linear)
    print(f"{name} {method}: repaired {e_rep:.3f}, corrupted {e_cor:.3f}, linear {e_lin:.3f} units")
    assert e_rep <= 0.5 * e_cor
    assert e_rep <= 0.8 * e_lin
    # Outside the hidden frames nothing moved.
    assert np.abs(repaired - corrupted)[~hidden].max() < 1e-4


def test_keys_outside_ranges_are_bit_identical_and_written_keys_marked(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    action = obj.animation_data.action
    before = curve_arrays(obj, action)
    mark_truth_ranges(obj, record)
    take = keyio.Take(obj, action)
    res = core.repair(bpy.context.scene, obj, method="spline", keep_original=True,
                      report=lambda lvl, msg: None)
    after = curve_arrays(obj, action)
    ranges = {}
    for r in record["ranges"]:
        ranges.setdefault(r["bone"], []).append((r["scene_frame_start"], r["scene_frame_end"]))
    skel = rig.Skeleton(obj, take.names, take.parents)
    # A range hides its bone's descendants too; those may be rewritten over the same frames.
    hidden = {}
    for bone, spans in ranges.items():
        for k in [take.names.index(bone), *skel.descendants(take.names.index(bone))]:
            hidden.setdefault(take.names[k], []).extend(spans)
    touched = 0
    for key, (co, kt) in before.items():
        co2, kt2 = after[key]
        bone = key[0].split('"')[1]
        spans = hidden.get(bone, [])

        def inside(frames):
            m = np.zeros(len(frames), dtype=bool)
            for a, b in spans:
                m |= (frames >= a - 1e-3) & (frames <= b + 1e-3)
            return m

        f1, f2 = co[0::2], co2[0::2]
        o1, o2 = ~inside(f1), ~inside(f2)
        assert np.array_equal(co.reshape(-1, 2)[o1], co2.reshape(-1, 2)[o2]), key
        assert np.array_equal(kt[o1], kt2[o2]), key
        new = kt2[~o2]
        touched += int((new == compat.GENERATED_KEY_VALUE).sum())
        if bone in ranges:
            # The marked bone's own frames are all rewritten, and marked as generated.
            own = np.zeros(len(f2), dtype=bool)
            for a, b in ranges[bone]:
                own |= (f2 >= a - 1e-3) & (f2 <= b + 1e-3)
            assert np.all(kt2[own] == compat.GENERATED_KEY_VALUE), key
    assert touched > 0
    # The original action was kept, unchanged.
    orig = bpy.data.actions[res.original_action]
    assert orig.use_fake_user
    kept = curve_arrays(obj, orig)
    for key, (co, kt) in before.items():
        assert np.array_equal(kept[key][0], co), key


def test_report_gives_bone_length_deviation_in_mm(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    mark_truth_ranges(obj, record)
    messages = []
    res = core.repair(bpy.context.scene, obj, method="spline", keep_original=False,
                      report=lambda lvl, msg: messages.append((lvl, msg)))
    assert res.bones, "no bone-length report"
    for b in res.bones:
        assert np.isfinite([b["mean_mm"], b["max_mm"], b["mean_percent"], b["max_percent"]]).all()
        assert 0 <= b["mean_mm"] <= b["max_mm"]
    # A cgspeed rig is about 1.7 m tall: deviations of spline-filled limbs stay within 10 cm.
    assert max(b["max_mm"] for b in res.bones) < 100
    assert len(obj.mab.report) == len(res.bones)
    assert obj.mab.frames_filled == res.frames_filled
    assert any("filled" in m for _, m in messages)
    assert res.as_dict()["ranges"][0]["bone"] == record["ranges"][0]["bone"]


def test_repair_operator_is_one_undoable_step(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    mark_truth_ranges(obj, record)
    assert "UNDO" in bpy.types.MAB_OT_repair.bl_options
    assert bpy.ops.mab.repair() == {"FINISHED"}
    assert obj.mab.frames_filled > 0
    # Undo itself needs a window: tests/blender/addon/window/ runs it in Blender 3.4 under Xvfb.
