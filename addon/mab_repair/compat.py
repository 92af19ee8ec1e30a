"""The differences between Blender 3.4, 4.2 and 5.0 that the add-on touches, in one place.

| | 3.x - 4.3 | 4.4 / 4.5 | 5.0 |
| `action.fcurves` | yes | shim over the first slot | removed |
| slots / channelbags | no | yes | yes |
| keyframe type GENERATED | 4.2+ | yes | yes |
| `bpy.utils.extension_path_user` | 4.2+ | yes | yes |
"""

import builtins
import contextlib
import os

import bpy

VERSION = tuple(bpy.app.version)
LAYERED_ACTIONS = hasattr(bpy.types, "ActionChannelbag")

_KEY_TYPES = {e.identifier: e.value for e in bpy.types.Keyframe.bl_rna.properties["type"].enum_items}
# 'GENERATED' says exactly what the keys are; before 4.2, 'JITTER' is Blender's type for filler
# and baked keys, drawn small and green, which tells them apart from the animator's keys.
GENERATED_KEY_TYPE = "GENERATED" if "GENERATED" in _KEY_TYPES else "JITTER"
GENERATED_KEY_VALUE = _KEY_TYPES[GENERATED_KEY_TYPE]
KEYFRAME_VALUE = _KEY_TYPES["KEYFRAME"]
_INTERPOLATION = {
    e.identifier: e.value for e in bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items
}
LINEAR_VALUE = _INTERPOLATION["LINEAR"]
BEZIER_VALUE = _INTERPOLATION["BEZIER"]


def _slot_for(obj, action):
    anim = obj.animation_data
    slot = None
    if anim is not None and anim.action == action:
        slot = anim.action_slot
    if slot is None and len(action.slots):
        # An action that is not assigned (a copy, a take in a file) is read through its
        # first OBJECT slot, which is where Blender puts pose-bone curves.
        for s in action.slots:
            if s.target_id_type == "OBJECT":
                return s
        return action.slots[0]
    return slot


def channelbag(obj, action, create=False):
    """The channelbag that holds obj's curves in a layered action (4.4+), or None."""
    from bpy_extras import anim_utils

    slot = _slot_for(obj, action)
    if slot is None:
        if not create:
            return None
        slot = action.slots.new(id_type="OBJECT", name=obj.name)
        if obj.animation_data is not None and obj.animation_data.action == action:
            obj.animation_data.action_slot = slot
    if create:
        return anim_utils.action_ensure_channelbag_for_slot(action, slot)
    return anim_utils.action_get_channelbag_for_slot(action, slot)


def fcurves(obj, action):
    """All F-curves of `action` that animate `obj` (a list; empty when there are none)."""
    if action is None:
        return []
    if LAYERED_ACTIONS:
        bag = channelbag(obj, action)
        return list(bag.fcurves) if bag is not None else []
    return list(action.fcurves)


def new_fcurve(obj, action, data_path, index, group):
    if LAYERED_ACTIONS:
        bag = channelbag(obj, action, create=True)
        if VERSION >= (5, 0, 0):
            return bag.fcurves.new(data_path, index=index, group_name=group)
        fc = bag.fcurves.new(data_path, index=index)
        grp = bag.groups.get(group) or bag.groups.new(group)
        fc.group = grp
        return fc
    return action.fcurves.new(data_path, index=index, action_group=group)


def remove_fcurve(obj, action, fc):
    if LAYERED_ACTIONS:
        bag = channelbag(obj, action)
        if bag is not None:
            bag.fcurves.remove(fc)
        return
    action.fcurves.remove(fc)


def assign_action(obj, action):
    """Make `action` obj's action, with a slot where the version has slots."""
    if obj.animation_data is None:
        obj.animation_data_create()
    obj.animation_data.action = action
    if LAYERED_ACTIONS and obj.animation_data.action_slot is None:
        slot = _slot_for(obj, action)
        if slot is None:
            slot = action.slots.new(id_type="OBJECT", name=obj.name)
        obj.animation_data.action_slot = slot


# Bone selection lives on the pose bone from 5.0 on, on the armature's bone before.
_POSE_BONE_SELECT = "select" in bpy.types.PoseBone.bl_rna.properties


def bone_selected(obj, name):
    if _POSE_BONE_SELECT:
        return obj.pose.bones[name].select
    return obj.data.bones[name].select


def select_bone(obj, name, state):
    if _POSE_BONE_SELECT:
        obj.pose.bones[name].select = state
    else:
        obj.data.bones[name].select = state


def user_data_dir():
    """A folder for the user's own models: never inside the add-on (it may be read-only)."""
    package = __package__ or "mab_repair"
    if hasattr(bpy.utils, "extension_path_user") and package.startswith("bl_ext."):
        return bpy.utils.extension_path_user(package, create=True)
    path = bpy.utils.user_resource("CONFIG", path="mab_repair", create=True)
    os.makedirs(path, exist_ok=True)
    return path


@contextlib.contextmanager
def _bvh_open_without_universal_newlines():
    """Blender 3.4's BVH importer calls open(path, 'rU'); Python 3.11 removed the 'U' mode. Give
    that one module an `open` that drops the flag (text mode already reads every line ending)."""
    try:
        from io_anim_bvh import import_bvh
    except ImportError:
        yield
        return

    def open_without_u(file, mode="r", *args, **kwargs):
        if isinstance(mode, str) and "U" in mode:
            mode = mode.replace("U", "") or "r"
        return builtins.open(file, mode, *args, **kwargs)

    had = "open" in vars(import_bvh)
    previous = vars(import_bvh).get("open")
    import_bvh.open = open_without_u
    try:
        yield
    finally:
        if had:
            import_bvh.open = previous
        else:
            del import_bvh.open


def ensure_addon(module_name):
    """Enable a bundled add-on (BVH/FBX IO) if a factory reset left it off."""
    import addon_utils

    loaded_default, loaded_state = addon_utils.check(module_name)
    if not loaded_state:
        addon_utils.enable(module_name, default_set=True)


def import_bvh(filepath, **kwargs):
    ensure_addon("io_anim_bvh")
    with _bvh_open_without_universal_newlines():
        return bpy.ops.import_anim.bvh(filepath=filepath, **kwargs)


def import_fbx(filepath, **kwargs):
    ensure_addon("io_scene_fbx")
    return bpy.ops.import_scene.fbx(filepath=filepath, **kwargs)


def export_bvh(filepath, **kwargs):
    ensure_addon("io_anim_bvh")
    return bpy.ops.export_anim.bvh(filepath=filepath, **kwargs)


def temp_override(context, **kwargs):
    """context.temp_override (3.2+) as a context manager."""
    return context.temp_override(**kwargs)
