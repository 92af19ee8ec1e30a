"""`mab-farm repair INPUT_DIR --out OUT_DIR ...`: repair a folder of takes on Dask.

Exit status: 0 when every take is repaired (or was already), 2 when some failed or were
refused (the report says which and why), 1 when the run could not start (bad arguments,
missing tools, another run holding OUT_DIR), 130 when interrupted.
"""

import argparse
import fcntl
import os
import shutil
import signal
import sys
import time

from . import plan as planner
from . import report as reporting
from .task import _write_json_atomic, run_take

EXIT_OK, EXIT_SETUP, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 2, 130
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# `--dashboard auto` serves the dashboard for runs of at least this many takes.
DASHBOARD_TAKES = 50


class Usage(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise Usage(f"{self.prog}: {message}")


def parse_args(argv):
    p = _Parser(prog="farm.sh", description="Repair a folder of mocap takes on Dask.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("repair", help="repair every take under INPUT_DIR into OUT_DIR")
    r.add_argument("input_dir", metavar="INPUT_DIR",
                   help="folder searched recursively for .bvh, .amc (with NN.asf) and .blend")
    r.add_argument("--out", required=True, metavar="OUT_DIR",
                   help="where repaired takes go, mirroring INPUT_DIR's folders")
    r.add_argument("--method", default="spline", metavar="NAME",
                   help="filler: one of `mab methods` (mab, blend, pca, spline, linear in "
                        "this build); default spline, as `mab repair`")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--detect", action="store_true",
                   help="find the ranges with the detectors (the default for .bvh/.amc)")
    g.add_argument("--ranges-dir", metavar="DIR",
                   help="ranges per take: DIR/<same relative path>.json, `mab repair "
                        "--ranges` form; .blend takes use the ranges stored in them")
    r.add_argument("--model", metavar="FILE", help="model file for --method mab")
    r.add_argument("--max-gap", type=int, default=0, metavar="N",
                   help="leave gaps longer than N frames (0: repair every range)")
    r.add_argument("--edge", choices=("fill", "leave"), default=None,
                   help="ranges touching the first or last frame (.bvh/.amc; mab's default)")
    r.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: one per core)")
    r.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="use this running Dask scheduler instead of a local cluster")
    r.add_argument("--dashboard", default="auto", metavar="[HOST]:PORT|auto|off",
                   help="the local cluster's dashboard: an address to serve it at (another "
                        f"port if taken), off, or auto (the default): at :8787 when at "
                        f"least {DASHBOARD_TAKES} takes are to run, off for a shorter run, "
                        "which it would slow by its start (about a second)")
    r.add_argument("--retries", type=int, default=3, metavar="N",
                   help="times a take may lose its worker before it fails (default 3; a "
                        "--scheduler keeps its own distributed.scheduler.allowed-failures)")
    r.add_argument("--take-timeout", type=float, default=None, metavar="S",
                   help="fail a take whose tool runs longer than S seconds")
    r.add_argument("--report", metavar="R.json",
                   help="the run's report (always also written to OUT_DIR/_farm/report.json)")
    r.add_argument("--html", metavar="R.html", help="a one-page summary with plots")
    r.add_argument("--mab", metavar="PATH", help="the mab binary (default $MAB_BIN, then "
                                                 "target/release/mab)")
    r.add_argument("--blender", metavar="PATH",
                   help="Blender for .blend takes (default $MAB_BLENDER, then blender on PATH)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace outputs this farm did not write (its own are redone when "
                        "their key changes)")
    r.add_argument("--dry-run", action="store_true",
                   help="list what would run, be skipped or refused; run nothing")
    r.add_argument("--redo", action="store_true",
                   help="run every take again, done or not (e.g. after a new mab build)")
    r.add_argument("--no-progress", action="store_true",
                   help="no progress bar (there is none either when stderr is not a terminal)")
    args = p.parse_args(argv)
    if args.max_gap < 0:
        raise Usage("--max-gap must not be negative")
    if args.workers is not None and args.workers < 1:
        raise Usage("--workers must be at least 1")
    if args.workers is not None and args.scheduler:
        raise Usage("--workers is for the local cluster; a --scheduler has its own workers")
    if args.model and not os.path.isfile(args.model):
        raise Usage(f"--model {args.model}: no such file")
    if args.ranges_dir and not os.path.isdir(args.ranges_dir):
        raise Usage(f"--ranges-dir {args.ranges_dir}: no such folder")
    if not args.ranges_dir:
        args.detect = True
    return args


