"""What the operators and the batch entry do, as plain functions (no operator needed).

Each takes the scene and the armature object and a `report(level, message)` callable; errors the
user can act on are raised as `RepairError` with a message (operators turn them into
`{'CANCELLED'}` + report, the batch entry into a failed take), never left as tracebacks.
"""

import threading
import time

import numpy as np

import bpy

from . import keyio, native, rig, rotations
from .properties import resolve_method

# Blender's armature space is z up; the library works y up (DESIGN.md): (x, y, z) -> (x, z, -y),
# which is -90 degrees about x.
Z_UP_TO_Y_UP = rotations.from_axis(0, -np.pi / 2)


class RepairError(Exception):
    """A repair or detection that cannot go ahead, with the reason for the user."""


def _report_default(level, message):
    print(f"mab: {level}: {message}")


def armature_and_action(obj):
    if obj is None:
        raise RepairError("no active object: select an armature")
    if obj.type != "ARMATURE":
        raise RepairError(f"{obj.name!r} is not an armature")
    anim = obj.animation_data
    if anim is None or anim.action is None:
        raise RepairError(f"armature {obj.name!r} has no action")
    return obj, anim.action


def check_editable(obj, action):
    """Refuse data that lives in another file: changes to a linked (library) action or
    armature are not saved with this file and are lost when it reopens."""
    for what, idb in (("armature", obj), ("action", action)):
        lib = getattr(idb, "library", None)
        if lib is not None:
            raise RepairError(
                f"{what} {idb.name!r} is linked from {lib.filepath}: its keys cannot be "
                f"changed here (make it local first: Object > Relations > Make Local)")
        if getattr(idb, "override_library", None) is not None:
            raise RepairError(
                f"{what} {idb.name!r} is a library override: make it local before repairing")


def read_take(obj):
    obj, action = armature_and_action(obj)
    try:
        return keyio.Take(obj, action)
    except keyio.TakeError as exc:
        raise RepairError(str(exc)) from None


def ensure_units(scene, obj, skel=None, force=False):
    """Fill metres-per-unit and capture rate on first use (or on request); keep user edits."""
    s = obj.mab
    if s.units_found and not force:
        return
    if skel is None:
        names, parents = keyio.bone_order(obj.data)
        skel = rig.Skeleton(obj, names, parents)
    mpu, how = rig.detect_metres_per_unit(scene, obj, skel, cmu_like(skel))
    fps, fps_how = rig.detect_fps(scene, obj)
    if abs(fps - round(fps)) < 0.01:
        # Blender stores 120 Hz from a BVH frame time of 0.0083333 s as 120 / 0.99996.
        fps = float(round(fps))
    s.metres_per_unit = mpu
    s.units_source = how
    s.fps = fps
    s.fps_source = fps_how
    s.units_found = True


# Bone names of cgspeed's BVH conversions of CMU (both schemes). Only the unit guess reads
# them, with CMU's ASF bone names from the library: a rig named like this is in CMU's units
# unless its scene says otherwise. Which bone stands for which model joint is the library's
# business (its built-in maps).
_CGSPEED_NAMES = frozenset((
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RHipJoint",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase", "LowerBack", "Spine", "Spine1", "Neck",
    "Neck1", "Head", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase",
    "LeftHandIndex1", "LThumb", "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "RightFingerBase", "RightHandIndex1", "RThumb", "LeftHip", "LeftKnee", "LeftAnkle",
    "LeftToe", "RightHip", "RightKnee", "RightAnkle", "RightToe", "lowerback", "Chest",
    "Chest2", "lowerneck", "LeftCollar", "LeftElbow", "LeftWrist", "lhand", "LFingers",
    "RightCollar", "RightElbow", "RightWrist", "rhand", "RFingers",
))


def cmu_like(skel):
    try:
        names = _CGSPEED_NAMES | frozenset(native.cmu_joints())
    except (native.LibraryError, native.MabError):
        names = _CGSPEED_NAMES  # without libmab only the units can be guessed anyway
    return sum(n in names for n in skel.names) >= 0.8 * len(skel.names)


