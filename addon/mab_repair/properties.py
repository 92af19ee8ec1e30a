"""Settings and results stored on the armature object (`object.mab`), so they are saved with the
.blend and survive reopening it."""

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

RANGE_KINDS = (
    ("manual", "Manual", "Marked by hand"),
    ("missing", "Missing keys", "Frames where the bone's curves have no keys"),
    ("spike", "Spike", "A sudden jump of the joint that returns"),
    ("frozen", "Frozen", "The joint holds still while the body moves"),
    ("bone_length", "Bone length", "The bone's length jumps away from its rest length"),
)

# The menu's number of each method, kept from the menus of earlier add-on versions so that a
# scene saved with them keeps its choice (Blender stores an enum's number); methods added
# since take 16 + their mab_method value.
_SAVED_NUMBER = {"default": 0, "mab": 1, "spline": 2, "linear": 3}


def _method_items():
    """'Default', then the library's methods (native.methods(): the library's one registry);
    only 'Default' when the library cannot be loaded (a repair then says why)."""
    from . import native

    items = [("default", "Default",
              "MAB when the library has a trained default model, Spline until then", 0)]
    try:
        listed = native.methods()
    except native.LibraryError:
        listed = []
    for m in listed:
        items.append((m["name"], m["label"], m["description"],
                      _SAVED_NUMBER.get(m["name"], 16 + m["value"])))
    return tuple(items)


METHODS = _method_items()


def resolve_method(method):
    """The method 'default' stands for now: MAB only once the library ships a trained model."""
    if method != "default":
        return method
    from . import native

    return "mab" if native.default_model_available() else "spline"


class MAB_PG_range(bpy.types.PropertyGroup):
    bone: StringProperty(name="Bone", description="Bone whose frames are occluded")
    frame_start: IntProperty(name="Start", description="First occluded scene frame")
    frame_end: IntProperty(name="End", description="Last occluded scene frame (inclusive)")
    source: EnumProperty(name="Source", items=RANGE_KINDS, default="manual")
    score: FloatProperty(name="Score", description="Detector's confidence, 0 for manual marks")
    select: BoolProperty(name="Select", description="Repair this range with 'Selected only'")


class MAB_PG_bone_report(bpy.types.PropertyGroup):
    bone: StringProperty(name="Bone")
    mean_mm: FloatProperty(name="Mean (mm)")
    max_mm: FloatProperty(name="Max (mm)")
    mean_pct: FloatProperty(name="Mean (%)")
    max_pct: FloatProperty(name="Max (%)")


class MAB_PG_bone_map(bpy.types.PropertyGroup):
    joint: StringProperty(name="Model joint", description="Joint of the model (the filler)")
    point: StringProperty(
        name="Rig point",
        description="The rig's point (a bone's head, or '<bone>_end' for its tip) that is this "
                    "joint; empty: unmapped",
    )
    auto_point: StringProperty(name="Automatic", description="What the built-in rules chose")


class MAB_PG_name(bpy.types.PropertyGroup):
    name: StringProperty(name="Name")


def _model_items(self, context):
    from . import models

    return models.enum_items(self, context)


