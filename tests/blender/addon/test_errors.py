"""Errors reach the user as messages, never as tracebacks: no armature, no action, no ranges,
an unmappable skeleton, the library missing. An operator that fails reports the message and
returns CANCELLED; called from Python (as here) Blender turns that report into a RuntimeError
carrying exactly the message, which is what these tests read."""

import bpy
import pytest

from conftest import open_fixture
from mab_repair import core, native


def test_no_armature_and_no_action_are_reported():
    with pytest.raises(core.RepairError, match="no active object"):
        core.read_take(None)
    empty = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(empty)
    with pytest.raises(core.RepairError, match="not an armature"):
        core.repair(bpy.context.scene, empty)
    arm = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
    bpy.context.scene.collection.objects.link(arm)
    with pytest.raises(core.RepairError, match="has no action"):
        core.detect(bpy.context.scene, arm)
    bpy.context.view_layer.objects.active = arm
    # The buttons are greyed out (poll) with the reason; calling anyway is Blender's error.
    assert not bpy.ops.mab.repair.poll()
    assert not bpy.ops.mab.detect.poll()


def test_repair_without_ranges_is_reported(tmp_path):
    obj, _ = open_fixture("walk_08_01", tmp_path)
    with pytest.raises(core.RepairError, match="no occluded ranges"):
        core.repair(bpy.context.scene, obj)


def test_range_on_a_bone_the_rig_lacks_is_skipped_with_a_warning(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    core.add_range(obj, "NoSuchBone", 10, 20)
    core.add_range(obj, "LeftForeArm", 41, 70)
    warnings = []
    core.repair(bpy.context.scene, obj, keep_original=False,
                report=lambda lvl, msg: warnings.append((lvl, msg)))
    assert any(lvl == "WARNING" and "NoSuchBone" in msg for lvl, msg in warnings)


def test_mab_without_a_model_is_reported(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    core.add_range(obj, "LeftForeArm", 41, 70)
    if native.default_model_available():
        pytest.skip("this libmab embeds a default model")
    with pytest.raises(native.MabError) as exc:
        core.repair(bpy.context.scene, obj, method="mab", keep_original=False,
                    report=lambda lvl, msg: None)
    assert exc.value.name == "MAB_STATUS_NO_DEFAULT_MODEL"
    obj.mab.method = "mab"
    with pytest.raises(RuntimeError, match="NO_DEFAULT_MODEL|embeds no default model"):
        bpy.ops.mab.repair()
    # 'Default' falls back to spline while there is no trained model.
    obj.mab.method = "default"
    assert bpy.ops.mab.repair() == {"FINISHED"}


def test_unmappable_skeleton_is_reported(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    core.add_range(obj, "LeftForeArm", 41, 70)
    # A map that places no joint on the rig: refused with the reason.
    core.refresh_mapping(obj)
    obj.mab.use_edited_map = True
    for m in obj.mab.bone_map:
        m.point = ""
    with pytest.raises(core.RepairError, match="places no model joint"):
        core.repair(bpy.context.scene, obj, keep_original=False, report=lambda lvl, msg: None)
    with pytest.raises(RuntimeError, match="places no model joint"):
        bpy.ops.mab.repair()
    # A rig with no bone the built-in rules know is refused too, by the automatic mapping.
    arm = bpy.data.armatures.new("Odd")
    odd = bpy.data.objects.new("Odd", arm)
    bpy.context.scene.collection.objects.link(odd)
    bpy.context.view_layer.objects.active = odd
    bpy.ops.object.mode_set(mode="EDIT")
    prev = None
    for i, name in enumerate(("aa", "bb", "cc")):
        e = arm.edit_bones.new(name)
        e.head = (0, 0, i)
        e.tail = (0, 0, i + 1)
        e.parent = prev
        prev = e
    bpy.ops.object.mode_set(mode="OBJECT")
    with pytest.raises(native.MabError) as exc:
        core.refresh_mapping(odd)
    assert exc.value.name == "MAB_STATUS_UNKNOWN_JOINT"
    with pytest.raises(RuntimeError, match="mab_skeleton_map"):
        bpy.ops.mab.mapping_refresh()


def test_missing_library_names_every_path_tried(tmp_path, monkeypatch):
    obj, record = open_fixture("walk_08_01", tmp_path)
    core.add_range(obj, "LeftForeArm", 41, 70)
    saved = dict(native._state)
    try:
        native._state.update(lib=None, error=None, path=None, tried=None)
        monkeypatch.setenv("MAB_LIBRARY", str(tmp_path / "nowhere" / "libmab.so"))
        monkeypatch.setattr(native, "candidate_paths", lambda: [
            (str(tmp_path / "nowhere" / "libmab.so"), "MAB_LIBRARY"),
            (str(tmp_path / "lib" / "libmab.so"), "add-on lib/"),
            (str(tmp_path / "target" / "release" / "libmab.so"), "source tree"),
        ])
        assert not native.available()
        message = native.load_error()
        for path in ("nowhere", "lib/libmab.so", "target/release/libmab.so"):
            assert path in message
        with pytest.raises(RuntimeError, match="libmab could not be loaded"):
            bpy.ops.mab.repair()
    finally:
        native._state.clear()
        native._state.update(saved)


def test_library_with_wrong_abi_version_is_refused(tmp_path, monkeypatch, lib):
    saved = dict(native._state)
    try:
        native._state.update(lib=None, error=None, path=None, tried=None)
        monkeypatch.setattr(native, "EXPECTED_ABI_VERSION", native.EXPECTED_ABI_VERSION + 1)
        assert not native.available()
        assert "ABI version" in native.load_error()
    finally:
        native._state.clear()
        native._state.update(saved)
