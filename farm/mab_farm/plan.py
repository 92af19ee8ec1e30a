"""What a run will do: the takes under INPUT_DIR, each one's key, and whether it runs, is
skipped (done with the same key) or is refused (an output this farm did not write).

Layout of OUT_DIR:
    <rel>/<stem>.bvh | .blend     the repaired takes, mirroring INPUT_DIR's folders
    _farm/manifest/<rel>.json     one record per finished take: key, output checksums, entry
    _farm/logs/<rel>.log          each attempt's command, stdout, stderr, exit status
    _farm/reports/<rel>.json      `mab repair`'s own report of the take
    _farm/tmp/                    Blender's scratch folders (removed after each take)
"""

import hashlib
import json
import os

from .task import TMP_MARK, sha256_file

SUFFIXES = (".bvh", ".amc", ".blend")
FARM_DIR = "_farm"
# Bumped when what a task writes for the same key changes.
KEY_VERSION = 1


class PlanError(Exception):
    pass


def find_inputs(input_dir, out_dir):
    """The take files under input_dir, sorted, leaving out anything inside out_dir."""
    input_dir = os.path.abspath(input_dir)
    out_real = os.path.realpath(out_dir)
    found = []
    for root, dirs, names in os.walk(input_dir, followlinks=True):
        dirs[:] = sorted(d for d in dirs
                         if os.path.realpath(os.path.join(root, d)) != out_real
                         and not d.startswith("."))
        for n in sorted(names):
            if n.lower().endswith(SUFFIXES) and not n.startswith(".") and TMP_MARK not in n:
                found.append(os.path.join(root, n))
    return found


def subject_asf(amc):
    """The NN.asf beside NN_MM.amc, as `mab` looks it up (None when there is none)."""
    folder = os.path.dirname(amc) or "."
    subject = os.path.basename(amc).split("_")[0].rsplit(".", 1)[0]
    wanted = f"{subject}.asf".lower()
    for n in sorted(os.listdir(folder)):
        if n.lower() == wanted and os.path.isfile(os.path.join(folder, n)):
            return os.path.join(folder, n)
    return None


def _cache_path():
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "mab-farm", "sha256.json")


def cached_sha256(path):
    """sha256_file(path) for the big files hashed on every run (the mab binary, libmab, a
    model: 100 MB and more, a quarter of a second each): remembered per user, keyed by the
    file's inode, size, modification and change times, so that a rebuilt or replaced file
    is hashed again. Without a writable cache folder it just hashes."""
    real = os.path.realpath(path)
    st = os.stat(real)
    stamp = [st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]
    cache_file = _cache_path()
    try:
        with open(cache_file) as f:
            cache = json.load(f)
        if not isinstance(cache, dict):
            cache = {}
    except (OSError, ValueError):
        cache = {}
    hit = cache.get(real)
    if isinstance(hit, dict) and hit.get("stat") == stamp and hit.get("sha256"):
        return hit["sha256"]
    digest = sha256_file(real)
    cache[real] = {"stat": stamp, "sha256": digest}
    if len(cache) > 64:  # the oldest entries out (dicts keep insertion order)
        cache = dict(list(cache.items())[-64:])
    try:
        os.makedirs(os.path.dirname(cache_file), exist_ok=True)
        tmp = f"{cache_file}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            json.dump(cache, f)
        os.replace(tmp, cache_file)
    except OSError:
        pass
    return digest


