"""Operators: thin wrappers that collect settings, call core, and report."""

import traceback

import bpy
from bpy.props import BoolProperty, EnumProperty

from . import compat, core, finetune, native

# What a library call raises for the user to read (the rest are bugs, see _unexpected).
_USER_ERRORS = (core.RepairError, native.MabError, native.LibraryError)


def _armature(context):
    obj = context.active_object
    return obj if obj is not None and obj.type == "ARMATURE" else None


def _poll_armature(cls, context, need_action=True):
    obj = _armature(context)
    if obj is None:
        cls.poll_message_set("Select an armature")
        return False
    if need_action and (obj.animation_data is None or obj.animation_data.action is None):
        cls.poll_message_set(f"{obj.name} has no action")
        return False
    return True


def _unexpected(op, exc):
    """A bug, not a user error: the message in the status bar, the traceback in the console."""
    traceback.print_exc()
    op.report({"ERROR"}, f"mab: unexpected {type(exc).__name__}: {exc} (details in the console)")
    return {"CANCELLED"}


def _reporter(op):
    def report(level, message):
        op.report({level}, message)
    return report


def _library_call(op, call, errors=_USER_ERRORS, need_library=True):
    """call() with libmab loaded: (True, its value), or (False, None) once the reason (no
    library, or one of `errors`) is reported as an error. Other exceptions pass."""
    if need_library and not native.available():
        op.report({"ERROR"}, native.load_error())
        return False, None
    try:
        return True, call()
    except errors as exc:
        op.report({"ERROR"}, str(exc))
        return False, None


class _Op:
    """What the operators share: one undo step each; poll wants an armature (with an action
    when need_action)."""

    bl_options = {"REGISTER", "UNDO"}
    need_action = False

    @classmethod
    def poll(cls, context):
        return _poll_armature(cls, context, need_action=cls.need_action)


class _LibraryOp(_Op):
    """An operator around one library call (`run`): user errors reported, bugs as bugs."""

    def need_library(self, obj):
        return True

    def execute(self, context):
        obj = _armature(context)
        try:
            ok, _ = _library_call(self, lambda: self.run(context, obj),
                                  need_library=self.need_library(obj))
        except Exception as exc:
            return _unexpected(self, exc)
        return {"FINISHED"} if ok else {"CANCELLED"}


class _ListOp(_Op):
    """An operator on the armature's list `items` (a collection of obj.mab): poll wants it
    not empty, saying `empty_message` when there is one; with `index` (the list's active
    index property) it wants an active entry instead."""

    items = ""
    index = None
    empty_message = None

    @classmethod
    def poll(cls, context):
        obj = _armature(context)
        entries = getattr(obj.mab, cls.items) if obj is not None else ()
        if cls.index is not None:
            return obj is not None and 0 <= getattr(obj.mab, cls.index) < len(entries)
        if not len(entries):
            if cls.empty_message:
                cls.poll_message_set(cls.empty_message)
            return False
        return True

    @classmethod
    def active(cls, context):
        s = _armature(context).mab
        return getattr(s, cls.items)[getattr(s, cls.index)]


def _remove_active(s, items, index, floor):
    """Remove the active entry of s.<items>; the next one becomes active (at least `floor`)."""
    entries = getattr(s, items)
    i = getattr(s, index)
    if 0 <= i < len(entries):
        entries.remove(i)
        setattr(s, index, max(min(i, len(entries) - 1), floor))


class MAB_OT_range_add(_Op, bpy.types.Operator):
    """Mark the selected bones occluded over the preview range (or the scene range)"""

    bl_idname = "mab.range_add"
    bl_label = "Add Range"

    use_preview: BoolProperty(
        name="Use preview range", description="Use the preview range when it is on", default=True,
    )

    def execute(self, context):
        obj = _armature(context)
        scene = context.scene
        if self.use_preview and scene.use_preview_range:
            start, end = scene.frame_preview_start, scene.frame_preview_end
        else:
            start, end = scene.frame_start, scene.frame_end
        bones = [b.name for b in obj.data.bones if compat.bone_selected(obj, b.name)]
        if context.selected_pose_bones:
            bones = [pb.name for pb in context.selected_pose_bones if pb.id_data == obj]
        if not bones:
            self.report({"WARNING"}, "Select the occluded bones first (Pose Mode)")
            return {"CANCELLED"}
        for name in bones:
            core.add_range(obj, name, start, end, "manual")
        self.report({"INFO"}, f"Marked {len(bones)} bone(s), frames {start}-{end}")
        return {"FINISHED"}


