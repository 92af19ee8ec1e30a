"""End-to-end repair benchmark of the Blender add-on: one 31-bone x 10,000-frame action.

    .venv-bpy50/bin/python scripts/bench_addon.py [--frames 10000] [--method default]
        [--repeat 3] [--json OUT.json] [--addon DIR] [--installed-library]
    blender -b --factory-startup --python scripts/bench_addon.py -- [same options]

--addon names the folder holding the mab_repair package to measure (default: this tree's
addon/), so two versions of the add-on can be timed on the same machine at the same time.
The library timed is this tree's release build (`cargo build --release -p mab-ffi` runs
first), or MAB_LIBRARY when set; --installed-library times the one the add-on finds itself.

The action is real CMU motion: the cgspeed BVH clips that share one skeleton (the
MotionBuilder-named ones), imported with Blender's importer and laid end to end until the
action has --frames frames. Occlusions follow PROTOCOL.md's long-gap shape: in every
120-frame segment, 3 bones (and their descendants) masked for 40 frames. The repair runs
through the add-on's own code path (core.repair: read keys, libmab, write keys) and prints
the split, with the part of each key phase spent inside Blender's own calls (foreach_get,
foreach_set, fcurve.update) in brackets; the target is under 2 s in all with key I/O under a
third of it. Timings are wall-clock on whatever else the machine is doing: compare runs made
on the same machine at the same time.
"""

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="mab-bench-"))
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARGV = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
ADDON = os.path.join(ROOT, "addon")
if "--addon" in ARGV:
    ADDON = os.path.abspath(ARGV[ARGV.index("--addon") + 1])
sys.path.insert(0, ADDON)


def release_library():
    """The library to time: MAB_LIBRARY when set, else this tree's release build, made up to
    date first. The add-on's own lib/ copy is whatever built it last, often the test suite's
    build with debug assertions and overflow checks (scripts/test_blender.sh), which runs the
    network about twice as slowly: not what a user installs."""
    if os.environ.get("MAB_LIBRARY") or "--installed-library" in ARGV:
        return
    if shutil.which("cargo") and os.path.exists(os.path.join(ROOT, "Cargo.toml")):
        subprocess.run(["cargo", "build", "--release", "--quiet", "-p", "mab-ffi"],
                       cwd=ROOT, check=True)
    lib = os.path.join(ROOT, "target", "release", "libmab.so")
    if os.path.exists(lib):
        os.environ["MAB_LIBRARY"] = lib


release_library()

import bpy  # noqa: E402
import numpy as np  # noqa: E402

import mab_repair  # noqa: E402
from mab_repair import compat, core, keyio, native  # noqa: E402
from mab_repair.properties import resolve_method  # noqa: E402


def data_dir():
    return os.environ.get("MAB_DATA") or os.path.join(os.path.dirname(ROOT), "shared", "data")


def build_action(frames):
    """Import the first clip, then append the others' keys (same skeleton) up to `frames`."""
    clips = sorted(p for p in glob.glob(os.path.join(data_dir(), "cmu", "bvh", "*.bvh"))
                   if not os.path.basename(p).startswith("131_"))
    if not clips:
        sys.exit(f"bench_addon.py: no cgspeed BVH clips under {data_dir()}/cmu/bvh")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    mab_repair.register()
    compat.import_bvh(clips[0], update_scene_fps=True)
    obj = bpy.context.active_object
    action = obj.animation_data.action
    target = {(fc.data_path, fc.array_index): [] for fc in compat.fcurves(obj, action)}
    total = 0
    k = 0
    while total < frames:
        clip = clips[k % len(clips)]
        k += 1
        bpy.ops.object.select_all(action="DESELECT")
        compat.import_bvh(clip)
        other = bpy.context.active_object
        n = None
        for fc in compat.fcurves(other, other.animation_data.action):
            key = (fc.data_path, fc.array_index)
            co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
            fc.keyframe_points.foreach_get("co", co)
            if key in target:
                target[key].append(co[1::2])
                n = len(co) // 2
        total += n or 0
        bpy.data.objects.remove(other)
    frame_numbers = np.arange(1, frames + 1, dtype=np.float32)
    for fc in compat.fcurves(obj, action):
        values = np.concatenate(target[(fc.data_path, fc.array_index)])[:frames]
        kp = fc.keyframe_points
        kp.clear()
        kp.add(frames)
        kp.foreach_set("co", np.stack((frame_numbers, values), -1).ravel())
        interp = np.full(frames, compat.LINEAR_VALUE, dtype=np.int32)
        kp.foreach_set("interpolation", interp)
        fc.update()
    bpy.context.scene.frame_end = frames
    return obj


