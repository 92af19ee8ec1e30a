"""Fine-tuning through the real library: a short run (1 epoch, a few steps) on a committed
tiny model, the model saved in the user's folder and selectable; a cancelled or failed run
leaves the scene and the earlier model exactly as they were.

blend_fixtures/tiny_cmu31.safetensors is the seeded, untrained 31-joint model that
tests/abi/tests/loader.rs (tiny_model_file) writes: CMU's joints, window 32 at 120 fps, its
normalisation from CMU 02_02. Untrained weights make training steps as real as trained ones,
in milliseconds.
"""

import os

import bpy
import numpy as np
import pytest

from conftest import ADDON_PARENT, FIXTURES, curve_arrays, mark_truth_ranges, open_fixture
from mab_repair import core, finetune, models, native

TINY = os.path.join(FIXTURES, "tiny_cmu31.safetensors")


def _setup(obj, record, *, steps=2, epochs=1, name="walk-test"):
    mark_truth_ranges(obj, record)
    s = obj.mab
    s.model_choice = models.FILE
    s.model_path = TINY
    s.finetune_epochs = epochs
    s.finetune_max_steps = steps
    s.finetune_batch = 4
    s.finetune_name = name


def _same_curves(a, b):
    return a.keys() == b.keys() and all(
        np.array_equal(a[k][0], b[k][0]) and np.array_equal(a[k][1], b[k][1]) for k in a)


def _no_job_running():
    job = finetune.current["job"]
    if job is not None and job.running:
        job.cancel()
        job.wait(30)


def test_finetune_runs_in_the_background_and_the_model_becomes_selectable(tmp_path, lib):
    _no_job_running()
    obj, record = open_fixture("acclaim_16_11", tmp_path)
    _setup(obj, record)
    before = curve_arrays(obj, obj.animation_data.action)
    ranges_before = [(r.bone, r.frame_start, r.frame_end) for r in obj.mab.ranges]
    job = finetune.start(bpy.context.scene, obj)
    # The trainer runs on its own thread: start() returns at once, the job reports progress.
    assert job.info["frames_used"] > 0
    assert job.info["frames_used"] < job.info["frames_given"]  # marked frames are left out
    assert job.wait(120), "fine-tune did not finish"
    assert job.state == "done", job.message
    assert 1 <= job.step <= 2 and np.isfinite(job.loss)
    assert os.path.isfile(job.out_path)
    # In the user's folder (BLENDER_USER_RESOURCES here), never in the add-on's.
    assert os.path.commonpath([job.out_path, models.user_models_dir()]) == models.user_models_dir()
    assert not os.path.abspath(job.out_path).startswith(os.path.abspath(ADDON_PARENT))
    assert finetune.finish(job, obj) == "done"
    assert obj.mab.model_choice == models.USER_PREFIX + "walk-test"
    assert core.model_file(obj) == job.out_path
    idents = [i[0] for i in models.enum_items(obj.mab, bpy.context)]
    assert models.USER_PREFIX + "walk-test" in idents
    # A real model: loads, CMU's joints (an ASF rig has them all), weights changed by training.
    assert not job.info["new_joint_set"]
    h = native.model(job.out_path)
    assert native.model_joints(h) == native.model_joints(native.model(TINY))
    with open(job.out_path, "rb") as f, open(TINY, "rb") as g:
        assert f.read() != g.read()
    # Fine-tuning never changes the scene.
    assert _same_curves(before, curve_arrays(obj, obj.animation_data.action))
    assert ranges_before == [(r.bone, r.frame_start, r.frame_end) for r in obj.mab.ranges]
    # And the new model repairs.
    res = core.repair(bpy.context.scene, obj, method="mab", keep_original=False,
                      report=lambda lvl, msg: None)
    assert res.method == "mab" and res.frames_filled > 0


def test_finetune_on_chosen_actions_and_from_the_operator(tmp_path, lib):
    _no_job_running()
    obj, record = open_fixture("acclaim_16_11", tmp_path)
    _setup(obj, record, name="from-actions")
    obj.mab.finetune_source = "ACTIONS"
    obj.mab.finetune_actions.add().name = record["truth_action"]
    # From a script there is no window to run modally in: the operator waits for the job.
    assert bpy.ops.mab.finetune() == {"FINISHED"}
    job = finetune.current["job"]
    assert job.state == "done"
    # Every frame of the clean action is used (nothing is marked on it).
    assert job.info["frames_used"] == job.info["frames_given"] == record["frames"]
    assert obj.mab.model_choice == models.USER_PREFIX + "from-actions"


