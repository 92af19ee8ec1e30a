"""Occluded ranges: marking from the selection, masks with and without descendants, the JSON
form, and surviving save and reopen."""

import os

import bpy
import numpy as np

from conftest import ensure_registered, open_fixture
from mab_repair import compat, core, rig


def _select(obj, names):
    for b in obj.data.bones:
        compat.select_bone(obj, b.name, b.name in names)


def test_range_add_uses_selected_bones_and_preview_range(tmp_path):
    obj, _ = open_fixture("walk_08_01", tmp_path)
    scene = bpy.context.scene
    scene.use_preview_range = True
    scene.frame_preview_start, scene.frame_preview_end = 30, 55
    _select(obj, {"LeftArm", "RightUpLeg"})
    assert bpy.ops.mab.range_add() == {"FINISHED"}
    got = sorted((r.bone, r.frame_start, r.frame_end, r.source) for r in obj.mab.ranges)
    assert got == [("LeftArm", 30, 55, "manual"), ("RightUpLeg", 30, 55, "manual")]
    scene.use_preview_range = False
    _select(obj, {"Head"})
    bpy.ops.mab.range_add()
    assert (obj.mab.ranges[-1].frame_start, obj.mab.ranges[-1].frame_end) == (
        scene.frame_start, scene.frame_end)
    obj.mab.active_range = 0
    bpy.ops.mab.range_remove()
    assert len(obj.mab.ranges) == 2
    bpy.ops.mab.range_clear()
    assert len(obj.mab.ranges) == 0


def test_mask_covers_descendants_unless_turned_off(tmp_path):
    obj, _ = open_fixture("walk_08_01", tmp_path)
    take = core.read_take(obj)
    skel = rig.Skeleton(obj, take.names, take.parents)
    core.add_range(obj, "LeftArm", 10, 20)
    j = take.names.index("LeftArm")
    below = set(skel.descendants(j))
    assert {take.names[k] for k in below} >= {"LeftForeArm", "LeftHand"}
    mask, unknown = core.ranges_to_mask(obj, take, skel, obj.mab.ranges, True)
    assert unknown == []
    rows = slice(10 - take.frame_start, 20 - take.frame_start + 1)
    assert (mask[rows][:, [j, *below]] == 0).all()
    assert mask.sum() == mask.size - 11 * (1 + len(below))
    mask, _ = core.ranges_to_mask(obj, take, skel, obj.mab.ranges, False)
    assert mask.sum() == mask.size - 11 and (mask[rows, j] == 0).all()


def test_ranges_survive_save_and_reopen(tmp_path):
    obj, record = open_fixture("walk_08_01", tmp_path)
    core.add_range(obj, "LeftArm", 12, 40, "manual")
    core.add_range(obj, "Head", 100, 130, "spike", 14.5)
    obj.mab.ranges[1].select = True
    obj.mab.metres_per_unit = 0.05
    obj.mab.units_found = True
    path = os.path.join(str(tmp_path), "saved.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    ensure_registered()
    obj = bpy.data.objects["walk_08_01"]
    got = [(r.bone, r.frame_start, r.frame_end, r.source, round(r.score, 3), r.select)
           for r in obj.mab.ranges]
    assert got == [("LeftArm", 12, 40, "manual", 0.0, False),
                   ("Head", 100, 130, "spike", 14.5, True)]
    assert abs(obj.mab.metres_per_unit - 0.05) < 1e-9


def test_ranges_json_form(tmp_path):
    obj, _ = open_fixture("walk_08_01", tmp_path)
    core.add_range(obj, "LeftArm", 12, 40)
    take = core.read_take(obj)
    out = core.ranges_json(obj, take)
    assert out == {"ranges": [{
        "bone": "LeftArm", "frame_start": 12 - take.frame_start, "frame_end": 40 - take.frame_start,
        "kind": "manual", "score": 0.0, "scene_frame_start": 12, "scene_frame_end": 40}]}


def test_units_and_rate_are_found(tmp_path):
    obj, record = open_fixture("walk_08_01", tmp_path)
    core.ensure_units(bpy.context.scene, obj)
    # cgspeed BVH keeps CMU's ASF units: 0.0254 / 0.45 m per unit; the take is 120 fps.
    assert abs(obj.mab.metres_per_unit - 0.0254 / 0.45) < 1e-9
    assert obj.mab.fps == 120.0
    assert "CMU" in obj.mab.units_source
    # A scene in metres with a rig of human size keeps the scene's scale.
    bpy.context.scene.unit_settings.scale_length = 1.0
    obj.scale = (0.0254 / 0.45,) * 3
    bpy.context.view_layer.update()
    core.ensure_units(bpy.context.scene, obj, force=True)
    assert abs(obj.mab.metres_per_unit - 0.0254 / 0.45) < 1e-6
    assert obj.mab.units_source == "scene unit scale"
    assert np.isfinite(obj.mab.fps)
