"""ctypes test of libmab: the library as a Python caller (the Blender add-on) sees it.

Plain ctypes, no numpy. The library is $MAB_LIB, else the newest libmab.so under
$CARGO_TARGET_DIR (default <repo>/target), profiles test-release then release then debug.
Real data from $MAB_DATA, else <repo>/../shared/data.

    python3 tests/abi/test_ctypes.py -v
"""

import ctypes as C
import json
import math
import os
import struct
import tempfile
import unittest
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("MAB_DATA", ROOT.parent / "shared" / "data"))

OK, NULL_ARGUMENT, BAD_SHAPE, INVALID_VALUE, NOTHING_OBSERVED = 0, 1, 2, 3, 4
UNKNOWN_JOINT, PARSE, IO, CORRUPT_MODEL, NO_DEFAULT_MODEL = 5, 6, 7, 8, 9
BUFFER_TOO_SMALL, MODEL_REQUIRED = 10, 13


def find_library():
    if os.environ.get("MAB_LIB"):
        return Path(os.environ["MAB_LIB"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    candidates = []
    for profile in ("test-release", "release", "debug"):
        for p in (target / profile / "deps" / "libmab.so", target / profile / "libmab.so"):
            if p.is_file():
                candidates.append(p)
    if not candidates:
        raise RuntimeError(f"libmab.so not found under {target} (build mab-ffi or set MAB_LIB)")
    return max(candidates, key=lambda p: p.stat().st_mtime)


class FillOptions(C.Structure):
    _fields_ = [("method", C.c_uint32), ("edge", C.c_uint32), ("max_gap", C.c_size_t),
                ("confidence_passes", C.c_uint32), ("fps", C.c_double)]


class RepairOptions(C.Structure):
    _fields_ = [("fill", FillOptions), ("mask_descendants", C.c_uint8)]


class MotionInfo(C.Structure):
    _fields_ = [("frames", C.c_size_t), ("joints", C.c_size_t), ("points", C.c_size_t),
                ("fps", C.c_double)]


class RepairCounts(C.Structure):
    _fields_ = [(n, C.c_size_t) for n in ("frames", "joints", "bones", "unmapped", "changed", "filled")]


class BoneReport(C.Structure):
    _fields_ = [("joint", C.c_size_t), ("frames_filled", C.c_size_t)] + [
        (n, C.c_double) for n in ("reference_mm", "mean_mm", "max_mm", "mean_percent", "max_percent")]


class DetectOptions(C.Structure):
    _fields_ = [("spikes", C.c_uint8), ("frozen", C.c_uint8), ("bone_lengths", C.c_uint8),
                ("spike_threshold", C.c_double), ("frozen_speed", C.c_double),
                ("neighbour_speed", C.c_double), ("frozen_min_frames", C.c_size_t),
                ("bone_relative", C.c_double), ("bone_absolute", C.c_double),
                ("spike_min_jump", C.c_double)]


class Range(C.Structure):
    _fields_ = [("point", C.c_size_t), ("first_frame", C.c_size_t), ("last_frame", C.c_size_t),
                ("kind", C.c_uint32), ("score", C.c_double)]


P = C.c_void_p
S = C.c_size_t
ERR = C.c_char_p
F = C.POINTER(C.c_float)
U8 = C.POINTER(C.c_uint8)
I32 = C.POINTER(C.c_int32)

SIGNATURES = {
    "mab_abi_version": ([], C.c_uint32),
    "mab_version": ([], C.c_char_p),
    "mab_status_name": ([C.c_uint32], C.c_char_p),
    "mab_fill_options_default": ([C.POINTER(FillOptions)], C.c_uint32),
    "mab_fill": ([P, F, S, U8, S, S, S, I32, S, C.POINTER(FillOptions), F, S, U8, S, F, S, ERR, S],
                 C.c_uint32),
    "mab_motion_read": ([C.c_char_p, C.c_char_p, C.POINTER(P), ERR, S], C.c_uint32),
    "mab_motion_free": ([P], None),
    "mab_motion_get_info": ([P, C.POINTER(MotionInfo), ERR, S], C.c_uint32),
    "mab_motion_positions": ([P, F, S, ERR, S], C.c_uint32),
    "mab_motion_pose_arrays": ([P, F, S, F, S, ERR, S], C.c_uint32),
    "mab_motion_skeleton": ([P, C.POINTER(P), ERR, S], C.c_uint32),
    "mab_skeleton_new": ([C.POINTER(C.c_char_p), S, I32, S, F, S, F, S, F, S, C.POINTER(P), ERR, S],
                         C.c_uint32),
    "mab_skeleton_free": ([P], None),
    "mab_skeleton_counts": ([P, C.POINTER(S), C.POINTER(S), ERR, S], C.c_uint32),
    "mab_skeleton_joint_name": ([P, S, C.c_char_p, S, C.POINTER(S), ERR, S], C.c_uint32),
    "mab_skeleton_point_name": ([P, S, C.c_char_p, S, C.POINTER(S), ERR, S], C.c_uint32),
    "mab_skeleton_map": ([P, P, I32, S, ERR, S], C.c_uint32),
    "mab_repair_options_default": ([C.POINTER(RepairOptions)], C.c_uint32),
    "mab_repair": ([P, P, F, S, F, S, U8, S, S, I32, S, C.POINTER(RepairOptions), C.POINTER(P), ERR, S],
                   C.c_uint32),
    "mab_repair_result_free": ([P], None),
    "mab_repair_result_counts": ([P, C.POINTER(RepairCounts), ERR, S], C.c_uint32),
    "mab_repair_result_bone": ([P, S, C.POINTER(BoneReport), ERR, S], C.c_uint32),
    "mab_repair_result_report_json": ([P, C.c_char_p, S, C.POINTER(S), ERR, S], C.c_uint32),
    "mab_detect_options_default": ([C.POINTER(DetectOptions)], C.c_uint32),
    "mab_detect": ([F, S, U8, S, S, S, I32, S, C.c_double, C.POINTER(DetectOptions), C.POINTER(P), ERR, S],
                   C.c_uint32),
    "mab_ranges_count": ([P, C.POINTER(S), ERR, S], C.c_uint32),
    "mab_ranges_get": ([P, S, C.POINTER(Range), ERR, S], C.c_uint32),
    "mab_ranges_free": ([P], None),
    "mab_model_load_default": ([C.POINTER(P), ERR, S], C.c_uint32),
    "mab_model_load_bytes": ([C.c_char_p, S, C.POINTER(P), ERR, S], C.c_uint32),
    "mab_model_free": ([P], None),
    "mab_set_threads": ([S, ERR, S], C.c_uint32),
}


def load():
    lib = C.CDLL(str(find_library()))
    for name, (args, ret) in SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes = args
        fn.restype = ret
    return lib


LIB = load()


def err():
    return C.create_string_buffer(512)


def floats(values):
    return (C.c_float * len(values))(*values)


class Motion:
    def __init__(self, path):
        self.h = P()
        e = err()
        s = LIB.mab_motion_read(str(path).encode(), None, C.byref(self.h), e, 512)
        if s != OK:
            raise AssertionError(f"{path}: {s} {e.value.decode()}")
        self.info = MotionInfo()
        assert LIB.mab_motion_get_info(self.h, C.byref(self.info), None, 0) == OK

    def positions(self):
        n = self.info.frames * self.info.points * 3
        out = (C.c_float * n)()
        assert LIB.mab_motion_positions(self.h, out, n, None, 0) == OK
        return out

    def __del__(self):
        LIB.mab_motion_free(self.h)


def fill(model, positions, mask, frames, points, opts):
    n = frames * points
    out = (C.c_float * (3 * n))()
    filled = (C.c_uint8 * n)()
    conf = (C.c_float * n)()
    e = err()
    s = LIB.mab_fill(model, positions, len(positions), mask, len(mask), frames, points, None, 0,
                     C.byref(opts), out, 3 * n, filled, n, conf, n, e, 512)
    return s, e.value.decode(), out, filled, conf


class Versions(unittest.TestCase):
    def test_versions(self):
        self.assertEqual(LIB.mab_abi_version(), 3)
        self.assertRegex(LIB.mab_version().decode(), r"^\d+\.\d+\.\d+")
        self.assertEqual(LIB.mab_status_name(BAD_SHAPE), b"MAB_STATUS_BAD_SHAPE")
        self.assertEqual(LIB.mab_set_threads(0, None, 0), INVALID_VALUE)


class Fill(unittest.TestCase):
    def setUp(self):
        self.m = Motion(DATA / "cmu" / "subjects" / "02" / "02_01.amc")
        self.frames, self.points = self.m.info.frames, self.m.info.points
        self.truth = self.m.positions()
        self.opts = FillOptions()
        self.assertEqual(LIB.mab_fill_options_default(C.byref(self.opts)), OK)
        self.mask = (C.c_uint8 * (self.frames * self.points))(*([1] * (self.frames * self.points)))
        for f in range(100, 130):
            for j in (18, 19, 20):
                self.mask[f * self.points + j] = 0

    def test_spline_fills_only_the_gap(self):
        s, msg, out, filled, conf = fill(None, self.truth, self.mask, self.frames, self.points, self.opts)
        self.assertEqual(s, OK, msg)
        worst = 0.0
        for k in range(self.frames * self.points):
            self.assertEqual(filled[k], 1 - self.mask[k])
            if self.mask[k]:
                self.assertEqual(struct.pack("3f", *out[3 * k:3 * k + 3]),
                                 struct.pack("3f", *self.truth[3 * k:3 * k + 3]))
                self.assertEqual(conf[k], 1.0)
            else:
                d = math.dist(out[3 * k:3 * k + 3], self.truth[3 * k:3 * k + 3])
                worst = max(worst, d)
                self.assertTrue(0.0 < conf[k] <= 1.0)
        self.assertLess(worst, 0.2)

    def test_misuse(self):
        bad = (C.c_float * len(self.truth))(*self.truth)
        bad[3 * (5 * self.points + 2)] = float("nan")
        s, msg, *_ = fill(None, bad, self.mask, self.frames, self.points, self.opts)
        self.assertEqual(s, INVALID_VALUE)
        self.assertIn("point 2 in frame 5", msg)
        none = (C.c_uint8 * len(self.mask))()
        s, msg, *_ = fill(None, self.truth, none, self.frames, self.points, self.opts)
        self.assertEqual(s, NOTHING_OBSERVED, msg)
        s, msg, *_ = fill(None, self.truth, self.mask, self.frames + 1, self.points, self.opts)
        self.assertEqual(s, BAD_SHAPE, msg)
        mab = FillOptions.from_buffer_copy(self.opts)
        mab.method = 3
        s, msg, *_ = fill(None, self.truth, self.mask, self.frames, self.points, mab)
        self.assertEqual(s, MODEL_REQUIRED, msg)
        n = self.frames * self.points
        out = (C.c_float * (3 * n))()
        filled = (C.c_uint8 * n)()
        e = err()
        s = LIB.mab_fill(None, None, 3 * n, self.mask, n, self.frames, self.points, None, 0,
                         C.byref(self.opts), out, 3 * n, filled, n, None, 0, e, 512)
        self.assertEqual(s, NULL_ARGUMENT)
        self.assertIn(b"positions is NULL", e.value)


class Repair(unittest.TestCase):
    def test_repair_of_a_cgspeed_take(self):
        m = Motion(DATA / "cmu" / "bvh" / "08_01_1.bvh")
        i = m.info
        sk = P()
        self.assertEqual(LIB.mab_motion_skeleton(m.h, C.byref(sk), None, 0), OK)
        rot = (C.c_float * (i.frames * i.joints * 4))()
        tr = (C.c_float * (i.frames * 3))()
        self.assertEqual(LIB.mab_motion_pose_arrays(m.h, rot, len(rot), tr, len(tr), None, 0), OK)
        name = C.create_string_buffer(64)
        joints = []
        for j in range(i.joints):
            self.assertEqual(LIB.mab_skeleton_joint_name(sk, j, name, 64, None, None, 0), OK)
            joints.append(name.value.decode())
        arm = joints.index("LeftForeArm")
        mask = (C.c_uint8 * (i.frames * i.joints))(*([1] * (i.frames * i.joints)))
        for f in range(60, 90):
            mask[f * i.joints + arm] = 0
        opts = RepairOptions()
        self.assertEqual(LIB.mab_repair_options_default(C.byref(opts)), OK)
        res = P()
        e = err()
        s = LIB.mab_repair(None, sk, rot, len(rot), tr, len(tr), mask, len(mask), i.frames, None, 0,
                           C.byref(opts), C.byref(res), e, 512)
        self.assertEqual(s, OK, e.value)
        counts = RepairCounts()
        self.assertEqual(LIB.mab_repair_result_counts(res, C.byref(counts), None, 0), OK)
        self.assertGreater(counts.changed, 0)
        self.assertGreater(counts.bones, 0)
        b = BoneReport()
        self.assertEqual(LIB.mab_repair_result_bone(res, 0, C.byref(b), None, 0), OK)
        self.assertEqual(b.frames_filled, 30)
        needed = S()
        self.assertEqual(LIB.mab_repair_result_report_json(res, None, 0, C.byref(needed), None, 0), OK)
        small = C.create_string_buffer(4)
        self.assertEqual(LIB.mab_repair_result_report_json(res, small, 4, None, None, 0), BUFFER_TOO_SMALL)
        buf = C.create_string_buffer(needed.value + 1)
        self.assertEqual(LIB.mab_repair_result_report_json(res, buf, len(buf), None, None, 0), OK)
        report = json.loads(buf.value)
        self.assertTrue(all(x["frames_filled"] > 0 for x in report["bones"]))
        LIB.mab_repair_result_free(res)
        LIB.mab_skeleton_free(sk)


# PROTOCOL.md's order of the 31 CMU joints (the default model's).
CMU_JOINTS = """root lhipjoint lfemur ltibia lfoot ltoes rhipjoint rfemur rtibia rfoot rtoes lowerback
upperback thorax lowerneck upperneck head lclavicle lhumerus lradius lwrist lhand lfingers lthumb
rclavicle rhumerus rradius rwrist rhand rfingers rthumb""".split()


def skeleton_of(motion):
    sk = P()
    assert LIB.mab_motion_skeleton(motion.h, C.byref(sk), None, 0) == OK
    return sk


def point_names_of(sk, indices):
    name = C.create_string_buffer(64)
    out = []
    for p in indices:
        if p < 0:
            out.append(None)
            continue
        assert LIB.mab_skeleton_point_name(sk, p, name, 64, None, None, 0) == OK
        out.append(name.value.decode())
    return out


class SkeletonMap(unittest.TestCase):
    def joint_map(self, sk, model=None):
        out = (C.c_int32 * 31)(*([-7] * 31))
        e = err()
        s = LIB.mab_skeleton_map(model, sk, out, 31, e, 512)
        self.assertEqual(s, OK, e.value)
        return list(out)

    def test_asf_maps_by_bone_name(self):
        m = Motion(DATA / "cmu" / "subjects" / "02" / "02_01.amc")
        sk = skeleton_of(m)
        self.assertEqual(point_names_of(sk, self.joint_map(sk)), CMU_JOINTS)
        LIB.mab_skeleton_free(sk)

    def test_both_cgspeed_namings_map_by_position(self):
        cases = {
            "08_01_1.bvh": {"root": "Hips", "lfemur": "LeftLeg", "ltoes": "LeftToeBase_end",
                            "lhumerus": "LeftForeArm", "rwrist": "RightFingerBase",
                            "head": "Head_end"},
            "131_01.bvh": {"root": "Hips", "lfemur": "LeftKnee", "ltoes": "LeftToe_end",
                           "lhumerus": "LeftElbow", "rwrist": "rhand", "head": "Head_end"},
        }
        for file, expected in cases.items():
            m = Motion(DATA / "cmu" / "bvh" / file)
            sk = skeleton_of(m)
            indices = self.joint_map(sk)
            self.assertTrue(all(p >= 0 for p in indices), (file, indices))
            self.assertEqual(len(set(indices)), 31, file)
            names = dict(zip(CMU_JOINTS, point_names_of(sk, indices)))
            for joint, point in expected.items():
                self.assertEqual(names[joint], point, (file, joint))
            LIB.mab_skeleton_free(sk)

    def test_misuse(self):
        m = Motion(DATA / "cmu" / "bvh" / "08_01_1.bvh")
        sk = skeleton_of(m)
        out = (C.c_int32 * 31)(*([-7] * 31))
        e = err()
        self.assertEqual(LIB.mab_skeleton_map(None, sk, out, 30, e, 512), BAD_SHAPE)
        self.assertIn(b"31", e.value)
        self.assertEqual(LIB.mab_skeleton_map(None, None, out, 31, e, 512), NULL_ARGUMENT)
        self.assertEqual(LIB.mab_skeleton_map(None, sk, None, 31, e, 512), NULL_ARGUMENT)
        self.assertEqual(list(out), [-7] * 31)
        LIB.mab_skeleton_free(sk)
        names = (C.c_char_p * 2)(b"pelvis", b"knee")
        parents = (C.c_int32 * 2)(-1, 0)
        offsets = floats([0, 1, 0, 0, -0.5, 0])
        foreign = P()
        self.assertEqual(LIB.mab_skeleton_new(names, 2, parents, 2, offsets, 6, None, 0, None, 0,
                                              C.byref(foreign), e, 512), OK)
        self.assertEqual(LIB.mab_skeleton_map(None, foreign, out, 31, e, 512), UNKNOWN_JOINT)
        self.assertIn(b"pass a joint map", e.value)
        self.assertEqual(list(out), [-7] * 31)
        LIB.mab_skeleton_free(foreign)


class Detect(unittest.TestCase):
    def test_spike_is_found(self):
        m = Motion(DATA / "cmu" / "subjects" / "02" / "02_01.amc")
        p = m.positions()
        frames, points = m.info.frames, m.info.points
        p[3 * (200 * points + 27) + 1] += 0.06
        opts = DetectOptions()
        self.assertEqual(LIB.mab_detect_options_default(C.byref(opts)), OK)
        h = P()
        e = err()
        s = LIB.mab_detect(p, len(p), None, 0, frames, points, None, 0, 120.0, C.byref(opts), C.byref(h), e, 512)
        self.assertEqual(s, OK, e.value)
        n = S()
        self.assertEqual(LIB.mab_ranges_count(h, C.byref(n), None, 0), OK)
        found = []
        for k in range(n.value):
            r = Range()
            self.assertEqual(LIB.mab_ranges_get(h, k, C.byref(r), None, 0), OK)
            found.append((r.point, r.first_frame, r.last_frame, r.kind))
        self.assertTrue(any(pt == 27 and a <= 200 <= b and kind == 0 for pt, a, b, kind in found), found)
        LIB.mab_ranges_free(h)
        self.assertEqual(LIB.mab_detect(p, len(p), None, 0, frames, points, None, 0, 120.0, None, None, e, 512),
                         NULL_ARGUMENT)


class Models(unittest.TestCase):
    def test_default_and_corrupt(self):
        h = P()
        e = err()
        s = LIB.mab_model_load_default(C.byref(h), e, 512)
        self.assertIn(s, (OK, NO_DEFAULT_MODEL), e.value)
        if s == OK:
            LIB.mab_model_free(h)
        else:
            self.assertIn(b"embeds no default model", e.value)
            self.assertFalse(h.value)
        junk = b"\x08\x00\x00\x00\x00\x00\x00\x00{garbage"
        self.assertEqual(LIB.mab_model_load_bytes(junk, len(junk), C.byref(h), e, 512), CORRUPT_MODEL)
        self.assertEqual(LIB.mab_model_load_bytes(junk, len(junk), None, e, 512), NULL_ARGUMENT)


class Skeletons(unittest.TestCase):
    def test_new_and_bad(self):
        names = (C.c_char_p * 2)(b"root", b"child")
        parents = (C.c_int32 * 2)(-1, 0)
        offsets = floats([0, 1, 0, 0, -0.5, 0])
        h = P()
        e = err()
        self.assertEqual(LIB.mab_skeleton_new(names, 2, parents, 2, offsets, 6, None, 0, None, 0, C.byref(h), e, 512), OK)
        j, p = S(), S()
        self.assertEqual(LIB.mab_skeleton_counts(h, C.byref(j), C.byref(p), None, 0), OK)
        self.assertEqual((j.value, p.value), (2, 2))
        LIB.mab_skeleton_free(h)
        bad = (C.c_int32 * 2)(-1, 5)
        self.assertEqual(LIB.mab_skeleton_new(names, 2, bad, 2, offsets, 6, None, 0, None, 0, C.byref(h), e, 512),
                         INVALID_VALUE)
        self.assertEqual(LIB.mab_skeleton_new(names, 2, parents, 2, offsets, 5, None, 0, None, 0, C.byref(h), e, 512),
                         BAD_SHAPE)


if __name__ == "__main__":
    unittest.main()
