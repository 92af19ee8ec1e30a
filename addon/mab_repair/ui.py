"""Panels in the 3D View sidebar and the Graph Editor sidebar (tab "MAB")."""

import bpy

from . import finetune, native
from .properties import resolve_method


class MAB_UL_ranges(bpy.types.UIList):
    bl_idname = "MAB_UL_ranges"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        # The sidebar is narrow: bone and frames here, the kind and score below the list.
        row = layout.row(align=True)
        row.prop(item, "select", text="")
        row.label(text=f"{item.bone} {item.frame_start}-{item.frame_end}",
                  icon=_KIND_ICONS.get(item.source, "BONE_DATA"))


_KIND_ICONS = {"manual": "BONE_DATA", "missing": "KEYFRAME", "spike": "IPO_ELASTIC",
               "frozen": "FREEZE", "bone_length": "DRIVER_DISTANCE"}


def _kinds():
    from .properties import RANGE_KINDS

    return RANGE_KINDS


class MAB_UL_report(bpy.types.UIList):
    bl_idname = "MAB_UL_report"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        split = layout.split(factor=0.6)
        split.label(text=item.bone)
        split.label(text=f"{item.max_mm:.1f} mm")


class MAB_UL_bone_map(bpy.types.UIList):
    bl_idname = "MAB_UL_bone_map"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        split = layout.split(factor=0.4)
        edited = item.point != item.auto_point
        split.label(text=item.joint, icon="GREASEPENCIL" if edited else "BONE_DATA")
        row = split.row()
        row.alert = not item.point
        row.prop_search(item, "point", data, "rig_points", text="")


class MAB_UL_names(bpy.types.UIList):
    bl_idname = "MAB_UL_names"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        layout.prop_search(item, "name", bpy.data, "actions", text="", icon="ACTION")


def _armature(context):
    obj = context.active_object
    return obj if obj is not None and obj.type == "ARMATURE" else None


def _draw_main(layout, obj):
    action = obj.animation_data.action if obj.animation_data else None
    layout.label(text=f"{obj.name}: {action.name if action else 'no action'}", icon="ARMATURE_DATA")
    if not native.available():
        box = layout.box()
        box.alert = True
        box.label(text="libmab not loaded:", icon="ERROR")
        for line in native.load_error().splitlines()[:6]:
            box.label(text=line.strip())


def _draw_ranges(layout, obj):
    s = obj.mab
    row = layout.row()
    row.template_list("MAB_UL_ranges", "", s, "ranges", s, "active_range", rows=4)
    col = row.column(align=True)
    col.operator("mab.range_add", icon="ADD", text="")
    col.operator("mab.range_remove", icon="REMOVE", text="")
    col.separator()
    col.operator("mab.range_view", icon="HIDE_OFF", text="")
    col.operator("mab.range_clear", icon="X", text="")
    row = layout.row(align=True)
    row.operator("mab.range_select_all", text="Tick All").action = "SELECT"
    row.operator("mab.range_select_all", text="Untick All").action = "DESELECT"
    layout.prop(s, "use_descendants")
    if 0 <= s.active_range < len(s.ranges):
        r = s.ranges[s.active_range]
        col = layout.column(align=True)
        col.prop_search(r, "bone", obj.data, "bones")
        sub = col.row(align=True)
        sub.prop(r, "frame_start")
        sub.prop(r, "frame_end")
        col.prop(r, "source")
        if r.source != "manual":
            col.label(text=f"score {r.score:.3g}")


def _draw_units(layout, obj):
    s = obj.mab
    col = layout.column()
    col.prop(s, "metres_per_unit")
    if s.units_source:
        col.label(text=f"found from: {s.units_source}")
    col.prop(s, "fps")
    if s.fps_source:
        col.label(text=f"found from: {s.fps_source}")
    if not s.units_found:
        col.label(text="not detected yet", icon="INFO")
    col.operator("mab.units_detect")


def _draw_detect(layout, obj):
    s = obj.mab
    col = layout.column()
    col.prop(s, "use_detect_missing")
    row = col.row()
    row.prop(s, "use_detect_spikes")
    row.prop(s, "spike_threshold", text="")
    row = col.row()
    row.prop(s, "use_detect_frozen")
    sub = row.column(align=True)
    sub.prop(s, "frozen_frames", text="Frames")
    sub.prop(s, "frozen_speed", text="m/s")
    row = col.row()
    row.prop(s, "use_detect_bone_length")
    row.prop(s, "bone_length_threshold", text="")
    layout.operator("mab.detect", icon="VIEWZOOM")