class MAB_PG_settings(bpy.types.PropertyGroup):
    ranges: CollectionProperty(type=MAB_PG_range)
    active_range: IntProperty(name="Active range", default=0)
    use_descendants: BoolProperty(
        name="Mask descendants",
        description="A marked bone also masks every bone below it (a wrong forearm moves the hand)",
        default=True,
    )

    units_found: BoolProperty(default=False, options={"HIDDEN"})
    metres_per_unit: FloatProperty(
        name="Metres per unit",
        description="Metres per armature unit (found from the scene scale or the skeleton's height)",
        default=1.0, min=1e-6, precision=5,
    )
    units_source: StringProperty(name="Found from")
    fps: FloatProperty(
        name="Capture rate", description="Frames per second of the capture", default=120.0,
        min=1.0, max=10000.0, precision=3,
    )
    fps_source: StringProperty(name="Found from")

    method: EnumProperty(name="Method", items=METHODS, default="default")
    model_choice: EnumProperty(
        name="Model", items=_model_items,
        description="The model MAB repairs with: the embedded default, one you fine-tuned, "
                    "or another file",
    )
    model_path: StringProperty(
        name="Model file", description="Model file (with Model set to Other file)",
        subtype="FILE_PATH",
    )
    max_gap: IntProperty(
        name="Maximum gap", description="Gaps longer than this many frames are left alone (0: no limit)",
        default=0, min=0,
    )
    use_keep_original: BoolProperty(
        name="Keep original", description="Save a copy of the action before repairing", default=True,
    )
    use_selected_only: BoolProperty(
        name="Selected only", description="Repair only the ranges ticked in the list", default=False,
    )

    use_detect_missing: BoolProperty(name="Missing keys", default=True)
    use_detect_spikes: BoolProperty(name="Spikes", default=True)
    use_detect_frozen: BoolProperty(name="Frozen joints", default=True)
    use_detect_bone_length: BoolProperty(name="Bone-length jumps", default=True)
    # Defaults are libmab's (mab_detect_options_default). On the 45 cgspeed BVH clips other
    # than the fixtures' two, its spike detector raises 43 alarms in 12,669 clean frames, all
    # of them on one thumb of 131_02 that really does flip.
    spike_threshold: FloatProperty(
        name="Spike threshold",
        description="Robust z-score of a point's jump off its smooth path above which a frame "
                    "is a spike",
        default=12.0, min=0.0,
    )
    frozen_frames: IntProperty(
        name="Frozen frames", description="Frames a joint must hold still to count as frozen",
        default=8, min=2,
    )
    frozen_speed: FloatProperty(
        name="Still below (m/s)",
        description="A point moving slower than this while its neighbours move counts as frozen",
        default=0.01, min=0.0, precision=3,
    )
    bone_length_threshold: FloatProperty(
        name="Bone-length jump", description="Relative change of a bone's length that counts as a jump",
        default=0.1, min=0.0, subtype="FACTOR",
    )

    bone_map: CollectionProperty(type=MAB_PG_bone_map)
    rig_points: CollectionProperty(type=MAB_PG_name)
    active_map: IntProperty(default=0)
    use_edited_map: BoolProperty(
        name="Use this mapping",
        description="Repair with the map listed below (as edited) instead of the library's "
                    "built-in rules",
        default=False,
    )
    mapping_scheme: StringProperty(name="Mapping", description="The rule the last repair mapped with")
    unmapped: StringProperty(name="Unmapped", description="Bones the last repair left untouched")
    unmapped_bones: StringProperty(name="Unmapped bones",
                                   description="Bones no mapped joint belongs to (left untouched)")

    finetune_source: EnumProperty(
        name="Train on", default="TAKE",
        items=(("TAKE", "This take", "The frames of this armature's action outside every "
                                     "marked range"),
               ("ACTIONS", "Chosen actions", "Clean actions listed below, played on this rig")),
    )
    finetune_actions: CollectionProperty(type=MAB_PG_name)
    active_finetune_action: IntProperty(default=0)
    finetune_epochs: IntProperty(name="Epochs", default=1, min=1, max=100000)
    finetune_max_steps: IntProperty(
        name="Steps per epoch", description="At most this many steps per epoch (0: a full pass)",
        default=0, min=0,
    )
    finetune_batch: IntProperty(
        name="Batch", description="Windows per step (0: the library's default, 96)",
        default=0, min=0, max=4096,
    )
    finetune_learning_rate: FloatProperty(
        name="Learning rate", description="0: the library's default (1e-4)", default=0.0,
        min=0.0, precision=6,
    )
    finetune_name: StringProperty(
        name="Save as", description="Name of the fine-tuned model (empty: <armature>-finetuned)",
    )

    report: CollectionProperty(type=MAB_PG_bone_report)
    active_report: IntProperty(default=0)
    frames_filled: IntProperty(name="Frames filled")
    last_message: StringProperty(name="Last result")


classes = (MAB_PG_range, MAB_PG_bone_report, MAB_PG_bone_map, MAB_PG_name, MAB_PG_settings)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Object.mab = PointerProperty(type=MAB_PG_settings)


def unregister():
    del bpy.types.Object.mab
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