def abi_skeleton(skel, metres_per_unit):
    """The skeleton as the ABI takes it (mab_skeleton_new): metres, y up, armature rest space.

    Offsets are head - parent head (the root's: its head), orientations each bone's
    matrix_local rotation, ends tail - head for leaf bones (a measured end point). Everything
    turns by the same z-up -> y-up rotation; local rotations are unaffected by it.
    """
    J = len(skel.names)
    heads = skel.heads
    offsets = np.empty((J, 3))
    for j, p in enumerate(skel.parents):
        offsets[j] = heads[j] if p < 0 else heads[j] - heads[p]
    ends = np.zeros((J, 3))
    for j in range(J):
        if not skel.children(j) and not skel.made_up_tail(j):
            ends[j] = skel.tails[j] - heads[j]
    orientations = rotations.from_matrix(skel.rest[:, :3, :3])
    return native.SkeletonData(
        names=list(skel.names),
        parents=list(skel.parents),
        offsets=rotations.rotate(Z_UP_TO_Y_UP, offsets) * metres_per_unit,
        orientations=rotations.multiply(Z_UP_TO_Y_UP, orientations),
        ends=rotations.rotate(Z_UP_TO_Y_UP, ends) * metres_per_unit,
    )


def root_translation_to_abi(skel, locations, metres_per_unit):
    """Root location channels -> the root's displacement from rest, metres, y up."""
    d = rotations.rotate(skel.root_orientation, locations[:, 0])
    return rotations.rotate(Z_UP_TO_Y_UP, d) * metres_per_unit


def root_translation_from_abi(skel, translation, metres_per_unit):
    d = rotations.rotate(rotations.conjugate(Z_UP_TO_Y_UP), translation / metres_per_unit)
    return rotations.rotate(rotations.conjugate(skel.root_orientation), d)


def _bone_index(take):
    return {n: j for j, n in enumerate(take.names)}


def ranges_to_mask(obj, take, skel, ranges, use_descendants):
    """(T, J) uint8 mask, 1 = observed, from stored ranges; ranges outside the take are clipped."""
    T, J = take.frames, len(take.names)
    mask = np.ones((T, J), dtype=np.uint8)
    index = _bone_index(take)
    unknown = []
    for r in ranges:
        j = index.get(r.bone)
        if j is None:
            unknown.append(r.bone)
            continue
        a = max(r.frame_start - take.frame_start, 0)
        b = min(r.frame_end - take.frame_start, T - 1)
        if a > b:
            continue
        mask[a:b + 1, j] = 0
        if use_descendants:
            for k in skel.descendants(j):
                mask[a:b + 1, k] = 0
    return mask, unknown


def add_range(obj, bone, frame_start, frame_end, source="manual", score=0.0):
    s = obj.mab
    for r in s.ranges:
        if r.bone == bone and r.frame_start == frame_start and r.frame_end == frame_end:
            return r
    r = s.ranges.add()
    r.bone = bone
    r.frame_start = int(min(frame_start, frame_end))
    r.frame_end = int(max(frame_start, frame_end))
    r.source = source
    r.score = float(score)
    s.active_range = len(s.ranges) - 1
    # Tag the object so the next undo step records the new range.
    obj.update_tag()
    return r


def ranges_json(obj, take=None, only=None):
    """The stored ranges in DESIGN.md's JSON form (0-based take frames + scene frames)."""
    first = take.frame_start if take is not None else None
    out = []
    for r in (only if only is not None else obj.mab.ranges):
        start = first if first is not None else r.frame_start
        out.append({
            "bone": r.bone,
            "frame_start": int(r.frame_start - start),
            "frame_end": int(r.frame_end - start),
            "kind": r.source,
            "score": float(r.score),
            "scene_frame_start": int(r.frame_start),
            "scene_frame_end": int(r.frame_end),
        })
    return {"ranges": out}


def point_positions(skel, take, skeleton_handle, metres_per_unit):
    """World positions (T, P, 3), metres, y up, of the library skeleton's points (each joint's
    origin, then its end if it has one), by libmab's forward kinematics of the take's keys."""
    return native.skeleton_positions(
        skeleton_handle, take.rotations,
        root_translation_to_abi(skel, take.locations, metres_per_unit))


