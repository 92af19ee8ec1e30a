"""The one module that loads libmab (ctypes) and wraps its calls.

It is loaded once per Blender session and never reloaded: a reloaded ctypes module would keep
the old library mapped anyway, so a new `.so` needs a restart (BLENDER_NOTES.md).

Where the library is looked for, in order:
  1. the path in the MAB_LIBRARY environment variable;
  2. the add-on's own `lib/` folder (what the build script puts in the zips);
  3. `target/release/` of the source tree the add-on sits in (tests run from the tree).
"""

import ctypes
import json
import os
import sys

import numpy as np

LIBRARY_NAMES = {"linux": "libmab.so", "darwin": "libmab.dylib", "win32": "mab.dll"}
# The ABI version this module was written against (cbindings/mab.h): 2 adds
# mab_skeleton_map, the automatic bone mapping the panel shows; within 3, the add-on needs
# mab_skeleton_positions and mab_detect_poses (its kinematics and Detect are the library's).
EXPECTED_ABI_VERSION = 3

_state = {"lib": None, "error": None, "path": None, "tried": None}


class LibraryError(Exception):
    """libmab could not be loaded or used; the message says what was tried."""


class MabError(Exception):
    """A libmab call returned a failure status."""

    def __init__(self, status, name, message):
        super().__init__(message)
        self.status = status
        self.name = name


def _library_file():
    for prefix, name in LIBRARY_NAMES.items():
        if sys.platform.startswith(prefix):
            return name
    return "libmab.so"


def candidate_paths():
    """Every path the loader tries, in order, with where each comes from."""
    here = os.path.dirname(os.path.abspath(__file__))
    name = _library_file()
    out = []
    env = os.environ.get("MAB_LIBRARY")
    if env:
        out.append((env, "MAB_LIBRARY"))
    out.append((os.path.join(here, "lib", name), "add-on lib/"))
    # addon/mab_repair -> the repository root two levels up.
    root = os.path.dirname(os.path.dirname(here))
    out.append((os.path.join(root, "target", "release", name), "source tree"))
    return out


def _load():
    tried = []
    for path, origin in candidate_paths():
        if not os.path.isfile(path):
            tried.append(f"{path} ({origin}: not found)")
            continue
        try:
            lib = ctypes.CDLL(path)
        except OSError as exc:
            tried.append(f"{path} ({origin}: {exc})")
            continue
        try:
            abi = lib.mab_abi_version
        except AttributeError:
            tried.append(f"{path} ({origin}: no mab_abi_version, not libmab)")
            continue
        abi.restype = ctypes.c_uint32
        abi.argtypes = []
        version = int(abi())
        if version != EXPECTED_ABI_VERSION:
            tried.append(
                f"{path} ({origin}: ABI version {version}, this add-on needs {EXPECTED_ABI_VERSION})"
            )
            continue
        try:
            _bind(lib)
        except LibraryError as exc:
            tried.append(f"{path} ({origin}: {exc})")
            continue
        return lib, path, tried
    raise LibraryError(
        "libmab could not be loaded; tried:\n  " + "\n  ".join(tried)
        + "\nBuild it with scripts/build_addon.sh or set MAB_LIBRARY to its path."
    )


def library():
    """The loaded library; raises LibraryError naming every path tried."""
    if _state["lib"] is not None:
        return _state["lib"]
    if _state["error"] is not None:
        raise LibraryError(_state["error"])
    try:
        lib, path, tried = _load()
    except LibraryError as exc:
        _state["error"] = str(exc)
        raise
    _state.update(lib=lib, path=path, tried=tried)
    return lib


def available():
    try:
        library()
        return True
    except LibraryError:
        return False


def load_error():
    """Why the library is not loaded ('' when it is)."""
    try:
        library()
        return ""
    except LibraryError as exc:
        return str(exc)


def library_path():
    return _state["path"]


# ---------------------------------------------------------------------------------------------
# The ABI (cbindings/mab.h). Structs mirror the header field for field.

c_size = ctypes.c_size_t
c_f32p = ctypes.POINTER(ctypes.c_float)
c_u8p = ctypes.POINTER(ctypes.c_uint8)
c_i32p = ctypes.POINTER(ctypes.c_int32)
c_charp = ctypes.c_char_p

