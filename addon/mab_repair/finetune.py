"""Fine-tuning the MAB model on the animator's own clean motion, off Blender's thread.

Everything that reads Blender data (the clips, the rig, the map) happens on Blender's thread
when the job is made; the worker thread only runs libmab's trainer (ctypes lets go of Python's
lock for the call) and saves the result. The job never touches the scene, and the model is
written beside its final path and moved into place only when training finished: a cancelled
or failed run leaves the scene and every earlier model as they were.
"""

import os
import threading
import time

import numpy as np

import bpy

from . import core, keyio, models, native, rig


class FineTuneError(Exception):
    """A fine-tune that cannot start, with the reason for the user."""


def _frame_valid(obj, take, skel, ranges):
    """(T,) bool: frames no stored range touches and every mocap-like curve keys."""
    mask, _ = core.ranges_to_mask(obj, take, skel, ranges, True)
    return mask.all(axis=1) & ~take.missing_mask().any(axis=1)


def _model_positions(obj, take, skel, handle, joint_points, mpu):
    pos = core.point_positions(skel, take, handle, mpu)
    return np.ascontiguousarray(pos[:, joint_points], dtype=np.float32)


def collect_clips(scene, obj, source, action_names, joint_map):
    """[(name, positions (T, joints, 3), mask (T, joints))] for the trainer.

    source 'TAKE': the armature's own action, minus the frames its ranges mark and frames
    with missing keys; 'ACTIONS': the named actions played on this rig, every frame trusted
    except missing keys. `joint_map`: rig point per model joint (-1 = unmapped).
    """
    obj, own = core.armature_and_action(obj) if source == "TAKE" else (obj, None)
    names, parents = keyio.bone_order(obj.data)
    skel = rig.Skeleton(obj, names, parents)
    core.ensure_units(scene, obj, skel)
    mpu = obj.mab.metres_per_unit
    if source == "TAKE":
        actions = [own]
    else:
        actions = []
        for n in action_names:
            a = bpy.data.actions.get(n)
            if a is None:
                raise FineTuneError(f"no action named {n!r}")
            actions.append(a)
        if not actions:
            raise FineTuneError("choose the clean actions to fine-tune on")
    out = []
    with native.Skeleton(core.abi_skeleton(skel, mpu)) as handle:
        for action in actions:
            try:
                take = keyio.Take(obj, action)
            except keyio.TakeError as exc:
                raise FineTuneError(str(exc)) from None
            ranges = list(obj.mab.ranges) if source == "TAKE" else []
            valid = _frame_valid(obj, take, skel, ranges)
            pos = _model_positions(obj, take, skel, handle, joint_map, mpu)
            mask = np.repeat(valid[:, None], pos.shape[1], axis=1).astype(np.uint8)
            out.append((action.name, pos, mask))
    return out


# The preprocessing's points (what the library's CMU layout uses), in the model's joints; the
# head falls back down the neck where the rig has no head tip.
_LAYOUT = {"root": ("root",), "left_shoulder": ("lclavicle",), "right_shoulder": ("rclavicle",),
           "head": ("head", "upperneck", "lowerneck"), "left_foot": ("ltibia",),
           "right_foot": ("rtibia",)}


def _layout(joints, joint_map, points):
    out = {}
    for key, candidates in _LAYOUT.items():
        for joint in candidates:
            k = joints.index(joint) if joint in joints else -1
            if k >= 0 and joint_map[k] >= 0:
                out[key] = points[joint_map[k]]
                break
        else:
            raise FineTuneError(
                f"fine-tuning on this rig needs its {key.replace('_', ' ')} "
                f"({' or '.join(candidates)}) mapped (Bone Mapping)")
    return out


