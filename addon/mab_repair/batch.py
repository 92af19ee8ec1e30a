"""Headless batch repair of mocap takes.

    blender -b --factory-startup --python-exit-code 1 --python addon/mab_repair/batch.py -- \
        --input PATH [PATH ...] --output DIR [--detect] [--method default|NAME] \
        [--format blend|bvh] [--overwrite] --report report.json
    python addon/mab_repair/batch.py --input ...        (a Python with the bpy wheel)

NAME is one of libmab's fill methods (mab, blend, pca, spline, linear in this build; the
library lists them); default is MAB with a trained default model, else spline.
PATHs are .bvh, .fbx, .blend or .amc files (an AMC take reads the NN.asf beside it, through
libmab), or folders searched (recursively) for them. A take is
each armature with an action; each is repaired (its stored ranges, plus detected ones with
--detect) and written to DIR under its own name, never over an input and over an existing file
only with --overwrite. One progress line per take; exit status 0 when every take succeeded, 1
when any failed (the others are still written), 2 on bad arguments.
"""

import argparse
import json
import os
import sys
import time
import traceback

if __package__ in (None, ""):
    # Run as a plain script (`blender --python FILE`, `python FILE`): relative imports have no
    # package, so import the add-on by name from the folder above it.
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

INPUT_SUFFIXES = (".bvh", ".fbx", ".blend", ".amc")
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class Usage(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise Usage(message)


def _method_names():
    """'default' and the library's fill methods (its registry, through native.methods());
    None (any name) when the library cannot be loaded: the run then stops on that, named."""
    from mab_repair import native

    try:
        return ("default", *(m["name"] for m in native.methods()))
    except native.LibraryError:
        return None


def parse_args(argv):
    p = _Parser(prog="batch.py", description="Repair occluded mocap takes headless.")
    p.add_argument("--input", nargs="+", required=True, metavar="PATH",
                   help="files (.bvh, .fbx, .blend) or folders holding them")
    p.add_argument("--output", required=True, metavar="DIR", help="where repaired takes go")
    p.add_argument("--report", required=True, metavar="FILE", help="the JSON report to write")
    p.add_argument("--detect", action="store_true", help="detect occluded ranges first")
    p.add_argument("--method", default="default", choices=_method_names(),
                   help="default (MAB with a trained default model, else spline) or one of "
                        "the library's methods")
    p.add_argument("--model", metavar="FILE", help="model file for --method mab")
    p.add_argument("--max-gap", type=int, default=0, metavar="N",
                   help="leave gaps longer than N frames (0: no limit)")
    p.add_argument("--format", default="blend", choices=("blend", "bvh"))
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--keep-original", action="store_true",
                   help="keep a copy of each original action in .blend outputs")
    args = p.parse_args(argv)
    if args.max_gap < 0:
        raise Usage("--max-gap must not be negative")
    if args.model and not os.path.isfile(args.model):
        raise Usage(f"--model {args.model}: no such file")
    return args


def collect_inputs(paths):
    files = []
    for path in paths:
        if os.path.isdir(path):
            for root, dirs, names in os.walk(path):
                dirs.sort()
                for n in sorted(names):
                    if n.lower().endswith(INPUT_SUFFIXES):
                        files.append(os.path.join(root, n))
        elif os.path.isfile(path):
            if not path.lower().endswith(INPUT_SUFFIXES):
                raise Usage(f"{path}: not a .bvh, .fbx, .blend or .amc file")
            files.append(path)
        else:
            raise Usage(f"{path}: no such file or folder")
    if not files:
        raise Usage("no .bvh, .fbx, .blend or .amc files in the inputs")
    return files


def _safe_name(name):
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in name).strip("._")
    return keep or "take"


def _bvh_frame_rate(path):
    with open(path, "r", errors="replace") as f:
        for line in f:
            if line.strip().lower().startswith("frame time"):
                try:
                    dt = float(line.split(":", 1)[1])
                except ValueError:
                    return None
                return 1.0 / dt if dt > 0 else None
    return None


def load(path):
    """Open or import one input into a fresh scene; returns the take objects."""
    import bpy

    from mab_repair import compat

    lower = path.lower()
    if lower.endswith(".blend"):
        bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    else:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        before = set(bpy.data.objects)
        if lower.endswith(".amc"):
            from mab_repair import acclaim

            acclaim.import_acclaim(path)
            result = {"FINISHED"}
        elif lower.endswith(".bvh"):
            result = compat.import_bvh(path, update_scene_fps=True, update_scene_duration=True)
        else:
            result = compat.import_fbx(path)
        if "FINISHED" not in result:
            raise RuntimeError(f"import of {path} did not finish: {result}")
        fps = _bvh_frame_rate(path) if lower.endswith(".bvh") else None
        for obj in set(bpy.data.objects) - before:
            if obj.type == "ARMATURE" and fps:
                obj["mab_source_fps"] = fps
    _ensure_registered()
    return [o for o in bpy.data.objects
            if o.type == "ARMATURE" and o.animation_data and o.animation_data.action]


def _ensure_registered():
    import bpy

    import mab_repair

    # A factory reset or file load can drop classes registered by hand; register again.
    if not hasattr(bpy.types.Object, "mab"):
        mab_repair.register()


def write_take(obj, path, fmt):
    import bpy

    from mab_repair import compat

    if fmt == "blend":
        bpy.ops.wm.save_as_mainfile(filepath=path, copy=True, compress=True)
        return
    scene = bpy.context.scene
    view_layer = bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(o == obj)
    view_layer.objects.active = obj
    action = obj.animation_data.action
    start, end = (int(round(v)) for v in action.frame_range)
    result = compat.export_bvh(path, frame_start=start, frame_end=end, rotate_mode="NATIVE",
                               root_transform_only=True)
    if "FINISHED" not in result:
        raise RuntimeError(f"BVH export of {obj.name} to {path} did not finish: {result}")
    del scene