def _list_operator(name, doc, label, apply, **poll):
    """An operator (class `name`, idname mab.<name's tail>) that does apply(obj.mab) to a
    list of the armature; `poll` sets _ListOp's items and empty_message or index."""

    def execute(self, context):
        apply(_armature(context).mab)
        return {"FINISHED"}

    attrs = {"__doc__": doc, "bl_idname": "mab." + name[len("MAB_OT_"):], "bl_label": label,
             "execute": execute, **poll}
    return type(name, (_ListOp, bpy.types.Operator), attrs)


MAB_OT_range_remove = _list_operator(
    "MAB_OT_range_remove", "Remove the active occluded range", "Remove Range",
    lambda s: _remove_active(s, "ranges", "active_range", floor=-1),
    items="ranges", empty_message="No range to remove")
MAB_OT_range_clear = _list_operator(
    "MAB_OT_range_clear", "Remove every occluded range of this armature", "Clear Ranges",
    lambda s: s.ranges.clear(), items="ranges", empty_message="No ranges")
MAB_OT_finetune_action_remove = _list_operator(
    "MAB_OT_finetune_action_remove", "Remove the active action from the fine-tuning list",
    "Remove Action",
    lambda s: _remove_active(s, "finetune_actions", "active_finetune_action", floor=0),
    items="finetune_actions")


class MAB_OT_range_view(_ListOp, bpy.types.Operator):
    """Select the range's bone and set the preview range to it"""

    bl_idname = "mab.range_view"
    bl_label = "Show Range"
    items, index = "ranges", "active_range"

    def execute(self, context):
        obj = _armature(context)
        r = self.active(context)
        scene = context.scene
        scene.use_preview_range = True
        scene.frame_preview_start = r.frame_start
        scene.frame_preview_end = max(r.frame_end, r.frame_start + 1)
        scene.frame_set(r.frame_start)
        for b in obj.data.bones:
            compat.select_bone(obj, b.name, b.name == r.bone)
        if r.bone in obj.data.bones:
            obj.data.bones.active = obj.data.bones[r.bone]
        return {"FINISHED"}


class MAB_OT_units_detect(_Op, bpy.types.Operator):
    """Find metres per unit and the capture rate again (overwrites your corrections)"""

    bl_idname = "mab.units_detect"
    bl_label = "Detect Units"

    def execute(self, context):
        obj = _armature(context)
        core.ensure_units(context.scene, obj, force=True)
        s = obj.mab
        self.report({"INFO"}, f"{s.metres_per_unit:.5f} m/unit ({s.units_source}), "
                              f"{s.fps:g} fps ({s.fps_source})")
        return {"FINISHED"}


class MAB_OT_detect(_LibraryOp, bpy.types.Operator):
    """Propose occluded ranges: missing keys, spikes, frozen joints, bone-length jumps"""

    bl_idname = "mab.detect"
    bl_label = "Detect"
    need_action = True

    def need_library(self, obj):
        s = obj.mab
        return s.use_detect_spikes or s.use_detect_frozen or s.use_detect_bone_length

    def run(self, context, obj):
        s = obj.mab
        core.detect(
            context.scene, obj,
            use_missing=s.use_detect_missing, use_spikes=s.use_detect_spikes,
            use_frozen=s.use_detect_frozen, use_bone_length=s.use_detect_bone_length,
            report=_reporter(self),
        )


class MAB_OT_repair(_LibraryOp, bpy.types.Operator):
    """Fill the occluded ranges and write the repaired keys (one undo step)"""

    bl_idname = "mab.repair"
    bl_label = "Repair"
    need_action = True

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if not len(_armature(context).mab.ranges):
            cls.poll_message_set("Mark or detect occluded ranges first")
            return False
        return True

    def run(self, context, obj):
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            core.repair(
                context.scene, obj,
                progress=lambda f: wm.progress_update(int(100 * f)),
                report=_reporter(self),
            )
        finally:
            wm.progress_end()


class MAB_OT_mapping_refresh(_LibraryOp, bpy.types.Operator):
    """Map the model's joints to this rig with the library's built-in rules (keeps your edits)"""

    bl_idname = "mab.mapping_refresh"
    bl_label = "Map Automatically"

    def run(self, context, obj):
        mapped, unmapped = core.refresh_mapping(obj, context.scene)
        joints = len(obj.mab.bone_map)
        self.report({"INFO"}, f"{mapped} of {joints} model joints mapped"
                              + (f"; unmapped bones (left untouched): {', '.join(unmapped)}"
                                 if unmapped else ""))