def _which(path):
    if not path:
        return None
    if os.sep in path:
        return os.path.abspath(path) if os.path.isfile(path) else None
    return shutil.which(path)


def _check_method(method, mab):
    """`method` must be one of the binary's (`mab methods --json`: the library's one registry,
    which libmab and so the add-on's batch share). A binary too old to list them is left to
    refuse a bad name itself, per take."""
    import json
    import subprocess

    try:
        listed = subprocess.run([mab, "methods", "--json"], capture_output=True, text=True,
                                timeout=60)
        names = [m["name"] for m in json.loads(listed.stdout)] if listed.returncode == 0 else None
    except (OSError, ValueError, subprocess.TimeoutExpired):
        names = None
    if names is not None and method not in names:
        raise Usage(f"--method {method}: not a method of {mab} (it has {', '.join(names)})")


def _mab_binary(args):
    mab = _which(args.mab or os.environ.get("MAB_BIN")
                 or os.path.join(REPO, "target", "release", "mab"))
    if not mab:
        raise Usage("no mab binary: build it (cargo build --release -p mab-cli), or give "
                    "--mab PATH or $MAB_BIN")
    return mab


def resolve_tools(args):
    mab = _mab_binary(args)
    blender = _which(args.blender or os.environ.get("MAB_BLENDER") or "blender")
    libmab = os.environ.get("MAB_LIBRARY") or os.path.join(REPO, "target", "release",
                                                            "libmab.so")
    tools = {"mab": mab, "mab_hash": planner.cached_sha256(mab), "blender": blender,
             "batch_py": os.path.join(REPO, "addon", "mab_repair", "batch.py"),
             "libmab": libmab if os.path.isfile(libmab) else None,
             "blender_env": {"MAB_LIBRARY": libmab} if os.path.isfile(libmab) else {}}
    if tools["libmab"]:
        tools["libmab_hash"] = planner.cached_sha256(libmab)
    return tools


def _check_blend_tools(plans, tools):
    for p in plans:
        if p["spec"]["kind"] != "blend" or p["action"] != "run":
            continue
        if not tools["blender"]:
            p.update(action="refuse", reason="no Blender: give --blender PATH or $MAB_BLENDER")
        elif not tools["libmab"]:
            p.update(action="refuse", reason="no libmab for the add-on: build it (cargo build "
                     "--release -p mab-ffi) or set $MAB_LIBRARY")