def run(args, log=print):
    import bpy

    from mab_repair import core, native

    from mab_repair.properties import resolve_method

    inputs = collect_inputs(args.input)
    os.makedirs(args.output, exist_ok=True)
    method_used = args.method
    if args.method == "default" and native.available():
        method_used = resolve_method("default")
        if method_used != "mab":
            log(f"method: {method_used} (this libmab has no trained default model yet; "
                f"--method mab --model FILE uses a model file)")
    input_real = {os.path.realpath(p) for p in inputs}
    entries = []
    planned = set()
    failed = False
    suffix = ".blend" if args.format == "blend" else ".bvh"
    count = 0
    for path in inputs:
        t_load = time.perf_counter()
        try:
            takes = load(path)
        except Exception as exc:  # one bad file must not stop the batch
            failed = True
            entries.append({"input": path, "take": None, "status": "failed",
                            "error": f"{type(exc).__name__}: {exc}"})
            log(f"[{len(entries)}] {path}: FAILED to load: {exc}")
            continue
        load_s = time.perf_counter() - t_load
        if not takes:
            failed = True
            entries.append({"input": path, "take": None, "status": "failed",
                            "error": "no armature with an action in the file"})
            log(f"[{len(entries)}] {path}: FAILED: no armature with an action")
            continue
        names = [o.name for o in takes]
        for name in names:
            count += 1
            obj = bpy.data.objects[name]
            entry = {"input": path, "take": name, "status": "failed",
                     "timings_s": {"load": load_s}}
            entries.append(entry)
            out = os.path.join(args.output, _safe_name(name) + suffix)
            entry["output"] = out
            try:
                if os.path.realpath(out) in input_real:
                    raise core.RepairError(f"output {out} is an input: refusing to overwrite it")
                if out in planned:
                    raise core.RepairError(f"another take already writes {out}")
                if os.path.exists(out) and not args.overwrite:
                    raise core.RepairError(f"{out} exists (use --overwrite)")
                planned.add(out)
                t0 = time.perf_counter()
                detected = []
                if args.detect:
                    detected = core.detect(bpy.context.scene, obj, replace=False,
                                           report=lambda lvl, msg: None)
                entry["timings_s"]["detect"] = time.perf_counter() - t0
                entry["detected"] = len(detected)
                if len(obj.mab.ranges):
                    result = core.repair(
                        bpy.context.scene, obj, method=args.method,
                        model_path=args.model or "", max_gap=args.max_gap,
                        keep_original=args.keep_original and args.format == "blend",
                        selected_only=False, report=lambda lvl, msg: None,
                    )
                    d = result.as_dict()
                    d["timings_s"] = {**entry["timings_s"], **d["timings_s"]}
                    entry.update(d)
                else:
                    take = core.read_take(obj)
                    core.ensure_units(bpy.context.scene, obj)
                    entry.update({"ranges": [], "frames_filled": 0, "keys_written": 0,
                                  "bone_lengths": [], "frames": take.frames})
                entry["metres_per_unit"] = obj.mab.metres_per_unit
                entry["fps"] = obj.mab.fps
                t1 = time.perf_counter()
                write_take(obj, out, args.format)
                entry["timings_s"]["write_file"] = time.perf_counter() - t1
                entry["status"] = "ok"
                log(f"[{count}] {path} :: {name}: ok, {entry.get('frames_filled', 0)} frames "
                    f"filled in {len(entry.get('ranges', []))} ranges -> {out}")
            except (core.RepairError, native.MabError, native.LibraryError) as exc:
                failed = True
                entry["error"] = str(exc)
                log(f"[{count}] {path} :: {name}: FAILED: {exc}")
            except Exception as exc:
                failed = True
                entry["error"] = f"{type(exc).__name__}: {exc}"
                entry["traceback"] = traceback.format_exc()
                log(f"[{count}] {path} :: {name}: FAILED: {type(exc).__name__}: {exc}")
    report = {
        "blender": bpy.app.version_string,
        "library": native.library_path(),
        "library_error": native.load_error() or None,
        "method": args.method,
        "method_used": method_used,
        "takes": entries,
        "ok": sum(1 for e in entries if e["status"] == "ok"),
        "failed": sum(1 for e in entries if e["status"] != "ok"),
    }
    with open(args.report, "w") as f:
        json.dump(report, f, indent=1)
        f.write("\n")
    return EXIT_FAILED if failed else EXIT_OK


def main(argv=None):
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    try:
        args = parse_args(argv)
        collect_inputs(args.input)
    except Usage as exc:
        print(f"batch.py: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    # The bpy wheel writes to ~/.config/blender on import unless told otherwise.
    if "bpy" not in sys.modules:
        import tempfile

        os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="mab-batch-"))
    try:
        import bpy  # noqa: F401
    except ImportError:
        print("batch.py: error: no bpy here: run it with Blender (blender -b --python) or with "
              "a Python that has the bpy wheel", file=sys.stderr)
        return EXIT_USAGE
    _ensure_registered()
    try:
        return run(args)
    except Usage as exc:
        print(f"batch.py: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Exception:
        traceback.print_exc()
        return EXIT_FAILED


def _exit(code):
    """Exit with `code`. Under the bpy wheel, skip the interpreter's teardown: bpy 4.2 can
    crash there (status 139) after a file was opened and the scene reset, which would turn a
    finished batch, its outputs and its report already written, into a failure."""
    bpy = sys.modules.get("bpy")
    binary = getattr(getattr(bpy, "app", None), "binary_path", "") or ""
    if bpy is not None and not os.path.basename(binary).startswith("blender"):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    _exit(main())