EDGE_FILL = 0
RANGE_KIND = {0: "spike", 1: "frozen", 2: "bone_length"}
STATUS_UNKNOWN_JOINT = 5
STATUS_NO_DEFAULT_MODEL = 9
STATUS_BUFFER_TOO_SMALL = 10
STATUS_CANCELLED = 11
ERR_LEN = 4096


# The header's field types by short name, for the struct table below.
_C_TYPES = {"u8": ctypes.c_uint8, "u32": ctypes.c_uint32, "u64": ctypes.c_uint64,
            "size": c_size, "f64": ctypes.c_double, "str": ctypes.c_char_p}


def _struct(name, fields):
    """A ctypes.Structure `name` with `fields`, "field:type ..." in the header's order (a
    type is a _C_TYPES name or a struct made earlier)."""
    layout = [(field, _C_TYPES[kind]) for field, kind in (f.split(":") for f in fields.split())]
    cls = type(name, (ctypes.Structure,), {"_fields_": layout})
    _C_TYPES[name] = cls
    return cls


MethodInfoC = _struct("MethodInfoC", "value:u32 name:str label:str description:str needs_model:u8")
FillOptions = _struct("FillOptions",
                      "method:u32 edge:u32 max_gap:size confidence_passes:u32 fps:f64")
RepairOptions = _struct("RepairOptions", "fill:FillOptions mask_descendants:u8")
BoneReport = _struct("BoneReport", "joint:size frames_filled:size reference_mm:f64 mean_mm:f64 "
                                   "max_mm:f64 mean_percent:f64 max_percent:f64")
RepairCounts = _struct("RepairCounts",
                       "frames:size joints:size bones:size unmapped:size changed:size filled:size")
DetectOptionsC = _struct(
    "DetectOptionsC", "spikes:u8 frozen:u8 bone_lengths:u8 spike_threshold:f64 frozen_speed:f64 "
    "neighbour_speed:f64 frozen_min_frames:size bone_relative:f64 bone_absolute:f64 "
    "spike_min_jump:f64")
Range = _struct("Range", "point:size first_frame:size last_frame:size kind:u32 score:f64")
ModelInfo = _struct("ModelInfo", "joints:size window:size fps:f64 parameters:size")
MotionInfo = _struct("MotionInfo", "frames:size joints:size points:size fps:f64")
TrainOptions = _struct("TrainOptions", "epochs:size batch:size learning_rate:f64 lambda:f64 "
                                       "seed:u64 max_steps_per_epoch:size mask_variants:size")
LayoutNames = _struct("LayoutNames", "root:str left_shoulder:str right_shoulder:str head:str "
                                     "left_foot:str right_foot:str")
TrainerInfo = _struct("TrainerInfo", "clips:size frames_given:size frames_used:size joints:size "
                                     "new_joint_set:u8")


# bool (*)(void *user, size_t epoch, size_t step, double loss): false cancels the run.
PROGRESS_FN = ctypes.CFUNCTYPE(ctypes.c_bool, ctypes.c_void_p, c_size, c_size, ctypes.c_double)

_ERR = (ctypes.c_char_p, c_size)  # every fallible call ends with (char *err, size_t err_len)
_VP = ctypes.c_void_p
_VPP = ctypes.POINTER(ctypes.c_void_p)