def _ancestors(parents, j):
    out = []
    p = parents[j]
    while p >= 0:
        out.append(p)
        p = parents[p]
    return out


def library_detect(scene, obj, take, skel, *, use_spikes, use_frozen, use_bone_length):
    """Spikes, frozen joints and bone-length jumps through libmab's take detection (the one
    `mab repair --detect` runs), as (bone, first, last, kind, score) with take-frame indices.
    The library reads a point only where the keys that move it are all there, reports a range
    on the bone whose rotation moves the point, and drops one under a range of the same kind on
    that bone or one above it (one wrong forearm moves every point of the hand)."""
    s = obj.mab
    ensure_units(scene, obj, skel)
    mpu = s.metres_per_unit
    with native.Skeleton(abi_skeleton(skel, mpu)) as handle:
        return native.detect_poses(
            handle, take.rotations, root_translation_to_abi(skel, take.locations, mpu),
            ~take.missing_mask(), s.fps,
            native.DetectOptions(
                spikes=use_spikes, spike_threshold=s.spike_threshold,
                frozen=use_frozen, frozen_min_frames=s.frozen_frames, frozen_speed=s.frozen_speed,
                bone_lengths=use_bone_length, bone_relative=s.bone_length_threshold,
            ),
        )


def detect(scene, obj, *, use_missing=True, use_spikes=True, use_frozen=True,
           use_bone_length=True, report=_report_default, replace=True):
    """Propose ranges: missing and frozen keys from the F-curves; spikes, frozen joints and
    bone-length jumps through libmab. Adds them to obj.mab.ranges; returns them as dicts."""
    take = read_take(obj)
    s = obj.mab
    found = []
    if use_missing:
        for j, a, b in take.missing_ranges():
            found.append((j, a, b, "missing", 1.0))
    if use_frozen:
        for j, a, b in take.frozen_ranges(s.frozen_frames):
            found.append((j, a, b, "frozen", float(b - a + 1)))
    if use_spikes or use_frozen or use_bone_length:
        skel = rig.Skeleton(obj, take.names, take.parents)
        from_keys = list(found)
        for r in library_detect(scene, obj, take, skel, use_spikes=use_spikes,
                                use_frozen=use_frozen, use_bone_length=use_bone_length):
            # What the keys already show (a hole, a held value) on this bone or one above it
            # is not reported again: its edges jolt every point below.
            chain = {r[0], *_ancestors(take.parents, r[0])}
            if not any(f[0] in chain and f[1] <= r[2] and r[1] <= f[2] for f in from_keys):
                found.append(r)
    if replace:
        # Earlier proposals are replaced; manual marks stay.
        keep = [(r.bone, r.frame_start, r.frame_end, r.source, r.score)
                for r in s.ranges if r.source == "manual"]
        s.ranges.clear()
        for bone, a, b, kind, score in keep:
            add_range(obj, bone, a, b, kind, score)
    out = []
    for j, a, b, kind, score in found:
        bone = take.names[j]
        add_range(obj, bone, take.scene_frame(a), take.scene_frame(b), kind, score)
        out.append({"bone": bone, "frame_start": a, "frame_end": b, "kind": kind,
                    "score": score, "scene_frame_start": take.scene_frame(a),
                    "scene_frame_end": take.scene_frame(b)})
    counts = {}
    for r in out:
        counts[r["kind"]] = counts.get(r["kind"], 0) + 1
    summary = ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) or "nothing"
    report("INFO", f"{obj.name}: detected {summary}")
    return out


class Result:
    def __init__(self):
        self.frames_filled = 0
        self.keys_written = 0
        self.bones = []
        self.unmapped = []
        self.timings = {}
        self.ranges = []
        self.original_action = None
        self.method = ""
        self.scheme = ""

    def as_dict(self):
        return {
            "frames_filled": self.frames_filled,
            "keys_written": self.keys_written,
            "bone_lengths": self.bones,
            "unmapped": self.unmapped,
            "timings_s": self.timings,
            "method": self.method,
            "mapping": self.scheme,
            "original_action": self.original_action,
            **self.ranges_dict(),
        }

    def ranges_dict(self):
        return {"ranges": self.ranges}