def mark(obj, frames, seed=1):
    rng = np.random.default_rng(seed)
    bones = [b.name for b in obj.data.bones if b.parent is not None]
    obj.mab.ranges.clear()
    for seg in range(0, frames, 120):
        for bone in rng.choice(bones, size=3, replace=False):
            start = seg + int(rng.integers(0, max(1, min(120, frames - seg) - 40)))
            core.add_range(obj, str(bone), start + 1, min(start + 40, frames))


def main(argv):
    p = argparse.ArgumentParser(prog="bench_addon.py")
    p.add_argument("--frames", type=int, default=10000)
    p.add_argument("--method", default="default",
                   choices=("default", "spline", "linear", "pca", "mab"),
                   help="default: what the add-on's Default does (MAB when the library embeds "
                        "a model, else spline)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--json")
    p.add_argument("--addon", help="folder holding the mab_repair package to measure")
    p.add_argument("--installed-library", action="store_true",
                   help="time the library the add-on finds itself (its lib/ copy) instead of "
                        "this tree's release build")
    args = p.parse_args(argv)
    if not native.available():
        sys.exit(native.load_error())
    if args.method == "default":
        args.method = resolve_method("default")
    t = time.perf_counter()
    obj = build_action(args.frames)
    print(f"built a {len(obj.data.bones)}-bone x {args.frames}-frame action in "
          f"{time.perf_counter() - t:.1f} s; library {native.library_path()}", flush=True)
    runs = []
    original = obj.animation_data.action
    for i in range(args.repeat):
        # Each run repairs a fresh copy of the corrupted action, so every run writes keys.
        work = original.copy()
        compat.assign_action(obj, work)
        mark(obj, args.frames)
        keyio.blender_seconds.update(read=0.0, write=0.0, prefetch=0.0)
        # An older add-on (--addon) may not count its conversions.
        convert = getattr(keyio, "convert_seconds", {})
        convert.update(read=0.0, write=0.0)
        res = core.repair(bpy.context.scene, obj, method=args.method, keep_original=False,
                          selected_only=False, report=lambda lvl, msg: None)
        tm = res.timings
        # Key I/O on the critical path: reading, and writing after the library returned. The
        # type/interpolation reads done while the library works are shown apart.
        io = tm["read_keys"] + tm["write_keys"]
        pre = tm.get("prefetch_keys", 0.0)
        inside = dict(keyio.blender_seconds)
        conv = dict(convert)
        runs.append({**tm, "key_io": io, "key_io_with_prefetch": io + pre,
                     "blender_key_calls": inside, "rotation_conversion": conv,
                     "frames_filled": res.frames_filled, "keys_written": res.keys_written})
        print(f"run {i + 1}: read keys {tm['read_keys'] * 1e3:.0f} ms "
              f"(Blender {inside['read'] * 1e3:.0f}, rotations {conv['read'] * 1e3:.0f}), library {tm['library'] * 1e3:.0f} ms "
              f"(key reads beside it {pre * 1e3:.0f}), "
              f"write keys {tm['write_keys'] * 1e3:.0f} ms (Blender {inside['write'] * 1e3:.0f}, "
              f"rotations {conv['write'] * 1e3:.0f}), "
              f"total {tm['total'] * 1e3:.0f} ms (key I/O {100 * io / tm['total']:.0f}%), "
              f"{res.keys_written} keys written", flush=True)
        compat.assign_action(obj, original)
        bpy.data.actions.remove(work)
    best = min(runs, key=lambda r: r["total"])
    summary = {
        "blender": bpy.app.version_string, "addon": os.path.dirname(mab_repair.__file__), "bones": len(obj.data.bones), "frames": args.frames,
        "ranges": len(obj.mab.ranges), "method": args.method, "library": native.library_path(),
        "best": best, "runs": runs,
        "target_met": best["total"] < 2.0 and best["key_io"] < best["total"] / 3,
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    return 0


if __name__ == "__main__":
    code = main(ARGV)
    sys.stdout.flush()
    # The bpy wheel can crash in the interpreter's teardown (see run_pytest.py): skip it.
    os._exit(code)