_SIGNATURES = {
    "mab_version": ([], ctypes.c_char_p),
    "mab_status_name": ([ctypes.c_uint32], ctypes.c_char_p),
    "mab_method_count": ([], c_size),
    "mab_method_at": ([c_size, ctypes.POINTER(MethodInfoC), *_ERR], ctypes.c_uint32),
    "mab_skeleton_new": (
        [ctypes.POINTER(ctypes.c_char_p), c_size, c_i32p, c_size, c_f32p, c_size, c_f32p, c_size,
         c_f32p, c_size, _VPP, *_ERR], ctypes.c_uint32),
    "mab_skeleton_free": ([_VP], None),
    "mab_skeleton_counts": ([_VP, ctypes.POINTER(c_size), ctypes.POINTER(c_size), *_ERR],
                            ctypes.c_uint32),
    "mab_skeleton_point_name": ([_VP, c_size, ctypes.c_char_p, c_size, ctypes.POINTER(c_size),
                                 *_ERR], ctypes.c_uint32),
    "mab_skeleton_parents": ([_VP, c_i32p, c_size, c_i32p, c_size, *_ERR], ctypes.c_uint32),
    "mab_skeleton_positions": (
        [_VP, c_f32p, c_size, c_f32p, c_size, c_size, c_f32p, c_size, *_ERR], ctypes.c_uint32),
    "mab_repair_options_default": ([ctypes.POINTER(RepairOptions)], ctypes.c_uint32),
    "mab_repair": (
        [_VP, _VP, c_f32p, c_size, c_f32p, c_size, c_u8p, c_size, c_size, c_i32p, c_size,
         ctypes.POINTER(RepairOptions), _VPP, *_ERR], ctypes.c_uint32),
    "mab_repair_result_free": ([_VP], None),
    "mab_repair_result_counts": ([_VP, ctypes.POINTER(RepairCounts), *_ERR], ctypes.c_uint32),
    "mab_repair_result_pose_arrays": (
        [_VP, c_f32p, c_size, c_f32p, c_size, c_u8p, c_size, *_ERR], ctypes.c_uint32),
    "mab_repair_result_bone": ([_VP, c_size, ctypes.POINTER(BoneReport), *_ERR], ctypes.c_uint32),
    "mab_repair_result_bone_name": (
        [_VP, c_size, ctypes.c_char_p, c_size, ctypes.POINTER(c_size), *_ERR], ctypes.c_uint32),
    "mab_repair_result_unmapped_name": (
        [_VP, c_size, ctypes.c_char_p, c_size, ctypes.POINTER(c_size), *_ERR], ctypes.c_uint32),
    "mab_repair_result_report_json": (
        [_VP, ctypes.c_char_p, c_size, ctypes.POINTER(c_size), *_ERR], ctypes.c_uint32),
    "mab_detect_options_default": ([ctypes.POINTER(DetectOptionsC)], ctypes.c_uint32),
    "mab_detect_poses": (
        [_VP, c_f32p, c_size, c_f32p, c_size, c_u8p, c_size, c_size, ctypes.c_double,
         ctypes.POINTER(DetectOptionsC), _VPP, *_ERR], ctypes.c_uint32),
    "mab_ranges_count": ([_VP, ctypes.POINTER(c_size), *_ERR], ctypes.c_uint32),
    "mab_ranges_get": ([_VP, c_size, ctypes.POINTER(Range), *_ERR], ctypes.c_uint32),
    "mab_ranges_free": ([_VP], None),
    "mab_skeleton_joint_name": ([_VP, c_size, ctypes.c_char_p, c_size, ctypes.POINTER(c_size),
                                 *_ERR], ctypes.c_uint32),
    "mab_skeleton_rest": ([_VP, c_f32p, c_size, c_f32p, c_size, c_f32p, c_size, *_ERR],
                          ctypes.c_uint32),
    "mab_motion_read": ([ctypes.c_char_p, ctypes.c_char_p, _VPP, *_ERR], ctypes.c_uint32),
    "mab_motion_free": ([_VP], None),
    "mab_motion_get_info": ([_VP, ctypes.POINTER(MotionInfo), *_ERR], ctypes.c_uint32),
    "mab_motion_skeleton": ([_VP, _VPP, *_ERR], ctypes.c_uint32),
    "mab_motion_pose_arrays": ([_VP, c_f32p, c_size, c_f32p, c_size, *_ERR], ctypes.c_uint32),
    "mab_motion_positions": ([_VP, c_f32p, c_size, *_ERR], ctypes.c_uint32),
    "mab_model_load_default": ([_VPP, *_ERR], ctypes.c_uint32),
    "mab_model_load_file": ([ctypes.c_char_p, _VPP, *_ERR], ctypes.c_uint32),
    "mab_model_free": ([_VP], None),
    "mab_model_get_info": ([_VP, ctypes.POINTER(ModelInfo), *_ERR], ctypes.c_uint32),
    "mab_model_joint_name": ([_VP, c_size, ctypes.c_char_p, c_size, ctypes.POINTER(c_size),
                              *_ERR], ctypes.c_uint32),
    "mab_model_save": ([_VP, ctypes.c_char_p, *_ERR], ctypes.c_uint32),
    "mab_skeleton_map": ([_VP, _VP, c_i32p, c_size, *_ERR], ctypes.c_uint32),
    "mab_train_options_default": ([ctypes.POINTER(TrainOptions)], ctypes.c_uint32),
    "mab_trainer_new": (
        [_VP, ctypes.POINTER(ctypes.c_char_p), c_size, c_i32p, c_size,
         ctypes.POINTER(LayoutNames), ctypes.POINTER(TrainOptions), _VPP, *_ERR],
        ctypes.c_uint32),
    "mab_trainer_free": ([_VP], None),
    "mab_trainer_add_clip": ([_VP, c_f32p, c_size, c_u8p, c_size, c_size, ctypes.c_double,
                              *_ERR], ctypes.c_uint32),
    "mab_trainer_get_info": ([_VP, ctypes.POINTER(TrainerInfo), *_ERR], ctypes.c_uint32),
    "mab_trainer_run": ([_VP, PROGRESS_FN, ctypes.c_void_p, _VPP, *_ERR], ctypes.c_uint32),
}


