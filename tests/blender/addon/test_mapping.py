"""Bone mapping: the automatic map comes from libmab (mab_skeleton_map), is shown per model
joint and editable; the edited map is stored with the object and is what the repair uses;
bones no joint maps to are reported and left untouched."""

import bpy
import numpy as np
import pytest

from conftest import FIXTURE_NAMES, curve_arrays, mark_truth_ranges, open_fixture
from mab_repair import core, native


@pytest.mark.parametrize("name", FIXTURE_NAMES)
def test_automatic_map_covers_the_cmu_rigs(name, tmp_path, lib):
    obj, _ = open_fixture(name, tmp_path)
    mapped, unmapped = core.refresh_mapping(obj)
    s = obj.mab
    cmu = native.cmu_joints()
    assert len(cmu) == 31 and cmu[:3] == ("root", "lhipjoint", "lfemur") and cmu[-1] == "rthumb"
    assert [m.joint for m in s.bone_map] == list(cmu)
    points = {p.name for p in s.rig_points}
    placed = [m for m in s.bone_map if m.point]
    # Each mapped joint on its own point of this rig.
    assert all(m.point in points for m in placed)
    assert len({m.point for m in placed}) == len(placed) == mapped
    assert all(m.point == m.auto_point for m in s.bone_map)
    missing = {m.joint for m in s.bone_map if not m.point}
    if name.startswith("acclaim"):
        assert not missing  # an ASF rig has every CMU bone
    else:
        # Blender's BVH import drops End Sites: the joints at the tips have no point here.
        assert missing <= {"ltoes", "rtoes", "head", "lfingers", "lthumb", "rfingers", "rthumb"}
        assert mapped >= len(native.cmu_joints()) - 7


def test_unedited_map_repairs_exactly_as_the_built_in_rules(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    mark_truth_ranges(obj, record)
    action = obj.animation_data.action
    work = action.copy()
    core.repair(bpy.context.scene, obj, method="spline", keep_original=False,
                report=lambda lvl, msg: None)
    builtin = curve_arrays(obj, action)
    obj.animation_data.action = work
    core.refresh_mapping(obj)
    obj.mab.use_edited_map = True
    core.repair(bpy.context.scene, obj, method="spline", keep_original=False,
                report=lambda lvl, msg: None)
    edited = curve_arrays(obj, work)
    assert builtin.keys() == edited.keys()
    for k in builtin:
        assert np.array_equal(builtin[k][0], edited[k][0]), k


def test_edited_map_is_stored_used_and_unmapped_bones_left_untouched(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    core.refresh_mapping(obj)
    s = obj.mab
    s.use_edited_map = True
    # Take the left hand's joints off the map: the forearm's range then moves nothing there.
    dropped = {}
    for m in s.bone_map:
        if m.joint in ("lwrist", "lhand", "lfingers", "lthumb"):
            dropped[m.joint] = m.point
            m.point = ""
    core.mapping_summary(obj)
    assert s.unmapped_bones
    path = str(tmp_path / "mapped.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    obj = bpy.data.objects["walk_08_01"]
    bpy.context.view_layer.objects.active = obj
    s = obj.mab
    assert s.use_edited_map
    kept = {m.joint: m.point for m in s.bone_map}
    assert all(kept[j] == "" for j in dropped) and len(kept) == len(native.cmu_joints())
    # The automatic choice is kept beside each edit.
    assert all(m.auto_point == dropped[m.joint] for m in s.bone_map if m.joint in dropped)
    core.add_range(obj, "LeftForeArm", 41, 80)
    before = curve_arrays(obj, obj.animation_data.action)
    messages = []
    res = core.repair(bpy.context.scene, obj, method="spline", keep_original=False,
                      report=lambda lvl, msg: messages.append((lvl, msg)))
    assert res.unmapped, "the library reported no unmapped bone"
    assert any(lvl == "WARNING" and "left untouched" in msg for lvl, msg in messages)
    after = curve_arrays(obj, obj.animation_data.action)
    below = {b.name for b in obj.data.bones["LeftForeArm"].children_recursive}
    # Bones under the marked forearm that the edited map left out: masked, yet not written.
    assert below & set(res.unmapped), res.unmapped
    for key, (co, kt) in before.items():
        bone = key[0].split('"')[1]
        if bone in res.unmapped:
            assert np.array_equal(co, after[key][0]) and np.array_equal(kt, after[key][1]), key


def test_a_map_naming_no_rig_point_is_refused(tmp_path, lib):
    obj, _ = open_fixture("walk_08_01", tmp_path)
    core.add_range(obj, "LeftForeArm", 41, 70)
    core.refresh_mapping(obj)
    obj.mab.use_edited_map = True
    obj.mab.bone_map[3].point = "NoSuchBone"
    with pytest.raises(native.MabError, match="not a point of this rig"):
        core.repair(bpy.context.scene, obj, keep_original=False, report=lambda lvl, msg: None)
    with pytest.raises(RuntimeError, match="not a point of this rig"):
        bpy.ops.mab.repair()