def _draw_repair(layout, obj):
    s = obj.mab
    col = layout.column()
    col.prop(s, "method")
    if s.method == "default":
        if resolve_method("default") == "mab":
            col.label(text="uses MAB (the embedded model)")
        else:
            # Short: the sidebar is narrow (the tooltip of Method says the rest).
            col.label(text="Spline: no trained model", icon="INFO")
    if resolve_method(s.method) == "mab":
        col.prop(s, "model_choice")
        if s.model_choice == "FILE":
            col.prop(s, "model_path")
    col.prop(s, "max_gap")
    col.prop(s, "use_keep_original")
    col.prop(s, "use_selected_only")
    layout.operator("mab.repair", icon="MODIFIER")
    if s.last_message:
        box = layout.box()
        col = box.column(align=True)
        # The summary line reads "<take>: <method> filled N frames, K keys written; worst..."
        for part in s.last_message.split(": ", 1)[-1].replace("; ", ", ").split(", "):
            col.label(text=part)
    if len(s.report):
        layout.label(text="Bone-length deviation, max:")
        layout.template_list("MAB_UL_report", "", s, "report", s, "active_report", rows=3)
        if 0 <= s.active_report < len(s.report):
            b = s.report[s.active_report]
            col = layout.column(align=True)
            col.label(text=f"{b.bone}: mean {b.mean_mm:.1f} mm ({b.mean_pct:.1f}%)")
            col.label(text=f"max {b.max_mm:.1f} mm ({b.max_pct:.1f}%)")


def _draw_mapping(layout, obj):
    s = obj.mab
    col = layout.column()
    if s.mapping_scheme:
        col.label(text=f"last repair mapped by: {s.mapping_scheme}")
    if s.unmapped:
        box = col.box()
        box.label(text="Left untouched by the last repair:", icon="ERROR")
        box.label(text=s.unmapped)
    col.operator("mab.mapping_refresh", icon="FILE_REFRESH")
    if len(s.bone_map):
        col.label(text="Model joint: rig point (edit to correct)")
        row = col.row()
        row.template_list("MAB_UL_bone_map", "", s, "bone_map", s, "active_map", rows=6)
        row.operator("mab.mapping_reset", icon="LOOP_BACK", text="")
        col.prop(s, "use_edited_map")
        if s.unmapped_bones:
            box = col.box()
            box.label(text="Bones no joint maps to (left untouched):", icon="INFO")
            box.label(text=s.unmapped_bones)


def _draw_finetune(layout, obj):
    s = obj.mab
    job = finetune.current["job"]
    col = layout.column()
    col.prop(s, "model_choice", text="Start from")
    if s.model_choice == "FILE":
        col.prop(s, "model_path")
    col.prop(s, "finetune_source")
    if s.finetune_source == "ACTIONS":
        row = col.row()
        row.template_list("MAB_UL_names", "", s, "finetune_actions", s,
                          "active_finetune_action", rows=3)
        sub = row.column(align=True)
        sub.operator("mab.finetune_action_add", icon="ADD", text="")
        sub.operator("mab.finetune_action_remove", icon="REMOVE", text="")
    row = col.row(align=True)
    row.prop(s, "finetune_epochs")
    row.prop(s, "finetune_max_steps", text="Steps")
    row = col.row(align=True)
    row.prop(s, "finetune_batch")
    row.prop(s, "finetune_learning_rate", text="LR")
    col.prop(s, "finetune_name")
    if job is not None and job.running:
        box = layout.box()
        box.label(text=f"Fine-tuning {job.obj_name}: {100 * job.fraction():.0f}%",
                  icon="SORTTIME")
        box.label(text=job.status_line())
        box.operator("mab.finetune_cancel", icon="CANCEL", text="Cancel")
    else:
        layout.operator("mab.finetune", icon="PLAY")
        if job is not None and job.message:
            layout.label(text=job.message,
                         icon="CHECKMARK" if job.state == "done" else "INFO")


# The panels, in the sidebar's order: (idname suffix, label, closed at first, draw).
_PANELS = (
    ("main", "Mocap Repair", False, _draw_main),
    ("ranges", "Occluded Ranges", False, _draw_ranges),
    ("units", "Units and Rate", True, _draw_units),
    ("detect", "Detect", True, _draw_detect),
    ("repair", "Repair", False, _draw_repair),
    ("mapping", "Bone Mapping", True, _draw_mapping),
    ("finetune", "Fine-tune", True, _draw_finetune),
)


class _Base:
    bl_region_type = "UI"
    bl_category = "MAB"

    @classmethod
    def poll(cls, context):
        return _armature(context) is not None

    def draw(self, context):
        self.draw_panel(self.layout, _armature(context))


def _panels():
    """The same panels for both editors: one class per (editor, panel)."""
    out = []
    for space, prefix in (("VIEW_3D", "VIEW3D"), ("GRAPH_EDITOR", "GRAPH")):
        parent_id = f"MAB_PT_{prefix}_main"
        for suffix, label, closed, draw in _PANELS:
            attrs = {"bl_space_type": space, "bl_idname": f"MAB_PT_{prefix}_{suffix}",
                     "bl_label": label, "draw_panel": staticmethod(draw)}
            if closed:
                attrs["bl_options"] = {"DEFAULT_CLOSED"}
            if suffix != "main":
                attrs["bl_parent_id"] = parent_id
            out.append(type(f"MAB_PT_{prefix}_{suffix}", (_Base, bpy.types.Panel), attrs))
    return out


classes = [MAB_UL_ranges, MAB_UL_report, MAB_UL_bone_map, MAB_UL_names]
panels = []


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    panels[:] = _panels()
    for cls in panels:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(panels):
        bpy.utils.unregister_class(cls)
    panels.clear()
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