def _bind(lib):
    """Declare argument and result types of every call the add-on uses; a library that lacks
    one of them is refused at load time (with the name), not at the first repair."""
    missing = []
    for name, (args, res) in _SIGNATURES.items():
        try:
            fn = getattr(lib, name)
        except AttributeError:
            missing.append(name)
            continue
        fn.argtypes = args
        fn.restype = res
    if missing:
        raise LibraryError("libmab lacks " + ", ".join(missing))


def _status_name(lib, status):
    name = lib.mab_status_name(status)
    return name.decode() if name else f"status {status}"


def _call(name, *args):
    """Call a fallible function; raise MabError with the library's message on failure."""
    lib = library()
    err = ctypes.create_string_buffer(ERR_LEN)
    status = getattr(lib, name)(*args, err, ERR_LEN)
    if status != 0:
        message = err.value.decode("utf-8", "replace") or _status_name(lib, status)
        raise MabError(status, _status_name(lib, status), f"{name}: {message}")


def _string(name, *args):
    """A string output by the ABI's convention: ask for the length, then fetch."""
    n = c_size(0)
    _call(name, *args, None, 0, ctypes.byref(n))
    buf = ctypes.create_string_buffer(n.value + 1)
    _call(name, *args, buf, n.value + 1, ctypes.byref(n))
    return buf.value.decode("utf-8", "replace")


def _f32(a):
    a = np.ascontiguousarray(a, dtype=np.float32)
    return a, a.ctypes.data_as(c_f32p), a.size


def _u8(a):
    a = np.ascontiguousarray(a, dtype=np.uint8)
    return a, a.ctypes.data_as(c_u8p), a.size


def _i32(a):
    a = np.ascontiguousarray(a, dtype=np.int32)
    return a, a.ctypes.data_as(c_i32p), a.size


class SkeletonData:
    """A rig in the ABI's terms (see core.abi_skeleton)."""

    def __init__(self, names, parents, offsets, orientations, ends=None):
        self.names = list(names)
        self.parents = list(parents)
        self.offsets = np.asarray(offsets, dtype=np.float64)
        self.orientations = np.asarray(orientations, dtype=np.float64)
        self.ends = None if ends is None else np.asarray(ends, dtype=np.float64)


