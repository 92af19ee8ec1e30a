"""Reliability (issue #6 part 4): a repair on a linked (library) action refuses cleanly; a
repair that fails halfway leaves the action exactly as it was. (Undo/redo of a repair is
checked in a real window, tests/blender/addon/window/; ranges surviving save and reopen in
test_ranges.py; an interrupted fine-tune in test_finetune.py.)"""

import bpy
import numpy as np
import pytest

from conftest import curve_arrays, mark_truth_ranges, open_fixture
from mab_repair import compat, core, keyio


def _curves_with_counts(obj, action, types=True):
    out = {}
    for fc in compat.fcurves(obj, action):
        kp = fc.keyframe_points
        n = len(kp)
        arrays = {}
        for name, width, dtype in (("co", 2, np.float32), ("type", 1, np.int32),
                                   ("interpolation", 1, np.int32),
                                   ("handle_left", 2, np.float32),
                                   ("handle_right", 2, np.float32)):
            # Zeros, not empty: a read that writes nothing must not compare garbage.
            if name in ("type", "interpolation") and not types:
                continue
            a = np.zeros(width * n, dtype=dtype)
            kp.foreach_get(name, a)
            arrays[name] = a
        out[(fc.data_path, fc.array_index)] = arrays
    return out


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        for name in a[k]:
            assert np.array_equal(a[k][name], b[k][name]), (k, name)


def test_repair_on_a_linked_action_is_refused(tmp_path, lib):
    obj, record = open_fixture("walk_08_01", tmp_path)
    library_file = str(tmp_path / "library.blend")
    # The library: the same take saved under another name, its action linked back in.
    bpy.data.actions[record["truth_action"]].name = "from_library"
    bpy.ops.wm.save_as_mainfile(filepath=library_file, copy=True)
    bpy.data.actions["from_library"].name = record["truth_action"]
    with bpy.data.libraries.load(library_file, link=True) as (src, dst):
        dst.actions = ["from_library"]
    linked = dst.actions[0]
    assert linked.library is not None
    compat.assign_action(obj, linked)
    mark_truth_ranges(obj, record)
    # Blender 3.4 reads the enum fields (type, interpolation) of a linked action's keys as
    # changing garbage (two reads in a row differ): those are left out here; values and
    # handles are compared.
    before = _curves_with_counts(obj, linked, types=False)
    assert any(np.any(v["co"] != 0) for v in before.values())
    with pytest.raises(core.RepairError, match="linked from"):
        core.repair(bpy.context.scene, obj, keep_original=False, report=lambda lvl, msg: None)
    with pytest.raises(RuntimeError, match="linked from"):
        bpy.ops.mab.repair()
    _assert_same(before, _curves_with_counts(obj, linked, types=False))


@pytest.mark.parametrize("fail_at", [1, 7, 25])
def test_repair_failing_halfway_leaves_the_action_as_it_was(tmp_path, lib, monkeypatch, fail_at):
    obj, record = open_fixture("walk_08_01", tmp_path)
    mark_truth_ranges(obj, record)
    action = obj.animation_data.action
    before = _curves_with_counts(obj, action)
    calls = []
    real = keyio._merge_keys

    def failing(fc, *args, **kwargs):
        calls.append(fc.data_path)
        if len(calls) == fail_at:
            raise MemoryError("out of memory while writing keys")
        return real(fc, *args, **kwargs)

    monkeypatch.setattr(keyio, "_merge_keys", failing)
    with pytest.raises(MemoryError):
        core.repair(bpy.context.scene, obj, keep_original=False, report=lambda lvl, msg: None)
    assert len(calls) == fail_at
    _assert_same(before, _curves_with_counts(obj, action))
    # The operator turns the failure into a message, and the action is still untouched.
    calls.clear()
    with pytest.raises(RuntimeError, match="MemoryError"):
        bpy.ops.mab.repair()
    _assert_same(before, _curves_with_counts(obj, action))
    # The same repair without the failure does write keys (so the failure came mid-write).
    monkeypatch.setattr(keyio, "_merge_keys", real)
    res = core.repair(bpy.context.scene, obj, keep_original=False, report=lambda lvl, msg: None)
    assert res.keys_written > 0
    after = curve_arrays(obj, action)
    assert any(not np.array_equal(after[k][0], before[k]["co"]) for k in before)
