"""Farm speed: 20 real BVH takes, `mab repair` one after another vs `scripts/farm.sh repair`
on a LocalCluster of 2 workers (issue 14's target: the farm in <= 0.6x the serial time).

    scripts/farm.sh python bench/farm/bench_farm.py [--takes 20] [--workers 2] [--repeats 3]
        [--method mab] [--json out.json]

Every take gets the same two marked gaps (LeftForeArm frames 50-89, RightLeg 100-160; the
ranges files are written to a temporary folder), so each one really runs its filler. The
serial baseline runs `mab repair` in a subprocess per take, as a shell loop would; the farm
figure is the whole command's wall time (Python start, cluster start, the takes, shutdown),
and the farm's own time from the first task submitted to the last result is printed beside
it, and so is the same subprocesses run N at a time by a plain thread pool (what this
machine allows at all, with no scheduler). The machine's load average is printed at the start and the end: on a shared machine
the figures move with it.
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
RANGES = {"ranges": [{"bone": "LeftForeArm", "frame_start": 50, "frame_end": 89},
                     {"bone": "RightLeg", "frame_start": 100, "frame_end": 160}]}


def load():
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--takes", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--method", default="mab")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    mab = os.environ.get("MAB_BIN") or os.path.join(REPO, "target", "release", "mab")
    bvh_dir = os.path.join(DATA, "cmu", "bvh")
    # The MotionBuilder-named takes (the 131_* use other bone names).
    names = sorted(n for n in os.listdir(bvh_dir) if n.endswith(".bvh")
                   and not n.startswith("131_"))[: args.takes]
    assert len(names) == args.takes, f"only {len(names)} takes in {bvh_dir}"
    tmp = tempfile.mkdtemp(prefix="mab-farm-bench-")
    inp, ranges = os.path.join(tmp, "in"), os.path.join(tmp, "ranges")
    os.makedirs(inp)
    os.makedirs(ranges)
    for n in names:
        os.symlink(os.path.join(bvh_dir, n), os.path.join(inp, n))
        with open(os.path.join(ranges, n[:-4] + ".json"), "w") as f:
            json.dump(RANGES, f)
    print(f"{len(names)} takes ({names[0]} .. {names[-1]}), method {args.method}, "
          f"{args.workers} workers, {os.cpu_count()} cores; mab {mab}")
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
        # The ceiling on this machine: the same subprocesses, N at a time, no scheduler.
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
                               "--dashboard", ":0", "--mab", mab],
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
    print(f"median of {args.repeats}: serial {s:.2f} s; {args.workers} subprocesses at a time "
          f"(no scheduler) {p:.2f} s = {p / s:.2f}x; farm {f:.2f} s = {f / s:.2f}x (whole "
          f"command); farm tasks only {t:.2f} s = {t / s:.2f}x")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"takes": names, "method": args.method, "workers": args.workers,
                       "cores": os.cpu_count(), "serial_s": serial, "farm_s": farm,
                       "tasks_s": tasks, "pool_s": pool, "load_start": load_start, "load_end": load_end,
                       "ratio_whole": f / s, "ratio_tasks": t / s, "ratio_pool": p / s}, fh, indent=1)


if __name__ == "__main__":
    main()