class Skeleton:
    """An owned mab_skeleton handle."""

    def __init__(self, data):
        lib = library()
        J = len(data.names)
        names = (ctypes.c_char_p * J)(*[n.encode("utf-8") for n in data.names])
        keep = []
        parents = _i32(data.parents)
        offsets = _f32(data.offsets)
        orient = _f32(data.orientations)
        ends = _f32(data.ends) if data.ends is not None else (None, None, 0)
        keep.extend((parents, offsets, orient, ends))
        handle = ctypes.c_void_p()
        _call("mab_skeleton_new", names, J, parents[1], parents[2], offsets[1], offsets[2],
              orient[1], orient[2], ends[1], ends[2], ctypes.byref(handle))
        self._lib = lib
        self.handle = handle
        self.joints = J
        joints, points = c_size(), c_size()
        _call("mab_skeleton_counts", handle, ctypes.byref(joints), ctypes.byref(points))
        self.points = points.value
        self.point_names = [_string("mab_skeleton_point_name", handle, i)
                            for i in range(self.points)]
        pp = np.empty(self.points, dtype=np.int32)
        _call("mab_skeleton_parents", handle, None, 0, pp.ctypes.data_as(c_i32p), pp.size)
        self.point_parents = pp

    def close(self):
        if self.handle:
            self._lib.mab_skeleton_free(self.handle)
            self.handle = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


class RepairOutput:
    def __init__(self):
        self.rotations = None
        self.root_translations = None
        self.changed = None
        self.bones = []
        self.unmapped = []
        self.scheme = ""
        self.report = {}
        self.filled = 0


_models = {}


def _model_key(path):
    if not path:
        return ("", None)
    try:
        st = os.stat(path)
        # A file rewritten in place (a fine-tune saved under the same name) loads afresh.
        return (path, (st.st_mtime_ns, st.st_size))
    except OSError:
        return (path, None)


def model(path=None):
    """A loaded model handle (cached per path and file version; None = the embedded default)."""
    key = _model_key(path)
    if key in _models:
        return _models[key]
    handle = ctypes.c_void_p()
    if path:
        _call("mab_model_load_file", path.encode("utf-8"), ctypes.byref(handle))
    else:
        _call("mab_model_load_default", ctypes.byref(handle))
    for old in [k for k in _models if k[0] == key[0]]:
        # Another version of the same file: nothing else holds its handle (calls take the
        # handle from here each time), so it can go.
        library().mab_model_free(_models.pop(old))
    _models[key] = handle
    return handle


def model_info(handle):
    info = ModelInfo()
    _call("mab_model_get_info", handle, ctypes.byref(info))
    return {"joints": int(info.joints), "window": int(info.window), "fps": float(info.fps),
            "parameters": int(info.parameters)}


def model_joints(handle):
    """The model's joint names, in its order (None: CMU's 31, what a NULL model stands for)."""
    if handle is None:
        return list(cmu_joints())
    n = model_info(handle)["joints"]
    return [_string("mab_model_joint_name", handle, i) for i in range(n)]


def cmu_joints():
    """CMU's 31 joints in PROTOCOL.md's order, as the library names them (mab_model_joint_name
    without a model: the filler's joints of a NULL model), read once."""
    if "cmu_joints" not in _state:
        names = []
        while True:
            try:
                names.append(_string("mab_model_joint_name", None, len(names)))
            except MabError as exc:
                if exc.status != STATUS_UNKNOWN_JOINT or not names:
                    raise
                break
        _state["cmu_joints"] = tuple(names)
    return _state["cmu_joints"]


def save_model(handle, path):
    _call("mab_model_save", handle, path.encode("utf-8"))


def free_model(handle):
    if handle:
        library().mab_model_free(handle)


def skeleton_map(skel, model_handle=None):
    """mab_skeleton_map: for each of the filler's joints (the model's; None = CMU's 31) the rig
    point (skel.point_names order) the built-in rules give it, or -1."""
    joints = len(model_joints(model_handle))
    out = np.full(joints, -1, dtype=np.int32)
    _call("mab_skeleton_map", model_handle, skel.handle, out.ctypes.data_as(c_i32p), out.size)
    return out


