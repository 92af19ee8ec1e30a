"""Farm speed: 20 real BVH takes, `mab repair` one after another vs `scripts/farm.sh repair`
on a LocalCluster of 2 workers (issue 14's target: the farm in <= 0.6x the serial time).

    scripts/farm.sh python bench/farm/bench_farm.py [--set whole|snippets|both] [--takes 20]
        [--workers 2] [--repeats 3] [--method mab] [--json out.json]

Two sets of 20 takes, both real CMU capture:
- whole: the first 20 CMU clips of ../shared/data/cmu/subjects (298 to 2,645 frames at 120
  fps, 2.5 to 22 s), each written as BVH by `mab repair` with no ranges (the take unchanged,
  in the BVH a pipeline would hold), into a temporary folder. Each take gets one marked gap
  of 40 frames every 240 frames (2 s), on lradius, rtibia, rhumerus and lfemur in turn: a
  take that needs cleaning throughout.
- snippets: the first 20 of cmu/bvh's 240-frame (2 s) cgspeed windows, each with the same
  two marked gaps (LeftForeArm frames 50-89, RightLeg 100-160). Here each take is ~0.15 s
  of work, so the farm's fixed start (Python, importing Dask, the cluster: about a second on
  a 2-core machine) weighs as much as half the takes.

The serial baseline runs `mab repair` in a subprocess per take, as a shell loop would; the
farm figure is the whole command's wall time (Python start, cluster start, the takes,
shutdown), run as a user would (default options; the dashboard is off below 50 takes), and
the farm's own time from the first task submitted to the last result is printed beside it,
and so is the same subprocesses run N at a time by a plain thread pool (what this machine
allows with one process per take and no scheduler). Every farm output is compared byte for
byte with the serial one. The machine's load average is printed at the start and the end:
on a shared machine the figures move with it.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DATA = os.environ.get("MAB_DATA") or os.path.join(REPO, "..", "shared", "data")
SNIPPET_RANGES = {"ranges": [{"bone": "LeftForeArm", "frame_start": 50, "frame_end": 89},
                             {"bone": "RightLeg", "frame_start": 100, "frame_end": 160}]}
WHOLE_BONES = ("lradius", "rtibia", "rhumerus", "lfemur")
GAP_EVERY, GAP_FRAMES = 240, 40


def load():
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def frames_of(bvh):
    with open(bvh) as f:
        for line in f:
            if line.startswith("Frames:"):
                return int(line.split()[1])
    raise ValueError(f"{bvh}: no Frames: line")


def whole_takes(mab, n, inp, ranges, tmp):
    """The first n CMU clips as BVH takes, with a gap every GAP_EVERY frames."""
    subjects = os.path.join(DATA, "cmu", "subjects")
    clips = sorted(os.path.join(root, f) for root, _, files in os.walk(subjects)
                   for f in files if f.endswith(".amc"))[:n]
    assert len(clips) == n, f"only {len(clips)} clips under {subjects}"
    empty = os.path.join(tmp, "no-ranges.json")
    with open(empty, "w") as f:
        json.dump({"ranges": []}, f)
    names = []
    for clip in clips:
        name = os.path.basename(clip)[:-4] + ".bvh"
        out = os.path.join(inp, name)
        subprocess.run([mab, "repair", clip, "--ranges", empty, "--output", out, "--method",
                        "linear"], check=True, stdout=subprocess.DEVNULL)
        frames = frames_of(out)
        gaps = [{"bone": WHOLE_BONES[k % len(WHOLE_BONES)], "frame_start": s,
                 "frame_end": min(s + GAP_FRAMES - 1, frames - 1)}
                for k, s in enumerate(range(100, frames - 1, GAP_EVERY))]
        with open(os.path.join(ranges, name[:-4] + ".json"), "w") as f:
            json.dump({"ranges": gaps}, f)
        names.append((name, frames))
    return names


def snippet_takes(n, inp, ranges):
    bvh_dir = os.path.join(DATA, "cmu", "bvh")
    # The MotionBuilder-named takes (the 131_* use other bone names).
    names = sorted(f for f in os.listdir(bvh_dir) if f.endswith(".bvh")
                   and not f.startswith("131_"))[:n]
    assert len(names) == n, f"only {len(names)} takes in {bvh_dir}"
    for name in names:
        os.symlink(os.path.join(bvh_dir, name), os.path.join(inp, name))
        with open(os.path.join(ranges, name[:-4] + ".json"), "w") as f:
            json.dump(SNIPPET_RANGES, f)
    return [(name, frames_of(os.path.join(inp, name))) for name in names]


def bench_set(label, args, mab, tmp):
    inp, ranges = os.path.join(tmp, "in"), os.path.join(tmp, "ranges")
    os.makedirs(inp)
    os.makedirs(ranges)
    takes = (whole_takes(mab, args.takes, inp, ranges, tmp) if label == "whole"
             else snippet_takes(args.takes, inp, ranges))
    names = [t for t, _ in takes]
    frames = [f for _, f in takes]
    print(f"\n{label}: {len(names)} takes ({names[0]} .. {names[-1]}), {sum(frames):,} frames "
          f"({min(frames)} to {max(frames)} per take), method {args.method}, {args.workers} "
          f"workers, {os.cpu_count()} cores; mab {mab}")
    load_start = load()
    print(f"load average at start: {load_start}")

    def one(out, n):
        subprocess.run([mab, "repair", os.path.join(inp, n), "--ranges",
                        os.path.join(ranges, n[:-4] + ".json"), "--method", args.method,
                        "--output", os.path.join(out, n), "--report",
                        os.path.join(out, n + ".json")], check=True,
                       stdout=subprocess.DEVNULL)

    serial, pool, farm, tasks = [], [], [], []
    for rep in range(args.repeats):
        out = os.path.join(tmp, f"serial{rep}")
        os.makedirs(out)
        t0 = time.perf_counter()
        for n in names:
            one(out, n)
        serial.append(time.perf_counter() - t0)
        out = os.path.join(tmp, f"pool{rep}")
        os.makedirs(out)
        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.workers) as ex:
            list(ex.map(lambda n: one(out, n), names))
        pool.append(time.perf_counter() - t0)
        out = os.path.join(tmp, f"farm{rep}")
        t0 = time.perf_counter()
        proc = subprocess.run([os.path.join(REPO, "scripts", "farm.sh"), "repair", inp,
                               "--out", out, "--workers", str(args.workers), "--method",
                               args.method, "--ranges-dir", ranges, "--no-progress",
                               "--mab", mab],
                              capture_output=True, text=True)
        farm.append(time.perf_counter() - t0)
        if proc.returncode != 0:
            sys.exit(f"farm run failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
        with open(os.path.join(out, "_farm", "report.json")) as f:
            doc = json.load(f)
        tasks.append(doc["cluster"]["tasks_seconds"])
        for n in names:  # the farm wrote what mab writes alone
            with open(os.path.join(out, n), "rb") as a, \
                    open(os.path.join(tmp, f"serial{rep}", n), "rb") as b:
                assert a.read() == b.read(), n
        print(f"  run {rep + 1}: serial {serial[-1]:.2f} s, {args.workers} at a time "
              f"{pool[-1]:.2f} s, farm {farm[-1]:.2f} s "
              f"(tasks {tasks[-1]:.2f} s), load {load()}")
    load_end = load()
    s, p, f, t = (statistics.median(x) for x in (serial, pool, farm, tasks))
    print(f"load average at end: {load_end}")
    print(f"{label}, median of {args.repeats}: serial {s:.2f} s; {args.workers} subprocesses "
          f"at a time (no scheduler) {p:.2f} s = {p / s:.2f}x; farm {f:.2f} s = {f / s:.2f}x "
          f"(whole command); farm tasks only {t:.2f} s = {t / s:.2f}x")
    return {"takes": names, "frames": frames, "serial_s": serial, "farm_s": farm,
            "tasks_s": tasks, "pool_s": pool, "load_start": load_start, "load_end": load_end,
            "ratio_whole": f / s, "ratio_tasks": t / s, "ratio_pool": p / s}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", choices=("whole", "snippets", "both"), default="both")
    ap.add_argument("--takes", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--method", default="mab")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    mab = os.environ.get("MAB_BIN") or os.path.join(REPO, "target", "release", "mab")
    sets = ("whole", "snippets") if args.set == "both" else (args.set,)
    doc = {"method": args.method, "workers": args.workers, "cores": os.cpu_count()}
    for label in sets:
        doc[label] = bench_set(label, args, mab, tempfile.mkdtemp(prefix="mab-farm-bench-"))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