def take_key(parts):
    text = json.dumps(parts, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _hash_or_none(path):
    return sha256_file(path) if path and os.path.isfile(path) else None


def _model_hash(path):
    return cached_sha256(path) if path and os.path.isfile(path) else None


def build(args, tools):
    """The run's takes: a list of dicts with 'spec' (for task.run_take) and 'action'
    ('run', 'skip' or 'refuse') and 'reason'."""
    input_dir = os.path.abspath(args.input_dir)
    out_dir = os.path.abspath(args.out)
    if not os.path.isdir(input_dir):
        raise PlanError(f"{args.input_dir}: no such folder")
    if os.path.realpath(out_dir) == os.path.realpath(input_dir):
        raise PlanError("OUT_DIR must not be INPUT_DIR: the takes would be written over")
    farm = os.path.join(out_dir, FARM_DIR)
    inputs = find_inputs(input_dir, out_dir)
    if not inputs:
        raise PlanError(f"{args.input_dir}: no .bvh, .amc or .blend takes in it")
    model_hash = _model_hash(args.model)
    if args.method == "mab" and not args.model:
        # The embedded model is part of the binary (or libmab for .blend takes).
        model_hash = "embedded"
    plans = []
    claimed = {}
    for path in inputs:
        rel = os.path.relpath(path, input_dir)
        stem, ext = os.path.splitext(rel)
        kind = "blend" if ext.lower() == ".blend" else "mab"
        out = os.path.join(out_dir, stem + (".blend" if kind == "blend" else ".bvh"))
        spec = {
            "input": path, "rel": rel, "kind": kind, "method": args.method,
            "outputs": [out], "model": os.path.abspath(args.model) if args.model else None,
            "max_gap": args.max_gap, "edge": args.edge, "detect": args.detect,
            "timeout": args.take_timeout, "overwrite": args.overwrite,
            "log": os.path.join(farm, "logs", rel + ".log"),
            "record": os.path.join(farm, "manifest", rel + ".json"),
            "tool_report": os.path.join(farm, "reports", rel + ".json"),
            "tmp_root": os.path.join(farm, "tmp"),
        }
        plan = {"spec": spec, "action": "run", "reason": ""}
        plans.append(plan)
        key_parts = {"v": KEY_VERSION, "kind": kind, "method": args.method,
                     "max_gap": args.max_gap, "edge": args.edge}
        try:
            key_parts["input"] = sha256_file(path)
        except OSError as exc:
            plan.update(action="refuse", reason=f"cannot read: {exc}")
            spec["key"] = None
            continue
        if kind == "mab":
            spec["mab"] = tools["mab"]
            key_parts["model"] = (model_hash if model_hash != "embedded"
                                  else "embedded:" + tools["mab_hash"])
            if ext.lower() == ".amc":
                asf = subject_asf(path)
                spec["asf"] = asf
                key_parts["asf"] = _hash_or_none(asf)
            if args.ranges_dir:
                ranges = os.path.join(os.path.abspath(args.ranges_dir), stem + ".json")
                spec["ranges"] = ranges
                key_parts["ranges"] = _hash_or_none(ranges)
                if key_parts["ranges"] is None:
                    plan.update(action="refuse", reason=f"no ranges file {ranges} "
                                                        "(give one, or use --detect)")
            else:
                key_parts["detect"] = True
        else:
            spec["blender"] = tools["blender"]
            spec["batch_py"] = tools["batch_py"]
            spec["env_extra"] = tools["blender_env"]
            key_parts["detect"] = bool(args.detect)
            key_parts["model"] = (model_hash if model_hash != "embedded"
                                  else "embedded:" + tools.get("libmab_hash", ""))
        spec["key"] = take_key(key_parts)
        if out in claimed:
            plan.update(action="refuse", reason=f"{claimed[out]} writes {out} too")
            continue
        claimed[out] = rel
        if os.path.realpath(out) == os.path.realpath(path) or (
                os.path.exists(out) and os.path.samefile(out, path)):
            plan.update(action="refuse", reason=f"{out} is the input itself")
            continue
        if plan["action"] != "run":
            continue
        record = _read_record(spec["record"])
        owned = set(record["outputs"]) if record else set()
        spec["owned"] = sorted(owned)
        if (record and record.get("key") == spec["key"] and not args.redo
                and _outputs_intact(record)):
            plan.update(action="skip", reason="done (same input, method, model and options)",
                        record=record)
        elif os.path.exists(out) and out not in owned and not args.overwrite:
            plan.update(action="refuse",
                        reason=f"{out} exists and is not this farm's output (use --overwrite)")
        elif record and record.get("key") != spec["key"]:
            plan["reason"] = "changed since the last run"
        elif record and args.redo:
            plan["reason"] = "done, run again (--redo)"
    return plans


def _read_record(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _outputs_intact(record):
    for out, digest in record.get("outputs", {}).items():
        if not os.path.isfile(out) or sha256_file(out) != digest:
            return False
    return bool(record.get("outputs"))


def clean_stale_temporaries(out_dir):
    """Remove what attempts of an earlier, killed run left under their temporary names."""
    removed = 0
    for root, dirs, names in os.walk(out_dir):
        for n in names:
            if TMP_MARK in n:
                os.remove(os.path.join(root, n))
                removed += 1
    tmp_root = os.path.join(out_dir, FARM_DIR, "tmp")
    if os.path.isdir(tmp_root):
        for n in os.listdir(tmp_root):
            if n.startswith("mabfarm-blend-"):
                import shutil

                shutil.rmtree(os.path.join(tmp_root, n), ignore_errors=True)
                removed += 1
    return removed