def repair(scene, obj, *, selected_only=None, method=None, model_path=None, max_gap=None,
           keep_original=None, progress=None, report=_report_default):
    """Fill every stored range (or the ticked ones) and write the repaired keys.

    Settings left as None come from obj.mab. `progress(fraction)` is called as work advances.
    Returns a Result; raises RepairError when nothing can be done.
    """
    progress = progress or (lambda f: None)
    check_editable(*armature_and_action(obj))
    s = obj.mab
    timings = {}
    t0 = time.perf_counter()
    take = read_take(obj)
    skel = rig.Skeleton(obj, take.names, take.parents)
    timings["read_keys"] = time.perf_counter() - t0
    progress(0.1)

    ensure_units(scene, obj, skel)
    selected_only = s.use_selected_only if selected_only is None else selected_only
    ranges = [r for r in s.ranges if r.select or not selected_only]
    if not ranges:
        raise RepairError(
            f"{obj.name}: no occluded ranges{' ticked' if selected_only else ''}: "
            "mark or detect some first"
        )
    mask, unknown = ranges_to_mask(obj, take, skel, ranges, s.use_descendants)
    for bone in unknown:
        report("WARNING", f"{obj.name}: range on bone {bone!r}, which the armature lacks, skipped")
    if mask.all():
        raise RepairError(f"{obj.name}: the ranges lie outside the action's frames")

    requested = method or s.method
    method = resolve_method(requested)
    if requested == "default" and method != "mab":
        report("INFO", f"{obj.name}: the library has no trained default model yet: "
                       f"repairing with {method}")
    model_path = model_file(obj) if model_path is None else model_path
    max_gap = s.max_gap if max_gap is None else max_gap
    keep_original = s.use_keep_original if keep_original is None else keep_original

    joint_map = user_joint_map(obj, take)
    if joint_map is not None and not any(joint_map.values()):
        raise RepairError(f"{obj.name}: the bone map places no model joint on this rig: use "
                          "Map Automatically, or fill in the rig points (Bone Mapping)")
    t1 = time.perf_counter()
    mpu = s.metres_per_unit
    args = (abi_skeleton(skel, mpu), take.rotations,
            root_translation_to_abi(skel, take.locations, mpu), mask)
    kwargs = dict(fps=s.fps, method=method,
                  model_path=bpy.path.abspath(model_path) if model_path else None,
                  max_gap=max_gap, mask_descendants=s.use_descendants, joint_map=joint_map)
    outcome = {}

    def work():
        try:
            outcome["out"] = native.repair(*args, **kwargs)
        except BaseException as exc:  # handed to Blender's thread below
            outcome["error"] = exc

    # The library call lets go of Python's lock: while it runs, this thread reads what the
    # write will need from the curves it can touch (only masked bones are ever rewritten).
    # The worker never touches Blender data.
    worker = threading.Thread(target=work, name="mab-repair", daemon=True)
    worker.start()
    try:
        t_pre = time.perf_counter()
        keyio.prefetch_for_write(take, (mask == 0).any(axis=0))
        timings["prefetch_keys"] = time.perf_counter() - t_pre
    finally:
        worker.join()
    if "error" in outcome:
        raise outcome["error"]
    out = outcome["out"]
    timings["library"] = time.perf_counter() - t1
    progress(0.7)

    result = Result()
    result.method = method
    result.scheme = out.scheme
    result.unmapped = list(out.unmapped)
    for bone in out.unmapped:
        report("WARNING", f"{obj.name}: bone {bone!r} maps to no model joint: left untouched")

    t2 = time.perf_counter()
    if keep_original:
        copy = take.action.copy()
        copy.name = f"{take.action.name}.orig"
        copy.use_fake_user = True
        result.original_action = copy.name
    write = out.changed.astype(bool)
    new_locations = take.locations.copy()
    if take.has_location[0]:
        new_locations[:, 0] = root_translation_from_abi(skel, out.root_translations, mpu)
    result.keys_written = keyio.write_bones(take, out.rotations, new_locations, write)
    timings["write_keys"] = time.perf_counter() - t2
    timings["total"] = time.perf_counter() - t0
    progress(1.0)

    result.frames_filled = int(write.any(axis=1).sum())
    result.bones = [dict(b) for b in out.bones]
    result.timings = timings
    result.ranges = ranges_json(obj, take, ranges)["ranges"]
    store_report(obj, result)
    report("INFO", summary_line(obj, result))
    for b in result.bones:
        report("INFO", f"  {b['bone']}: bone length off by {b['mean_mm']:.1f} mm mean, "
                       f"{b['max_mm']:.1f} mm max ({b['mean_percent']:.1f}% / {b['max_percent']:.1f}%)")
    return result