def test_cancelled_finetune_leaves_scene_and_previous_model_intact(tmp_path, lib):
    _no_job_running()
    obj, record = open_fixture("acclaim_16_11", tmp_path)
    _setup(obj, record, steps=0, epochs=50000, name="kept")
    previous = models.user_model_path("kept")
    with open(TINY, "rb") as f:
        old_bytes = f.read()
    with open(previous, "wb") as f:
        f.write(old_bytes)
    obj.mab.model_choice = models.FILE
    before = curve_arrays(obj, obj.animation_data.action)
    job = finetune.start(bpy.context.scene, obj)
    for _ in range(600):
        if job.steps_done >= 1 or not job.running:
            break
        job.wait(0.05)
    assert job.running, job.message
    job.cancel()
    assert job.wait(60)
    assert job.state == "cancelled", job.message
    assert finetune.finish(job, obj) == "cancelled"
    with open(previous, "rb") as f:
        assert f.read() == old_bytes
    assert not os.path.exists(previous + ".partial")
    assert obj.mab.model_choice == models.FILE
    assert _same_curves(before, curve_arrays(obj, obj.animation_data.action))


def test_failed_save_leaves_previous_model_intact(tmp_path, lib, monkeypatch):
    _no_job_running()
    obj, record = open_fixture("acclaim_16_11", tmp_path)
    _setup(obj, record, name="kept2")
    previous = models.user_model_path("kept2")
    with open(TINY, "rb") as f:
        old_bytes = f.read()
    with open(previous, "wb") as f:
        f.write(old_bytes)
    real_save = native.save_model

    def save_then_fail(handle, path):
        # A save interrupted after part of the file reached the disk.
        real_save(handle, path)
        with open(path, "r+b") as f:
            f.truncate(100)
        raise OSError("disk full")

    monkeypatch.setattr(native, "save_model", save_then_fail)
    job = finetune.start(bpy.context.scene, obj)
    assert job.wait(120)
    assert job.state == "failed" and "disk full" in job.message
    with open(previous, "rb") as f:
        assert f.read() == old_bytes
    assert not os.path.exists(previous + ".partial")


def test_finetune_needs_a_model_and_a_full_map(tmp_path, lib):
    _no_job_running()
    obj, record = open_fixture("acclaim_16_11", tmp_path)
    _setup(obj, record)
    if not native.default_model_available():
        obj.mab.model_choice = models.DEFAULT
        with pytest.raises(finetune.FineTuneError, match="embeds no default model"):
            finetune.make_job(bpy.context.scene, obj)
        assert bpy.ops.mab.finetune.poll()
        with pytest.raises(RuntimeError, match="embeds no default model"):
            bpy.ops.mab.finetune()
        obj.mab.model_choice = models.FILE
    core.refresh_mapping(obj, model_handle=native.model(TINY))
    obj.mab.use_edited_map = True
    m = next(m for m in obj.mab.bone_map if m.joint == "lclavicle")
    m.point = ""
    with pytest.raises(finetune.FineTuneError, match="left shoulder"):
        finetune.make_job(bpy.context.scene, obj)


def test_finetune_on_a_bvh_rig_tunes_onto_its_own_points(tmp_path, lib):
    """A cgspeed BVH rig lacks CMU's end-site joints (Blender's import drops End Sites): the
    model is tuned onto the rig's own points (new first and last layers, the rest kept)."""
    _no_job_running()
    obj, record = open_fixture("walk_08_01", tmp_path)
    _setup(obj, record, name="bvh-test")
    job = finetune.start(bpy.context.scene, obj)
    assert job.wait(120)
    assert job.info["new_joint_set"]
    assert job.state == "done", job.message
    core.refresh_mapping(obj, model_handle=None)
    points = [p.name for p in obj.mab.rig_points]
    assert len(points) == len(obj.data.bones)
    assert native.model_joints(native.model(job.out_path)) == points
    finetune.finish(job, obj)
    # The tuned model's joints are this rig's points: it maps onto the rig by name, and
    # repairs.
    core.refresh_mapping(obj, model_handle=native.model(job.out_path))
    assert all(m.point == m.joint for m in obj.mab.bone_map)
    res = core.repair(bpy.context.scene, obj, method="mab", keep_original=False,
                      report=lambda lvl, msg: None)
    assert res.method == "mab" and res.frames_filled > 0
