"""Reading an armature's action into arrays and writing repaired keys back.

Everything moves through `foreach_get` / `foreach_set` with float32 buffers (Blender stores keys
as float32, so a value read and written back keeps its bits); no key is touched one at a time
except where Blender offers no bulk path.

A *take* is one armature object with its action. Its frames are the integer scene frames from
the first to the last key of the bones' rotation and location curves.
"""

import time

import numpy as np

import bpy

from . import compat
from . import rotations

ROTATION_PATHS = {
    "QUATERNION": ("rotation_quaternion", 4),
    "AXIS_ANGLE": ("rotation_axis_angle", 4),
}
# A curve counts as mocap (one key per frame) when it keys at least this share of the take's
# frames; only such curves report frames without keys as missing.
DENSE_SHARE = 0.5


# Seconds spent inside Blender's own key calls (foreach_get/foreach_set/fcurve.update), as
# opposed to the add-on's conversions around them; the benchmark reports the split.
blender_seconds = {"read": 0.0, "write": 0.0, "prefetch": 0.0}
# Seconds spent converting rotations (stored channels <-> quaternions) inside the key phases.
convert_seconds = {"read": 0.0, "write": 0.0}


def _timed(kind, fn, *args):
    t = time.perf_counter()
    fn(*args)
    blender_seconds[kind] += time.perf_counter() - t


class TakeError(Exception):
    """A take that cannot be read or written, with a message for the user."""


def rotation_path(mode):
    if mode in ROTATION_PATHS:
        return ROTATION_PATHS[mode]
    if mode in rotations.EULER_ORDERS:
        return ("rotation_euler", 3)
    raise TakeError(f"rotation mode {mode!r} is not supported")


def bone_order(armature):
    """Bone names with every parent before its children, and each bone's parent index."""
    bones = list(armature.bones)
    index = {}
    names = []
    parents = []
    pending = list(bones)
    # Armature bones are normally listed parents first; sort anyway, a rig edited by hand may not.
    while pending:
        rest = []
        for b in pending:
            if b.parent is None or b.parent.name in index:
                index[b.name] = len(names)
                names.append(b.name)
                parents.append(-1 if b.parent is None else index[b.parent.name])
            else:
                rest.append(b)
        if len(rest) == len(pending):
            raise TakeError("the armature's bone hierarchy has a cycle")
        pending = rest
    return names, parents


class Curves:
    """The F-curves of one bone that the repair reads and writes."""

    __slots__ = ("rotation", "location", "mode")

    def __init__(self, mode, rotation, location):
        self.mode = mode
        self.rotation = rotation
        self.location = location


def _curve_table(obj, action):
    table = {}
    for fc in compat.fcurves(obj, action):
        table[(fc.data_path, fc.array_index)] = fc
    return table


def bone_curves(obj, action, names):
    table = _curve_table(obj, action)
    out = []
    for name in names:
        pb = obj.pose.bones[name]
        path, count = rotation_path(pb.rotation_mode)
        base = f'pose.bones["{bpy.utils.escape_identifier(name)}"].'
        rot = [table.get((base + path, i)) for i in range(count)]
        loc = [table.get((base + "location", i)) for i in range(3)]
        out.append(Curves(pb.rotation_mode, rot, loc))
    return out


def read_keys(fc):
    """(frames, values) of a curve's keys as float32 arrays (views of one interleaved buffer)."""
    n = len(fc.keyframe_points)
    co = np.empty(2 * n, dtype=np.float32)
    _timed("read", fc.keyframe_points.foreach_get, "co", co)
    return co[0::2], co[1::2]


def _raw(known):
    """The interleaved buffer a read_keys pair views, or None."""
    base = known[0].base
    if base is not None and base is known[1].base and base.size == 2 * len(known[0]) \
            and base.dtype == np.float32 and base.flags.c_contiguous:
        return base
    return None