def _lock(out_dir):
    path = os.path.join(out_dir, planner.FARM_DIR, "lock")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    f = open(path, "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise Usage(f"another run is writing to {out_dir} (it holds {path})")
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def _print_plan(plans, out=sys.stdout):
    width = max(len(p["spec"]["rel"]) for p in plans)
    for p in plans:
        print(f"{p['action']:<7} {p['spec']['rel']:<{width}}  {p['reason']}", file=out)
    counts = {a: sum(1 for p in plans if p["action"] == a) for a in ("run", "skip", "refuse")}
    print(f"{len(plans)} takes: {counts['run']} to run, {counts['skip']} done already, "
          f"{counts['refuse']} refused", file=out)


def _one_line(e):
    status = e["status"]
    rel = e["rel"]
    if status == "ok":
        devs = [b.get("max_mm") or 0 for b in e.get("bone_lengths", [])]
        dev = f", max bone-length deviation {max(devs):.1f} mm" if devs else ""
        return (f"ok      {rel}: {len(e.get('ranges', []))} ranges, "
                f"{e.get('frames_filled', 0)} frames filled{dev}; {e.get('seconds', 0):.2f} s "
                f"on {e.get('worker') or e.get('host')}")
    return f"{status.upper():<7} {rel}: {e.get('error')}  (log: {e.get('log')})"


def _skipped_entry(p):
    rec = p.get("record") or {}
    e = dict(rec.get("entry") or {})
    e.update(status="skipped", reason=p["reason"], rel=p["spec"]["rel"],
             input=p["spec"]["input"], key=p["spec"]["key"])
    e.setdefault("outputs", list(rec.get("outputs", {})))
    return e


def _refused_entry(p):
    s = p["spec"]
    return {"input": s["input"], "rel": s["rel"], "kind": s["kind"], "method": s["method"],
            "key": s.get("key"), "status": "failed", "error": p["reason"],
            "outputs": [], "log": None}


def _upload_task_module(client):
    """Ship mab_farm.task (standard library only) to the cluster's scheduler and workers as a
    zip on their import path, so a farm's workers need `distributed` and nothing of ours."""
    import tempfile
    import zipfile

    here = os.path.dirname(os.path.abspath(__file__))
    folder = tempfile.mkdtemp(prefix="mab-farm-upload-")
    path = os.path.join(folder, "mab_farm_task.zip")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("mab_farm/__init__.py", '"""mab_farm\'s worker side (uploaded)."""\n')
        z.write(os.path.join(here, "task.py"), "mab_farm/task.py")
    try:
        client.upload_file(path)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _start_forkserver():
    """Start multiprocessing's fork server now, importing only `distributed`, so that it
    loads on the other core while this process plans the run; the local cluster's worker
    processes are then forked from it in a fraction of a second. Left to itself, distributed
    starts the server when the first worker starts, and first imports every optional package
    it knows of (bokeh, pandas, ...) in this process to preload them there."""
    import multiprocessing
    import multiprocessing.forkserver

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["distributed"])
    # Started with SIGINT ignored, which its processes keep: see _start_client.
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, previous)


def _dashboard_address(args, takes):
    if args.dashboard == "off":
        return None
    if args.dashboard == "auto":
        return ":8787" if takes >= DASHBOARD_TAKES else None
    return args.dashboard


def _start_client(args, takes):
    import dask
    from distributed import Client, LocalCluster

    dask.config.set({
        "distributed.scheduler.allowed-failures": max(0, args.retries),
        # Local workers fork from one server process that imported distributed once, instead
        # of each starting a fresh interpreter (spawn): faster to start, restart and close.
        "distributed.worker.multiprocessing-method": "forkserver",
    })
    if args.scheduler:
        client = Client(args.scheduler, timeout="30s")
        _upload_task_module(client)
        return client, None
    import distributed.utils

    # The fork server runs already (_start_forkserver), with its preload; distributed's own
    # would only import its optional packages here, to no use. (A private flag: without it,
    # the same run is only slower.)
    if getattr(distributed.utils, "_forkserver_preload_set", None) is False:
        distributed.utils._forkserver_preload_set = True
    n = _local_workers(args)
    # Ctrl-C in a terminal reaches the whole process group: the workers (and their tools)
    # start with SIGINT ignored, so the client alone handles it and closes the cluster in
    # order (a worker's tool then dies with its worker, see task._die_with_worker).
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=_dashboard_address(args, takes),
                               silence_logs=40)
    finally:
        signal.signal(signal.SIGINT, previous)
    return Client(cluster), cluster


def _local_workers(args):
    return args.workers or os.cpu_count() or 1