class Trainer:
    """A fine-tuning run (mab_trainer_*) on the model's own joint set.

    Built and fed clips on Blender's thread; `run` blocks and is meant for a worker thread:
    ctypes lets go of Python's lock for the call, and the progress callback takes it back
    only for the moment it runs.
    """

    def __init__(self, model_handle, *, epochs=1, batch=0, learning_rate=0.0, seed=0,
                 max_steps_per_epoch=0, joint_names=None, parents=None, layout=None):
        """joint_names/parents: the clips' joint set when it is not the model's (its first
        and last layers are then made anew), with `layout` {root, left_shoulder,
        right_shoulder, head, left_foot, right_foot} naming the preprocessing's points."""
        lib = library()
        opts = TrainOptions()
        lib.mab_train_options_default(ctypes.byref(opts))
        opts.epochs = int(epochs)
        if batch:
            opts.batch = int(batch)
        if learning_rate:
            opts.learning_rate = float(learning_rate)
        opts.seed = int(seed)
        opts.max_steps_per_epoch = int(max_steps_per_epoch)
        self.options = opts
        handle = ctypes.c_void_p()
        if joint_names is None:
            _call("mab_trainer_new", model_handle, None, 0, None, 0, None, ctypes.byref(opts),
                  ctypes.byref(handle))
        else:
            J = len(joint_names)
            names = (ctypes.c_char_p * J)(*[n.encode("utf-8") for n in joint_names])
            par = _i32(parents)
            lay = LayoutNames(**{k: v.encode("utf-8") for k, v in layout.items()})
            _call("mab_trainer_new", model_handle, names, J, par[1], par[2], ctypes.byref(lay),
                  ctypes.byref(opts), ctypes.byref(handle))
        self._lib = lib
        self.handle = handle

    def add_clip(self, positions, mask, fps):
        """positions (T, joints, 3) metres y up, mask (T, joints) 1 = valid ground truth."""
        pos = _f32(positions)
        mk = _u8(mask)
        _call("mab_trainer_add_clip", self.handle, pos[1], pos[2], mk[1], mk[2],
              int(positions.shape[0]), float(fps))

    def info(self):
        i = TrainerInfo()
        _call("mab_trainer_get_info", self.handle, ctypes.byref(i))
        return {"clips": int(i.clips), "frames_given": int(i.frames_given),
                "frames_used": int(i.frames_used), "joints": int(i.joints),
                "new_joint_set": bool(i.new_joint_set)}

    def run(self, progress=None):
        """Train; returns the new model handle (the caller frees it). `progress(epoch, step,
        loss)` returning False cancels: MabError with status MAB_STATUS_CANCELLED."""
        failure = []

        def trampoline(user, epoch, step, loss):
            if progress is None:
                return True
            try:
                return bool(progress(int(epoch), int(step), float(loss)))
            except BaseException as exc:  # an exception cannot cross into the library
                failure.append(exc)
                return False

        callback = PROGRESS_FN(trampoline)
        out = ctypes.c_void_p()
        try:
            _call("mab_trainer_run", self.handle, callback, None, ctypes.byref(out))
        except MabError:
            if failure:
                raise failure[0] from None
            raise
        return out

    def close(self):
        if self.handle:
            self._lib.mab_trainer_free(self.handle)
            self.handle = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def methods():
    """The library's fill methods in the order a menu lists them, each a dict with name,
    label, description, value (its mab_method) and needs_model: the one list the panel, the
    batch's --method and repair() use (the library's registry). Raises LibraryError when the
    library cannot be loaded."""
    cached = _state.get("methods")
    if cached is not None:
        return cached
    lib = library()
    out = []
    for i in range(lib.mab_method_count()):
        info = MethodInfoC()
        _call("mab_method_at", i, ctypes.byref(info))
        out.append({"name": info.name.decode(), "label": info.label.decode(),
                    "description": info.description.decode(), "value": info.value,
                    "needs_model": bool(info.needs_model)})
    _state["methods"] = out
    return out


def default_model_available():
    """True when the library embeds a trained default model (then MAB is the default)."""
    if not available():
        return False
    try:
        model(None)
        return True
    except MabError as exc:
        if exc.status == STATUS_NO_DEFAULT_MODEL:
            return False
        raise