def summary_line(obj, result):
    worst = max(result.bones, key=lambda b: b["max_mm"], default=None)
    tail = f"; worst bone length {worst['bone']} {worst['max_mm']:.1f} mm" if worst else ""
    return (f"{obj.name}: {result.method} filled {result.frames_filled} frames, "
            f"{result.keys_written} keys written{tail}")


def store_report(obj, result):
    s = obj.mab
    s.report.clear()
    for b in result.bones:
        item = s.report.add()
        item.bone = b["bone"]
        item.mean_mm = b["mean_mm"]
        item.max_mm = b["max_mm"]
        item.mean_pct = b["mean_percent"]
        item.max_pct = b["max_percent"]
    s.frames_filled = result.frames_filled
    s.mapping_scheme = result.scheme
    s.unmapped = ", ".join(result.unmapped)
    s.last_message = summary_line(obj, result)


def user_joint_map(obj, take=None):
    """The mapping shown and edited in the panel ({model joint: rig point}) when the user chose
    to use it, else None (the library's built-in rules, the same map unedited)."""
    s = obj.mab
    if not s.use_edited_map or not len(s.bone_map):
        return None
    return {m.joint: m.point for m in s.bone_map}


def _map_model(obj):
    """The model whose joints the map is for: the one a MAB repair would use, else None (the
    classical fills read a map against CMU's 31 joints)."""
    s = obj.mab
    if resolve_method(s.method) != "mab":
        return None
    path = model_file(obj)
    return native.model(bpy.path.abspath(path) if path else None)


def model_file(obj):
    """The model file chosen in the panel ('' = the library's embedded default)."""
    from . import models

    return models.chosen_path(obj.mab)


def refresh_mapping(obj, scene=None, model_handle=False):
    """Fill the panel's map from mab_skeleton_map (the library's built-in rules), keeping every
    entry the user changed. Returns (mapped joints, rig bones no joint maps to)."""
    s = obj.mab
    scene = scene or bpy.context.scene
    names, parents = keyio.bone_order(obj.data)
    skel = rig.Skeleton(obj, names, parents)
    ensure_units(scene, obj, skel)
    if model_handle is False:
        model_handle = _map_model(obj)
    edited = {m.joint: m.point for m in s.bone_map if m.point != m.auto_point}
    with native.Skeleton(abi_skeleton(skel, s.metres_per_unit)) as handle:
        auto = native.skeleton_map(handle, model_handle)
        points = list(handle.point_names)
    joints = native.model_joints(model_handle)
    s.rig_points.clear()
    for p in points:
        s.rig_points.add().name = p
    s.bone_map.clear()
    for joint, k in zip(joints, auto):
        item = s.bone_map.add()
        item.joint = joint
        item.auto_point = points[k] if 0 <= k < len(points) else ""
        item.point = edited.get(joint, item.auto_point)
    return mapping_summary(obj, names)


def mapping_summary(obj, names=None):
    """(mapped joint count, bones of the rig that no mapped point belongs to)."""
    s = obj.mab
    if names is None:
        names, _ = keyio.bone_order(obj.data)
    used = {m.point for m in s.bone_map if m.point}
    # A point is a bone's origin (its name) or its end ('<name>_end').
    used_bones = {p[:-4] if p.endswith("_end") and p[:-4] in names else p for p in used}
    unmapped = [n for n in names if n not in used_bones]
    s.unmapped_bones = ", ".join(unmapped)
    return len(used), unmapped