class Job:
    """One fine-tuning run: made on Blender's thread, run on a worker, polled by a timer."""

    def __init__(self, obj_name, start_path, out_path, trainer, epochs, steps_estimate):
        self.obj_name = obj_name
        self.start_path = start_path
        self.out_path = out_path
        self.trainer = trainer
        self.epochs = epochs
        self.steps_estimate = max(int(steps_estimate), 1)
        self.epoch = 0
        self.step = 0
        self.steps_done = 0
        self.loss = float("nan")
        self.state = "ready"  # ready, running, done, cancelled, failed
        self.message = ""
        self.started = None
        self.seconds = 0.0
        self._cancel = threading.Event()
        self._thread = None

    # -- worker side ---------------------------------------------------------------------
    def _progress(self, epoch, step, loss):
        self.epoch, self.step, self.loss = epoch, step, loss
        self.steps_done += 1
        return not self._cancel.is_set()

    def _work(self):
        trained = None
        try:
            trained = self.trainer.run(self._progress)
            if self._cancel.is_set():
                # Cancelled after the last step: nothing is saved either.
                raise native.MabError(native.STATUS_CANCELLED, "MAB_STATUS_CANCELLED",
                                      "cancelled")
            models.save_atomically(native, trained, self.out_path)
            self.state = "done"
            self.message = f"fine-tuned model saved to {self.out_path}"
        except native.MabError as exc:
            if exc.status == native.STATUS_CANCELLED:
                self.state = "cancelled"
                self.message = "fine-tune cancelled: nothing was saved"
            else:
                self.state = "failed"
                self.message = f"fine-tune failed: {exc}"
        except Exception as exc:  # reported on Blender's thread, never lost with the thread
            self.state = "failed"
            self.message = f"fine-tune failed: {type(exc).__name__}: {exc}"
        finally:
            if trained is not None:
                native.free_model(trained)
            self.trainer.close()
            self.seconds = time.perf_counter() - self.started

    # -- Blender's side ------------------------------------------------------------------
    def start(self):
        self.state = "running"
        self.started = time.perf_counter()
        self._thread = threading.Thread(target=self._work, name="mab-finetune", daemon=True)
        self._thread.start()

    def cancel(self):
        self._cancel.set()

    @property
    def running(self):
        return self.state == "running"

    def fraction(self):
        if self.state == "done":
            return 1.0
        per = min(self.step / self.steps_estimate, 1.0)
        return min((self.epoch + per) / max(self.epochs, 1), 1.0)

    def wait(self, timeout=None):
        if self._thread is not None:
            self._thread.join(timeout)
        return not self.running

    def status_line(self):
        if self.running:
            return (f"epoch {self.epoch + 1}/{self.epochs}, step {self.step} "
                    f"(~{self.steps_estimate}), loss {self.loss:.4g} (the prior alone: 1)")
        return self.message


# The one job at a time (the trainer uses the library's whole thread pool).
current = {"job": None}


def make_job(scene, obj):
    """Check the settings, read the clips and build the trainer; raises FineTuneError."""
    if current["job"] is not None and current["job"].running:
        raise FineTuneError("a fine-tune is already running")
    s = obj.mab
    start_path = core.model_file(obj)
    start_path = bpy.path.abspath(start_path) if start_path else ""
    try:
        source_model = native.model(start_path or None)
    except native.MabError as exc:
        if exc.status == native.STATUS_NO_DEFAULT_MODEL:
            raise FineTuneError("fine-tuning starts from a model: this libmab embeds no default "
                                "model yet, choose a model file") from None
        raise FineTuneError(str(exc)) from None
    joints = native.model_joints(source_model)
    names, parents = keyio.bone_order(obj.data)
    skel = rig.Skeleton(obj, names, parents)
    core.ensure_units(scene, obj, skel)
    with native.Skeleton(core.abi_skeleton(skel, s.metres_per_unit)) as h:
        if s.use_edited_map and len(s.bone_map):
            joint_map = native._joint_map_indices(h, core.user_joint_map(obj), joints)
        else:
            joint_map = native.skeleton_map(h, source_model)
        points = list(h.point_names)
        point_parents = [int(p) for p in h.point_parents]
    train_args = {}
    if np.any(joint_map < 0):
        # The rig lacks some of the model's joints (a BVH import drops End Sites): train on the
        # rig's own points instead. The library makes the first and last layers anew for
        # them and keeps the rest; the model then maps onto rigs named like this one.
        train_args = dict(joint_names=points, parents=point_parents,
                          layout=_layout(joints, joint_map, points))
        joint_map = np.arange(len(points), dtype=np.int32)
    clips = collect_clips(scene, obj, s.finetune_source,
                          [a.name for a in s.finetune_actions if a.name], joint_map)
    trainer = native.Trainer(source_model, epochs=s.finetune_epochs, batch=s.finetune_batch,
                             learning_rate=s.finetune_learning_rate,
                             max_steps_per_epoch=s.finetune_max_steps, **train_args)
    for name, pos, mask in clips:
        try:
            trainer.add_clip(pos, mask, s.fps)
        except native.MabError as exc:
            trainer.close()
            raise FineTuneError(f"{name}: {exc}") from None
    info = trainer.info()
    window = native.model_info(source_model)["window"]
    if info["frames_used"] == 0:
        trainer.close()
        raise FineTuneError(
            f"no run of at least {window} clean frames (at the model's rate) to train on: "
            "choose longer clean actions or mark fewer ranges")
    batch = trainer.options.batch
    estimate = -(-info["frames_used"] // max(window * batch, 1))
    if s.finetune_max_steps:
        estimate = min(max(estimate, 1), s.finetune_max_steps) if estimate else s.finetune_max_steps
    name = s.finetune_name or f"{obj.name}-finetuned"
    out_path = models.user_model_path(name)
    job = Job(obj.name, start_path, out_path, trainer, s.finetune_epochs, estimate)
    job.info = info
    return job


def start(scene, obj):
    job = make_job(scene, obj)
    current["job"] = job
    job.start()
    return job


def finish(job, obj=None):
    """On Blender's thread, once the worker is done: make a saved model the chosen one."""
    if job.state == "done" and obj is not None:
        models.choose_user_model(obj.mab, os.path.basename(job.out_path)[: -len(models.SUFFIX)])
        obj.mab.last_message = job.message
    return job.state