class MAB_OT_mapping_reset(_ListOp, bpy.types.Operator):
    """Undo your edits of the active map entry (back to the automatic choice)"""

    bl_idname = "mab.mapping_reset"
    bl_label = "Reset Entry"
    items, index = "bone_map", "active_map"

    def execute(self, context):
        m = self.active(context)
        m.point = m.auto_point
        core.mapping_summary(_armature(context))
        return {"FINISHED"}


class MAB_OT_finetune(_Op, bpy.types.Operator):
    """Fine-tune the model on clean motion in the background (Esc or Cancel stops it; the
    scene and the earlier model stay as they were)"""

    bl_idname = "mab.finetune"
    bl_label = "Fine-tune"
    # No UNDO: the scene is not changed (the model goes to the user folder).
    bl_options = {"REGISTER"}

    _timer = None
    _job = None

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        job = finetune.current["job"]
        if job is not None and job.running:
            cls.poll_message_set("A fine-tune is running")
            return False
        return True

    def _start(self, context):
        _, job = _library_call(self, lambda: finetune.start(context.scene, _armature(context)),
                               errors=(finetune.FineTuneError, *_USER_ERRORS))
        return job

    def invoke(self, context, event):
        try:
            job = self._start(context)
        except Exception as exc:
            return _unexpected(self, exc)
        if job is None:
            return {"CANCELLED"}
        self._job = job
        self._obj_name = job.obj_name
        wm = context.window_manager
        # Polled from a timer: Blender's thread only reads the job's counters, the UI stays live.
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        # From a script (no window to run modally in): the same job, waited for here.
        try:
            job = self._start(context)
            if job is None:
                return {"CANCELLED"}
            job.wait()
            return self._end(context, job)
        except Exception as exc:
            return _unexpected(self, exc)

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC":
            job.cancel()
            return {"RUNNING_MODAL"}
        if event.type == "TIMER":
            context.window_manager.progress_update(int(100 * job.fraction()))
            _redraw(context)
            if not job.running:
                return self._end(context, job)
        return {"PASS_THROUGH"}

    def _end(self, context, job):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
            wm.progress_end()
        obj = bpy.data.objects.get(job.obj_name)
        state = finetune.finish(job, obj)
        _redraw(context)
        if state == "done":
            self.report({"INFO"}, job.message)
            return {"FINISHED"}
        self.report({"WARNING"} if state == "cancelled" else {"ERROR"}, job.message)
        return {"CANCELLED"}


def _redraw(context):
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            if area.type in ("VIEW_3D", "GRAPH_EDITOR"):
                area.tag_redraw()


class MAB_OT_finetune_cancel(bpy.types.Operator):
    """Stop the running fine-tune (nothing is saved, the earlier model stays)"""

    bl_idname = "mab.finetune_cancel"
    bl_label = "Cancel Fine-tune"

    @classmethod
    def poll(cls, context):
        job = finetune.current["job"]
        return job is not None and job.running

    def execute(self, context):
        finetune.current["job"].cancel()
        return {"FINISHED"}


class MAB_OT_finetune_action_add(_Op, bpy.types.Operator):
    """Add a clean action to fine-tune on (the active action when none is listed)"""

    bl_idname = "mab.finetune_action_add"
    bl_label = "Add Action"

    def execute(self, context):
        s = _armature(context).mab
        item = s.finetune_actions.add()
        anim = _armature(context).animation_data
        item.name = anim.action.name if anim and anim.action else ""
        s.active_finetune_action = len(s.finetune_actions) - 1
        return {"FINISHED"}


class MAB_OT_range_select_all(_ListOp, bpy.types.Operator):
    """Tick or untick every range"""

    bl_idname = "mab.range_select_all"
    bl_label = "Select All Ranges"
    items = "ranges"

    action: EnumProperty(items=(("SELECT", "Select", ""), ("DESELECT", "Deselect", "")))

    def execute(self, context):
        for r in _armature(context).mab.ranges:
            r.select = self.action == "SELECT"
        return {"FINISHED"}


classes = (
    MAB_OT_range_add,
    MAB_OT_range_remove,
    MAB_OT_range_clear,
    MAB_OT_range_view,
    MAB_OT_range_select_all,
    MAB_OT_units_detect,
    MAB_OT_detect,
    MAB_OT_repair,
    MAB_OT_mapping_refresh,
    MAB_OT_mapping_reset,
    MAB_OT_finetune,
    MAB_OT_finetune_cancel,
    MAB_OT_finetune_action_add,
    MAB_OT_finetune_action_remove,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