def repair(skeleton, rotations, root_translations, mask, *, fps, method="spline",
           model_path=None, max_gap=0, mask_descendants=True, joint_map=None):
    """mab_repair on numpy arrays. rotations (T, J, 4), root_translations (T, 3) metres,
    mask (T, J) 1 = trusted. joint_map: {model joint: rig point name} or None (the library's
    built-in rules)."""
    T = rotations.shape[0]
    known = {m["name"]: m for m in methods()}
    if method not in known:
        raise MabError(3, "MAB_STATUS_INVALID_VALUE",
                       f"unknown method {method!r} (this libmab has {', '.join(known)})")
    opts = RepairOptions()
    library().mab_repair_options_default(ctypes.byref(opts))
    opts.fill.method = known[method]["value"]
    opts.fill.edge = EDGE_FILL
    opts.fill.max_gap = int(max_gap)
    opts.fill.fps = float(fps)
    opts.mask_descendants = 1 if mask_descendants else 0
    mdl = model(model_path) if known[method]["needs_model"] else None
    with Skeleton(skeleton) as skel:
        rot = _f32(rotations)
        tr = _f32(root_translations)
        mk = _u8(mask)
        jm = (None, None, 0)
        if joint_map is not None:
            joints = model_joints(mdl) if mdl is not None else None
            jm = _i32(_joint_map_indices(skel, joint_map, joints))
        result = ctypes.c_void_p()
        _call("mab_repair", mdl, skel.handle, rot[1], rot[2], tr[1], tr[2], mk[1], mk[2], T,
              jm[1], jm[2], ctypes.byref(opts), ctypes.byref(result))
        try:
            return _repair_output(result, T, skel.joints)
        finally:
            library().mab_repair_result_free(result)


def _joint_map_indices(skel, joint_map, joints=None):
    """{model joint: rig point name} -> int32[model joints]: for each of the filler's joints
    (`joints`, default CMU's 31) the rig point (mab_skeleton_point_name order) or -1."""
    if joints is None:
        joints = list(cmu_joints())
    index = {n: i for i, n in enumerate(skel.point_names)}
    out = np.full(len(joints), -1, dtype=np.int32)
    for joint, point in joint_map.items():
        if joint not in joints:
            raise MabError(5, "MAB_STATUS_UNKNOWN_JOINT",
                           f"the map names {joint!r}, which is not a joint of the model")
        if not point:
            continue
        p = index.get(point)
        if p is None:
            raise MabError(5, "MAB_STATUS_UNKNOWN_JOINT",
                           f"model joint {joint!r} is mapped to {point!r}, which is not a point "
                           f"of this rig")
        out[joints.index(joint)] = p
    return out


def _repair_output(result, T, J):
    counts = RepairCounts()
    _call("mab_repair_result_counts", result, ctypes.byref(counts))
    out = RepairOutput()
    rot = np.empty((T, J, 4), dtype=np.float32)
    tr = np.empty((T, 3), dtype=np.float32)
    changed = np.empty((T, J), dtype=np.uint8)
    _call("mab_repair_result_pose_arrays", result, rot.ctypes.data_as(c_f32p), rot.size,
          tr.ctypes.data_as(c_f32p), tr.size, changed.ctypes.data_as(c_u8p), changed.size)
    # float32 as the keys store them; the writer widens only the frames it writes.
    out.rotations = rot
    out.root_translations = tr.astype(np.float64)
    out.changed = changed
    for i in range(counts.bones):
        b = BoneReport()
        _call("mab_repair_result_bone", result, i, ctypes.byref(b))
        out.bones.append({
            "bone": _string("mab_repair_result_bone_name", result, i),
            "frames_filled": int(b.frames_filled),
            "reference_mm": b.reference_mm,
            "mean_mm": b.mean_mm, "max_mm": b.max_mm,
            "mean_percent": b.mean_percent, "max_percent": b.max_percent,
        })
    out.unmapped = [_string("mab_repair_result_unmapped_name", result, i)
                    for i in range(counts.unmapped)]
    out.report = json.loads(_string("mab_repair_result_report_json", result))
    out.scheme = out.report.get("joint_map", "")
    out.filled = int(counts.filled)
    return out


class DetectOptions:
    def __init__(self, **kw):
        self.values = kw


def _detect_options(options):
    opts = DetectOptionsC()
    library().mab_detect_options_default(ctypes.byref(opts))
    for k, v in options.values.items():
        if k in ("spikes", "frozen", "bone_lengths"):
            v = 1 if v else 0
        setattr(opts, k, v)
    return opts