def _local_tool_threads(args):
    """Threads for each local worker's tool: the cores shared among the workers (the tools
    would otherwise each start one thread per core and fight over them)."""
    return max(1, (os.cpu_count() or 1) // _local_workers(args))


def _import_distributed_meanwhile():
    """Import distributed (most of a second) on a thread while this one hashes the tools
    and plans the run; the thread is joined before the cluster starts."""
    import importlib
    import threading

    t = threading.Thread(target=importlib.import_module, args=("distributed",), daemon=True,
                         name="import-distributed")
    t.start()
    return t


def run(args):
    out_dir = os.path.abspath(args.out)
    _check_method(args.method, _mab_binary(args))
    if args.dry_run:
        tools = resolve_tools(args)
        plans = planner.build(args, tools)
        _check_blend_tools(plans, tools)
        _print_plan(plans)
        return EXIT_OK
    os.makedirs(out_dir, exist_ok=True)
    lock = _lock(out_dir)
    t_start = time.time()
    if not args.scheduler:
        _start_forkserver()
    importing = _import_distributed_meanwhile()
    tools = resolve_tools(args)
    removed = planner.clean_stale_temporaries(out_dir)
    if removed:
        print(f"removed {removed} temporary file(s) an interrupted run left in {out_dir}")
    plans = planner.build(args, tools)
    _check_blend_tools(plans, tools)
    todo = [p for p in plans if p["action"] == "run"]
    if not args.scheduler:
        for p in todo:
            if p["spec"]["kind"] == "mab":
                p["spec"]["tool_env"] = {"RAYON_NUM_THREADS": str(_local_tool_threads(args))}
    entries = {p["spec"]["rel"]: _skipped_entry(p) for p in plans if p["action"] == "skip"}
    entries.update({p["spec"]["rel"]: _refused_entry(p) for p in plans
                    if p["action"] == "refuse"})
    for e in entries.values():
        if e["status"] != "skipped":
            print(_one_line(e))
    print(f"{len(plans)} takes: {len(todo)} to run, "
          f"{sum(1 for p in plans if p['action'] == 'skip')} done already, "
          f"{sum(1 for p in plans if p['action'] == 'refuse')} refused")
    cluster_info = {}
    interrupted = False
    if todo:
        importing.join()
        interrupted = _run_on_dask(args, todo, entries, cluster_info)
    # What attempts on lost workers left under temporary names (their tools died with them).
    planner.clean_stale_temporaries(out_dir)
    ordered = [entries[p["spec"]["rel"]] for p in plans]
    doc = reporting.build_report(args, tools, ordered, cluster_info, t_start, interrupted)
    _write_json_atomic(os.path.join(out_dir, planner.FARM_DIR, "report.json"), doc)
    if args.report:
        _write_json_atomic(os.path.abspath(args.report), doc)
    if args.html:
        reporting.write_html(doc, os.path.abspath(args.html))
    s = doc["summary"]
    print(f"done in {doc['seconds']:.1f} s: {s['ok']} repaired, {s['skipped']} skipped (done), "
          f"{s['failed']} failed" + (f", {s['interrupted']} interrupted" if interrupted else ""))
    for e in ordered:
        if e["status"] == "failed":
            print(f"  failed: {e['rel']}: {e.get('error')}")
    lost = [e["rel"] for e in ordered if e["status"] == "interrupted"]
    if lost:
        print(f"  interrupted: {', '.join(lost[:10])}"
              + (f" and {len(lost) - 10} more" if len(lost) > 10 else ""))
    lock.close()
    if interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK if s["failed"] == 0 else EXIT_FAILED


def _run_on_dask(args, todo, entries, info):
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    client, cluster = _start_client(args, len(todo))
    interrupted = False
    futures = {}
    try:
        info["scheduler"] = client.scheduler.address
        served = cluster is None or _dashboard_address(args, len(todo)) is not None
        info["dashboard"] = client.dashboard_link if served else None
        workers = client.run(os.getpid)
        info["workers"] = {w: pid for w, pid in sorted(workers.items())}
        if info["dashboard"] or args.scheduler:
            print(f"scheduler {info['scheduler']}, dashboard {info['dashboard']}")
        else:
            print(f"scheduler {info['scheduler']}, dashboard off ("
                  + (f"a run of {len(todo)} takes; " if args.dashboard == "auto" else "")
                  + "--dashboard :8787 serves it)")
        listed = [f"{w} (pid {pid})" for w, pid in info["workers"].items()]
        if not listed:
            print("workers: none yet; the takes wait for the scheduler's first worker")
        else:
            print(f"workers ({len(listed)}): " + ", ".join(listed[:8])
                  + (f" and {len(listed) - 8} more" if len(listed) > 8 else ""))
        # Longest first, so the run does not end waiting on one of them: .blend takes (a
        # Blender start each), then the biggest files.
        todo = sorted(todo, key=lambda p: (p["spec"]["kind"] != "blend",
                                           -os.path.getsize(p["spec"]["input"])))
        for p in todo:
            s = p["spec"]
            if os.path.exists(s["log"]):
                os.remove(s["log"])
            f = client.submit(run_take, s, key=f"take-{s['key'][:16]}-{s['rel']}", pure=False,
                              retries=0)
            futures[f] = p
        t_tasks = time.perf_counter()
        done_count = 0
        bar = _progress(len(todo), args.no_progress)
        try:
            for f in as_completed(list(futures)):
                p = futures[f]
                try:
                    e = f.result()
                except KilledWorker as exc:
                    e = _refused_entry(p)
                    e["error"] = (f"lost its worker {args.retries + 1} times (the last: "
                                  f"{getattr(exc, 'last_worker', None)}); see its log")
                    e["log"] = p["spec"]["log"]
                except Exception as exc:  # noqa: BLE001
                    e = _refused_entry(p)
                    e["error"] = f"{type(exc).__name__}: {exc}"
                    e["log"] = p["spec"]["log"]
                e["attempts"] = _attempts(p["spec"]["log"])
                entries[p["spec"]["rel"]] = e
                done_count += 1
                bar.write(f"[{done_count}/{len(todo)}] " + _one_line(e))
                bar.update(1)
        finally:
            bar.close()
        # From the first submit to the last result: the run less cluster start and shutdown.
        info["tasks_seconds"] = time.perf_counter() - t_tasks
    except KeyboardInterrupt:
        interrupted = True
        print("interrupted: stopping; takes not finished keep their old outputs (or none); "
              "run the same command again to finish", file=sys.stderr)
        try:
            client.cancel(list(futures))
        except Exception:  # noqa: BLE001
            pass
    finally:
        try:
            client.close(timeout=10)
        finally:
            if cluster is not None:
                cluster.close(timeout=10)
    if interrupted:
        # Now that no worker runs: what finished (recorded) counts, the rest was lost.
        for p in futures.values():
            if p["spec"]["rel"] not in entries:
                entries[p["spec"]["rel"]] = _finished_or_interrupted(p)
    return interrupted


def _finished_or_interrupted(p):
    """A take whose result the client had not collected when interrupted: done if its worker
    recorded it (outputs in place, checksums matching), else interrupted."""
    s = p["spec"]
    record = planner._read_record(s["record"])
    if record and record.get("key") == s["key"] and planner._outputs_intact(record):
        e = dict(record.get("entry") or {})
        e.update(status="ok", attempts=_attempts(s["log"]))
        return e
    return _refused_entry(p) | {"status": "interrupted", "error": "the run was interrupted",
                                "log": s["log"]}


def _attempts(log):
    try:
        with open(log) as f:
            return sum(1 for ln in f if ln.startswith("start "))
    except OSError:
        return 0


class _NoBar:
    def write(self, text):
        print(text, flush=True)

    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total, disabled):
    if disabled or not sys.stderr.isatty():
        return _NoBar()
    from tqdm import tqdm

    bar = tqdm(total=total, unit="take", file=sys.stderr, dynamic_ncols=True,
               mininterval=0.5, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} takes "
                                           "[{elapsed}<{remaining}, {rate_fmt}]")

    class _Bar:
        def write(self, text):
            bar.write(text, file=sys.stdout)
            sys.stdout.flush()

        def update(self, n):
            bar.update(n)

        def close(self):
            bar.close()

    return _Bar()


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv

    def _term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    try:
        args = parse_args(argv)
        return run(args)
    except (Usage, planner.PlanError) as exc:
        print(f"farm.sh: error: {exc}", file=sys.stderr)
        return EXIT_SETUP
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