class Take:
    """One armature's action as arrays, frame index 0 = scene frame `frame_start`.

    rotations: (T, J, 4) local quaternions (w, x, y, z), relative to each bone's rest pose,
      exactly what Blender's pose uses (the bone's matrix_basis rotation).
    locations: (T, J, 3) each bone's location channels (matrix_basis translation).
    keyed: (T, J) bool, True where every rotation curve of the bone (and, for a bone with
      location curves, every one of them) has a key on that frame, or the bone is not animated.
    dense: (J,) bool, True for a bone whose curves are mocap-like (a key on most frames).
    """

    def __init__(self, obj, action):
        if obj is None or obj.type != "ARMATURE":
            raise TakeError("the active object is not an armature")
        if action is None:
            raise TakeError(f"armature {obj.name!r} has no action")
        self.obj = obj
        self.action = action
        self.names, self.parents = bone_order(obj.data)
        self.curves = bone_curves(obj, action, self.names)
        self._read()

    @property
    def frames(self):
        return self.frame_end - self.frame_start + 1

    def _all_curves(self):
        for c in self.curves:
            for fc in c.rotation + c.location:
                if fc is not None:
                    yield fc

    def _read(self):
        # One float32 buffer per curve, filled by a single foreach_get; everything after works
        # on all curves at once. Per-curve Python is limited to that call and a few slices.
        rot_rows, loc_rows, sources = [], [], []
        for c in self.curves:
            rot_rows.append(list(range(len(sources), len(sources) + len(c.rotation))))
            sources.extend(c.rotation)
            loc_rows.append(list(range(len(sources), len(sources) + 3)))
            sources.extend(c.location)
        keys = {}
        lo, hi = None, None
        for fc in sources:
            if fc is None:
                continue
            f, v = read_keys(fc)
            keys[id(fc)] = (f, v)
            if len(f):
                # Blender keeps keys sorted, so the ends bound the curve; a curve left unsorted
                # by a script is caught by the check and measured in full.
                fmin, fmax = float(f[0]), float(f[-1])
                if fmin > fmax or (len(f) > 2 and not (f[0] <= f[len(f) // 2] <= f[-1])):
                    fmin, fmax = float(f.min()), float(f.max())
                lo = fmin if lo is None else min(lo, fmin)
                hi = fmax if hi is None else max(hi, fmax)
        if lo is None:
            raise TakeError(f"action {self.action.name!r} has no keys on the bones of {self.obj.name!r}")
        # The keys as read, so a write that follows needs not read them again; `_exact`: the
        # curves keyed on every take frame and nothing else.
        self._keys = keys
        self._exact = set()
        self._prefetched = {}
        self.frame_start = int(np.floor(lo + 1e-3))
        self.frame_end = int(np.ceil(hi - 1e-3))
        T, J = self.frames, len(self.names)
        frame_numbers = np.arange(self.frame_start, self.frame_end + 1, dtype=np.float32)

        # Every channel of every bone as one row (rotation channels as stored, then location),
        # float32 like the keys themselves.
        values = np.empty((len(sources), T), dtype=np.float32)
        present = np.zeros(len(sources), dtype=bool)
        row_keyed = {}
        row_dense = np.zeros(len(sources), dtype=bool)
        for r, fc in enumerate(sources):
            if fc is None:
                continue
            present[r] = True
            f, v = keys[id(fc)]
            if len(f) == T and f[0] == frame_numbers[0] and f[-1] == frame_numbers[-1] \
                    and np.array_equal(f, frame_numbers):
                # One key on every frame, the common case of captured motion.
                values[r] = v
                row_dense[r] = True
                self._exact.add(id(fc))
                continue
            idx = np.rint(f).astype(np.int64) - self.frame_start
            on_frame = (np.abs(f - np.rint(f)) < 1e-3) & (idx >= 0) & (idx < T)
            has = np.zeros(T, dtype=bool)
            out = values[r]
            out[idx[on_frame]] = v[on_frame]
            has[idx[on_frame]] = True
            # Frames between keys hold what Blender plays there: only sparse curves pay for this.
            for t in np.flatnonzero(~has):
                out[t] = fc.evaluate(float(frame_numbers[t]))
            row_keyed[r] = has
            row_dense[r] = bool(has.sum() >= DENSE_SHARE * T)
        # Channels without a curve hold the pose's current value.
        for j, name in enumerate(self.names):
            pb = self.obj.pose.bones[name]
            c = self.curves[j]
            for rows, current in ((rot_rows[j], getattr(pb, rotation_path(c.mode)[0])),
                                  (loc_rows[j], pb.location)):
                for i, r in enumerate(rows):
                    if not present[r]:
                        values[r] = current[i]

        keyed = np.ones((J, T), dtype=bool)
        self.dense = np.zeros(J, dtype=bool)
        self.has_location = np.array([bool(present[rows].any()) for rows in loc_rows], dtype=bool)
        for j in range(J):
            rows = rot_rows[j] + loc_rows[j]
            self.dense[j] = bool(row_dense[rows].any())
            for r in rows:
                has = row_keyed.get(r)
                if has is not None:
                    keyed[j] &= has
        self.keyed = np.ascontiguousarray(keyed.T)
        self._values = values
        # Views, no copies (a bone's rows are consecutive): (T, channels) per bone.
        self.channels = [values[rows[0]:rows[-1] + 1].T for rows in rot_rows]

        self.locations = np.zeros((T, J, 3), dtype=np.float64)
        for j in np.flatnonzero(self.has_location):
            self.locations[:, j] = values[loc_rows[j][0]:loc_rows[j][-1] + 1].T
        # float32: what the keys hold and what the library takes.
        self.rotations = np.empty((T, J, 4), dtype=np.float32)
        modes = {}
        for j, c in enumerate(self.curves):
            modes.setdefault(c.mode, []).append(j)
        t_convert = time.perf_counter()
        for mode, idx in modes.items():
            # (bones, channels, T): each channel a contiguous row per bone.
            block = values[np.array([rot_rows[j] for j in idx])]
            if mode in ("QUATERNION", "AXIS_ANGLE"):
                conv = rotations.normalize if mode == "QUATERNION" else rotations.from_axis_angle
                q = conv(np.transpose(block, (2, 0, 1)))
                if len(idx) == J:
                    self.rotations[:] = q
                else:
                    self.rotations[:, idx] = q
                continue
            comps = rotations.from_euler_split(block[:, 0], block[:, 1], block[:, 2], mode)
            # One strided copy per component straight into the (T, J, 4) layout.
            target = self.rotations if len(idx) == J else np.empty((T, len(idx), 4), np.float32)
            for c in range(4):
                target[:, :, c] = comps[c].T
            if target is not self.rotations:
                self.rotations[:, idx] = target
        convert_seconds["read"] += time.perf_counter() - t_convert

    def cached_keys(self, fc):
        """The (frames, values) read for `fc` (used once: a written curve is read afresh)."""
        return self._keys.pop(id(fc), None)

    def prefetched(self, fc):
        """(types, interpolation) read ahead by prefetch_for_write (used once), or None."""
        return self._prefetched.pop(id(fc), None)

    def exact_curve(self, fc):
        """True when `fc` had, as read, one key on each take frame and no other key."""
        return id(fc) in self._exact

    def scene_frame(self, index):
        return self.frame_start + int(index)

    def missing_mask(self):
        """(T, J) bool: frames a mocap-like bone has no key on. A sparse curve (keyed by
        hand, or thinned by an exporter) has no missing frames: Blender's interpolation
        between its keys is the motion."""
        return ~self.keyed & self.dense[None, :]

    def missing_ranges(self):
        """(bone index, first, last) take-frame runs where a mocap-like bone lacks keys."""
        out = []
        for j in np.flatnonzero(self.dense):
            missing = ~self.keyed[:, j]
            for first, last in runs(missing):
                out.append((int(j), first, last))
        return out


    def frozen_ranges(self, min_frames):
        """(bone index, first, last) runs of at least `min_frames` frames over which every
        rotation channel of a mocap-like bone repeats its value exactly.

        Captured motion never repeats a float to the bit for long (noise alone moves it), so
        such a run is a solver holding its last good value. A bone that holds still for most
        of the take is unanimated rather than frozen and is left out.
        """
        out = []
        for j in np.flatnonzero(self.dense):
            ch = self.channels[j].astype(np.float32)
            same = np.all(ch[1:] == ch[:-1], axis=1) & self.keyed[1:, j] & self.keyed[:-1, j]
            if same.sum() >= 0.9 * max(len(same), 1):
                continue
            for first, last in runs(same):
                if last + 1 - first + 1 >= min_frames:
                    out.append((int(j), first, last + 1))
        return out


def runs(flags):
    """Inclusive (first, last) index pairs of the True runs of a 1-D bool array."""
    flags = np.asarray(flags, dtype=bool)
    if not flags.any():
        return []
    padded = np.concatenate(([False], flags, [False]))
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(a), int(b) - 1) for a, b in zip(edges[0::2], edges[1::2])]


class Journal:
    """What a write changed, so that a write failing halfway can put every curve back.

    Each curve is recorded before its first change: its keys (co, type, interpolation and,
    where the write moves them, handles) and how many there were; curves the write created are
    removed again. Costs nothing extra on the common path: the arrays are the ones the write
    reads anyway.
    """

    def __init__(self, action, obj):
        self.action = action
        self.obj = obj
        self.entries = []
        self.created = []

    def record(self, fc, n, **arrays):
        self.entries.append((fc, n, {k: np.array(v, copy=True) for k, v in arrays.items()}))

    def roll_back(self):
        for fc, n, arrays in reversed(self.entries):
            kp = fc.keyframe_points
            if len(kp) > n:
                # The added keys: every frame not among the recorded ones.
                old = set(np.round(arrays["co"][0::2], 3).tolist())
                co = np.empty(2 * len(kp), dtype=np.float32)
                kp.foreach_get("co", co)
                extra = [i for i, f in enumerate(np.round(co[0::2], 3).tolist()) if f not in old]
                for i in reversed(extra):
                    kp.remove(kp[i], fast=True)
            for name, a in arrays.items():
                if len(kp) * (2 if name in ("co", "handle_left", "handle_right") else 1) == a.size:
                    kp.foreach_set(name, a)
            fc.update()
        for fc in reversed(self.created):
            compat.remove_fcurve(self.obj, self.action, fc)
        self.action.update_tag()


def prefetch_for_write(take, bones):
    """Read, for the curves of `bones` ((J,) bool), the key types and interpolation a write
    needs, ahead of it (core.repair does this while the library works)."""
    for j in np.flatnonzero(bones):
        c = take.curves[j]
        for fc in c.rotation + (c.location if take.parents[j] < 0 else []):
            if fc is None or id(fc) in take._prefetched:
                continue
            kp = fc.keyframe_points
            n = len(kp)
            ktype = np.empty(n, dtype=np.uint8)
            interp = np.empty(n, dtype=np.uint8)
            _timed("prefetch", kp.foreach_get, "type", ktype)
            _timed("prefetch", kp.foreach_get, "interpolation", interp)
            take._prefetched[id(fc)] = (ktype, interp)


def _merge_keys(fc, frames, values, key_type_value, known=None, exact_start=None,
                journal=None, prefetched=None):
    """Put keys (frames[i], values[i]) on `fc`: existing keys on those frames take the new
    value, missing ones are added; every other key keeps its exact value, type and handles.

    `known`: the curve's (frames, values) as last read, when nothing has changed it since.
    `exact_start`: the first frame, when `known` holds one key on every frame from it (captured
    motion): each frame's key is then found by subtraction, and no key is added.
    Keyframe types and interpolation move as uint8 (their storage: Blender's fast path, ten
    times quicker than int32 buffers). Handles are carried only where a Bezier key could use
    them; a curve that gains no key and has no Bezier key needs no fcurve.update().
    """
    kp = fc.keyframe_points
    n = len(kp)
    if exact_start is not None and known is not None and len(known[0]) == n and n:
        frames = np.asarray(frames, dtype=np.float32)
        idx = np.rint(frames - np.float32(exact_start)).astype(np.int64)
        if len(idx) and idx.min() >= 0 and idx.max() < n:
            if prefetched is not None and len(prefetched[0]) == n:
                ktype, interp = prefetched
            else:
                ktype = interp = None
            if interp is None:
                interp = np.empty(n, dtype=np.uint8)
                _timed("write", kp.foreach_get, "interpolation", interp)
            if not np.any(interp == compat.BEZIER_VALUE):
                raw = _raw(known)
                if raw is not None:
                    co = raw.copy()
                else:
                    co = np.empty(2 * n, dtype=np.float32)
                    co[0::2], co[1::2] = known
                if ktype is None:
                    ktype = np.empty(n, dtype=np.uint8)
                    _timed("write", kp.foreach_get, "type", ktype)
                if journal is not None:
                    journal.record(fc, n, co=co, type=ktype)
                co[2 * idx + 1] = values
                ktype[idx] = key_type_value
                _timed("write", kp.foreach_set, "co", co)
                _timed("write", kp.foreach_set, "type", ktype)
                return len(idx), 0
    frames = np.asarray(frames, dtype=np.float32)
    values = np.asarray(values, dtype=np.float32)
    co = np.empty(2 * n, dtype=np.float32)
    ktype = np.empty(n, dtype=np.uint8)
    interp = np.empty(n, dtype=np.uint8)
    if known is not None and len(known[0]) == n:
        co[0::2], co[1::2] = known
    elif n:
        _timed("write", kp.foreach_get, "co", co)
    if n:
        _timed("write", kp.foreach_get, "type", ktype)
        _timed("write", kp.foreach_get, "interpolation", interp)
    old_f = co[0::2]
    # Keys are sorted after every fcurve.update(); find each frame's key by value.
    if n and np.all(old_f[1:] >= old_f[:-1]):
        order = None
        sorted_f = old_f
    else:
        order = np.argsort(old_f, kind="stable")
        sorted_f = old_f[order]
    if n:
        pos = np.clip(np.searchsorted(sorted_f, frames), 0, n - 1)
        # searchsorted finds the first key at or after the frame; the one before may be nearer.
        prev = np.clip(pos - 1, 0, n - 1)
        pos = np.where(np.abs(sorted_f[prev] - frames) < np.abs(sorted_f[pos] - frames), prev, pos)
        hit = np.abs(sorted_f[pos] - frames) < 1e-3
        hit_idx = pos[hit] if order is None else order[pos[hit]]
    else:
        hit = np.zeros(len(frames), dtype=bool)
        hit_idx = np.zeros(0, dtype=np.int64)

    bezier = bool(n) and bool(np.any(interp == compat.BEZIER_VALUE))
    if journal is not None:
        journal.record(fc, n, co=co, type=ktype, interpolation=interp)
    dy = values[hit] - co[2 * hit_idx + 1]
    co[2 * hit_idx + 1] = values[hit]
    ktype[hit_idx] = key_type_value
    new_f = frames[~hit]
    new_v = values[~hit]
    m = len(new_f)
    if bezier or m:
        hl = np.empty(2 * n, dtype=np.float32)
        hr = np.empty(2 * n, dtype=np.float32)
        if n:
            _timed("write", kp.foreach_get, "handle_left", hl)
            _timed("write", kp.foreach_get, "handle_right", hr)
            if journal is not None:
                journal.entries[-1][2].update(handle_left=hl.copy(), handle_right=hr.copy())
        # Replaced keys move with their handles, so a Bezier key keeps its shape.
        hl[2 * hit_idx + 1] += dy
        hr[2 * hit_idx + 1] += dy
    if m:
        # New keys take the interpolation of the key before them (mocap is usually LINEAR).
        if n:
            before = np.clip(np.searchsorted(sorted_f, new_f) - 1, 0, n - 1)
            new_interp = interp[before if order is None else order[before]]
        else:
            new_interp = np.full(m, compat.LINEAR_VALUE, dtype=np.uint8)
        _timed("write", kp.add, m)
        third = np.float32(1.0 / 3.0)
        co = np.concatenate((co, np.stack((new_f, new_v), axis=-1).ravel()))
        hl = np.concatenate((hl, np.stack((new_f - third, new_v), axis=-1).ravel()))
        hr = np.concatenate((hr, np.stack((new_f + third, new_v), axis=-1).ravel()))
        ktype = np.concatenate((ktype, np.full(m, key_type_value, dtype=np.uint8)))
        interp = np.concatenate((interp, new_interp.astype(np.uint8)))
        _timed("write", kp.foreach_set, "interpolation", interp)
    _timed("write", kp.foreach_set, "co", co)
    _timed("write", kp.foreach_set, "type", ktype)
    if bezier or m:
        _timed("write", kp.foreach_set, "handle_left", hl)
        _timed("write", kp.foreach_set, "handle_right", hr)
        # Sorts the added keys into place and recomputes automatic handles.
        _timed("write", fc.update)
    return int(hit.sum()), m


def _ensure_curve(take, j, kind, i, journal=None):
    c = take.curves[j]
    fc = (c.rotation if kind == "rotation" else c.location)[i]
    if fc is not None:
        return fc
    name = take.names[j]
    path = rotation_path(c.mode)[0] if kind == "rotation" else "location"
    data_path = f'pose.bones["{bpy.utils.escape_identifier(name)}"].{path}'
    fc = compat.new_fcurve(take.obj, take.action, data_path, i, name)
    if journal is not None:
        journal.created.append(fc)
    (c.rotation if kind == "rotation" else c.location)[i] = fc
    return fc


def _neighbour_reference(values, write, periodic=False):
    """What a repaired run should stay near, on the frames where `write` is True (in order):
    over each run, the straight line between the values on the frames just outside it. With
    `periodic` (Euler angles) the far end is taken within pi of the near one, so the line
    does not sweep through a full turn where the stored curve wrapped."""
    T = values.shape[0]
    idx = np.flatnonzero(write)
    if not len(idx):
        return np.zeros((0,) + values.shape[1:])
    new_run = np.ones(len(idx), dtype=bool)
    new_run[1:] = idx[1:] != idx[:-1] + 1
    run = np.cumsum(new_run) - 1
    first = idx[new_run]
    last = idx[np.append(new_run[1:], True)]
    lo, hi = first - 1, last + 1
    has_lo, has_hi = lo >= 0, hi < T
    # A run at the take's edge holds the value on its one inner side.
    a_idx = np.where(has_lo, lo, np.where(has_hi, hi, first))
    b_idx = np.where(has_hi, hi, a_idx)
    a = np.asarray(values[a_idx], dtype=np.float64)
    b = np.asarray(values[b_idx], dtype=np.float64)
    if periodic:
        b = rotations.wrap_near(b, a)
    w = ((idx - first[run] + 1) / (last - first + 2)[run])[:, None]
    return a[run] * (1 - w) + b[run] * w


def write_bones(take, new_rotations, new_locations, write, key_type_value=None):
    """Write repaired channels back on the frames where `write` (T, J) is True.

    new_rotations (T, J, 4) local quaternions, new_locations (T, J, 3) location channels;
    only bones with a True in `write` are touched, and of those only the marked frames; the
    location channels only of a root bone that has location curves. Returns keys written.
    """
    if key_type_value is None:
        key_type_value = compat.GENERATED_KEY_VALUE
    journal = Journal(take.action, take.obj)
    try:
        written = _write_bones(take, new_rotations, new_locations, write, key_type_value, journal)
    except BaseException:
        # Halfway is never left behind: the curves go back to what they were, and the error
        # goes on to the caller (which reports it; no undo step is made for a failed repair).
        journal.roll_back()
        raise
    # Bulk writes do not tag the action as changed; undo, which keeps untagged data-blocks
    # as they are in memory, would then not restore it.
    take.action.update_tag()
    return written


def _convert_for_curves(mode, q, ref):
    """Quaternions (n, 4) to the bone's channels for `mode`, near `ref` where it matters."""
    if mode == "QUATERNION":
        return rotations.align_signs(rotations.normalize(q), ref)
    if mode == "AXIS_ANGLE":
        return rotations.to_axis_angle(q)
    return rotations.to_euler_near(q, mode, ref)


def _write_bones(take, new_rotations, new_locations, write, key_type_value, journal):
    frames_all = np.arange(take.frame_start, take.frame_end + 1, dtype=np.float32)
    bones = np.flatnonzero(write.any(axis=0))
    t_convert = time.perf_counter()
    # Every bone's repaired frames in its own channels, continuous with the keys around them;
    # converted in one call per rotation mode (per-bone calls cost more in overhead than work).
    parts = {}
    for j in bones:
        c = take.curves[j]
        w = write[:, j]
        if c.mode == "QUATERNION":
            ref = _neighbour_reference(take.rotations[:, j], w)
        elif c.mode == "AXIS_ANGLE":
            ref = None
        else:
            ref = _neighbour_reference(take.channels[j], w, periodic=True)
        parts.setdefault(c.mode, []).append((j, new_rotations[w, j], ref))
    chans_of = {}
    for mode, items in parts.items():
        q = np.concatenate([it[1] for it in items])
        ref = None if mode == "AXIS_ANGLE" else np.concatenate([it[2] for it in items])
        chans = _convert_for_curves(mode, q, ref)
        at = 0
        for j, qj, _ in items:
            chans_of[j] = chans[at:at + len(qj)]
            at += len(qj)
    convert_seconds["write"] += time.perf_counter() - t_convert
    written = 0
    for j in bones:
        w = write[:, j]
        frames = frames_all[w]
        chans = chans_of[j]
        for i in range(chans.shape[-1]):
            fc = _ensure_curve(take, j, "rotation", i, journal)
            exact = take.frame_start if take.exact_curve(fc) else None
            written += sum(_merge_keys(fc, frames, chans[:, i], key_type_value,
                                       take.cached_keys(fc), exact, journal,
                                       take.prefetched(fc)))
        # Only the root's location is part of the repair (the ABI carries no other bone's).
        if take.has_location[j] and take.parents[j] < 0:
            for i in range(3):
                fc = _ensure_curve(take, j, "location", i, journal)
                exact = take.frame_start if take.exact_curve(fc) else None
                written += sum(_merge_keys(fc, frames, new_locations[w, j, i], key_type_value,
                                           take.cached_keys(fc), exact, journal,
                                           take.prefetched(fc)))
    return written