def detect_poses(skel, rotations, root_translations, keyed, fps, options):
    """mab_detect_poses, the take detection of `mab repair --detect`: rotations (T, J, 4),
    root_translations (T, 3) metres, keyed (T, J) 1 = the bone has its key there (None = all);
    ranges as (joint, first, last, kind, score), each on the bone to repair."""
    T = rotations.shape[0]
    opts = _detect_options(options)
    rot = _f32(rotations)
    tr = _f32(root_translations)
    ky = _u8(keyed) if keyed is not None else (None, None, 0)
    handle = ctypes.c_void_p()
    _call("mab_detect_poses", skel.handle, rot[1], rot[2], tr[1], tr[2], ky[1], ky[2], T,
          float(fps), ctypes.byref(opts), ctypes.byref(handle))
    return _ranges(handle)


def skeleton_positions(skel, rotations, root_translations):
    """mab_skeleton_positions: the skeleton's points (T, P, 3), metres, in the ABI's rest space
    (y up), by the library's forward kinematics of rotations (T, J, 4) and root_translations
    (T, 3) metres."""
    T = rotations.shape[0]
    rot = _f32(rotations)
    tr = _f32(root_translations)
    out = np.empty((T, skel.points, 3), dtype=np.float32)
    _call("mab_skeleton_positions", skel.handle, rot[1], rot[2], tr[1], tr[2], T,
          out.ctypes.data_as(c_f32p), out.size)
    return out


def _ranges(handle):
    """The ranges of a mab_ranges handle as tuples; frees it."""
    try:
        n = c_size()
        _call("mab_ranges_count", handle, ctypes.byref(n))
        out = []
        for i in range(n.value):
            r = Range()
            _call("mab_ranges_get", handle, i, ctypes.byref(r))
            out.append((int(r.point), int(r.first_frame), int(r.last_frame),
                        RANGE_KIND.get(r.kind, str(r.kind)), float(r.score)))
        return out
    finally:
        library().mab_ranges_free(handle)


class Motion:
    """A take read by libmab (BVH, or ASF + AMC): skeleton and poses in the ABI's terms."""

    def __init__(self, path, asf_path=None):
        handle = ctypes.c_void_p()
        _call("mab_motion_read", path.encode("utf-8"),
              asf_path.encode("utf-8") if asf_path else None, ctypes.byref(handle))
        try:
            info = MotionInfo()
            _call("mab_motion_get_info", handle, ctypes.byref(info))
            T, J = int(info.frames), int(info.joints)
            self.fps = float(info.fps)
            rot = np.empty((T, J, 4), dtype=np.float32)
            tr = np.empty((T, 3), dtype=np.float32)
            _call("mab_motion_pose_arrays", handle, rot.ctypes.data_as(c_f32p), rot.size,
                  tr.ctypes.data_as(c_f32p), tr.size)
            self.rotations, self.translations = rot, tr
            pos = np.empty((T, int(info.points), 3), dtype=np.float32)
            _call("mab_motion_positions", handle, pos.ctypes.data_as(c_f32p), pos.size)
            # World positions of the skeleton's points (metres, y up), for checking imports.
            self.positions = pos
            sk = ctypes.c_void_p()
            _call("mab_motion_skeleton", handle, ctypes.byref(sk))
            try:
                self.names = [_string("mab_skeleton_joint_name", sk, i) for i in range(J)]
                parents = np.empty(J, dtype=np.int32)
                _call("mab_skeleton_parents", sk, parents.ctypes.data_as(c_i32p), J, None, 0)
                self.parents = [int(p) for p in parents]
                off = np.empty((J, 3), dtype=np.float32)
                orient = np.empty((J, 4), dtype=np.float32)
                ends = np.empty((J, 3), dtype=np.float32)
                _call("mab_skeleton_rest", sk, off.ctypes.data_as(c_f32p), off.size,
                      orient.ctypes.data_as(c_f32p), orient.size,
                      ends.ctypes.data_as(c_f32p), ends.size)
                self.offsets, self.orientations, self.ends = off, orient, ends
            finally:
                library().mab_skeleton_free(sk)
        finally:
            library().mab_motion_free(handle)


def version():
    return library().mab_version().decode()
