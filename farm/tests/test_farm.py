"""The farm end to end: `python -m mab_farm repair` on a real LocalCluster (2 worker
processes) over real takes from ../shared/data, the real `mab` binary and real `blender -b`.

Run by `scripts/farm.sh selftest` (which `scripts/test.sh` calls), with $MAB_BIN, $MAB_LIBRARY
and $MAB_DATA set; nothing here is skipped: a missing tool or data file is a failure.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
DATA = os.environ.get("MAB_DATA") or os.path.join(REPO, "..", "shared", "data")
MAB = os.environ.get("MAB_BIN") or os.path.join(REPO, "target", "test-release", "mab")
FIXTURE_BLEND = os.path.join(REPO, "blend_fixtures", "walk_08_01.blend")
# Real takes whose detectors find gaps (131_*: 1000+ frames; 39_05_1: 240).
TAKES = ["131_01.bvh", "131_02.bvh", "39_05_1.bvh"]
DAMAGED_FROM = "12_01_1.bvh"
TMP_MARK = ".mabfarm-tmp-"


def data(rel):
    path = os.path.join(DATA, rel)
    assert os.path.isfile(path), f"real data missing: {path} (set MAB_DATA)"
    return path


def farm_cmd(*args):
    return [sys.executable, "-m", "mab_farm", *args]


def farm_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.path.join(REPO, "farm") + os.pathsep + env.get("PYTHONPATH", "")
    env["MAB_BIN"] = MAB
    assert os.path.isfile(MAB), f"no mab binary at {MAB}"
    assert os.environ.get("MAB_LIBRARY") and os.path.isfile(os.environ["MAB_LIBRARY"]), \
        "MAB_LIBRARY must name a built libmab (scripts/farm.sh selftest sets it)"
    assert shutil.which("blender"), "no blender on PATH (scripts/setup_blender.sh installs it)"
    return env


def make_inputs(root):
    """3 real takes (symlinks), one damaged (truncated mid-frame) and the .blend fixture, one
    folder down, as a shoot's day folders would be."""
    inp = root / "shoot"
    (inp / "day2").mkdir(parents=True)
    for t in TAKES:
        os.symlink(data(f"cmu/bvh/{t}"), inp / t)
    with open(data(f"cmu/bvh/{DAMAGED_FROM}"), "rb") as f:
        whole = f.read()
    (inp / "day2" / "damaged.bvh").write_bytes(whole[: len(whole) * 2 // 3])
    shutil.copyfile(FIXTURE_BLEND, inp / "day2" / "walk_08_01.blend")
    return inp


def snapshot(out):
    """Every file under out (not _farm/): path -> (mtime_ns, bytes)."""
    snap = {}
    for root, dirs, names in os.walk(out):
        dirs[:] = [d for d in dirs if d != "_farm"]
        for n in names:
            p = os.path.join(root, n)
            with open(p, "rb") as f:
                snap[os.path.relpath(p, out)] = (os.stat(p).st_mtime_ns, f.read())
    return snap


def no_temporaries(out):
    left = [os.path.join(r, n) for r, _, ns in os.walk(out) for n in ns if TMP_MARK in n]
    left += [os.path.join(out, "_farm", "tmp", n)
             for n in os.listdir(os.path.join(out, "_farm", "tmp"))] \
        if os.path.isdir(os.path.join(out, "_farm", "tmp")) else []
    return left


def wait_for_start(log, proc, timeout=120):
    """The worker pid from the first 'start' line of a take's log, as soon as it appears."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"farm ended before the take started: {out[-2000:]} {err[-2000:]}")
        try:
            with open(log) as f:
                for line in f:
                    if line.startswith("start "):
                        fields = dict(kv.split("=", 1) for kv in line.split()[2:])
                        return int(fields["pid"])
        except FileNotFoundError:
            pass
        time.sleep(0.01)
    pytest.fail(f"no take started within {timeout} s ({log})")


def direct_repair(src, dst, *args):
    proc = subprocess.run([MAB, "repair", src, "--output", dst, *args],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    with open(dst, "rb") as f:
        return f.read()


def test_farm_repairs_survives_a_killed_worker_and_resumes(tmp_path):
    env = farm_env()
    inp = make_inputs(tmp_path)
    out = tmp_path / "out"
    report = tmp_path / "report.json"
    html = tmp_path / "report.html"
    cmd = farm_cmd("repair", str(inp), "--out", str(out), "--workers", "2", "--detect",
                   "--method", "spline", "--report", str(report), "--html", str(html),
                   "--dashboard", ":0")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    # Kill, by its pid, the worker process that is repairing the .blend take (Blender takes
    # seconds, so it is still in flight when the kill lands).
    blend_log = out / "_farm" / "logs" / "day2" / "walk_08_01.blend.log"
    killed = wait_for_start(blend_log, proc)
    os.kill(killed, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 2, stdout[-3000:] + stderr[-3000:]

    doc = json.loads(report.read_text())
    by = {e["rel"]: e for e in doc["takes"]}
    assert set(by) == {*TAKES, "day2/damaged.bvh", "day2/walk_08_01.blend"}
    assert doc["summary"] == {"takes": 5, "ok": 4, "skipped": 0, "failed": 1,
                              "interrupted": 0}
    assert not doc["all_ok"]
    # The damaged take fails alone, with the file, line and frame of the damage.
    bad = by["day2/damaged.bvh"]
    assert bad["status"] == "failed"
    assert "damaged.bvh:" in bad["error"] and "frame" in bad["error"], bad["error"]
    assert not os.path.exists(out / "day2" / "damaged.bvh")
    assert "day2/damaged.bvh" in stdout

    # The .blend take was running on the killed worker, was started again elsewhere, finished.
    blend = by["day2/walk_08_01.blend"]
    assert blend["status"] == "ok", blend
    assert blend["attempts"] == 2, blend_log.read_text()
    assert blend["pid"] != killed
    assert blend["frames_filled"] > 0 and blend["ranges"]
    assert blend["bone_lengths"] and "max_mm" in blend["bone_lengths"][0]
    with open(out / "day2" / "walk_08_01.blend", "rb") as f:
        magic = f.read(7)
    assert magic == b"BLENDER" or magic[:4] == b"\x28\xb5\x2f\xfd", magic  # plain or zstd

    # Each BVH output is byte for byte what `mab repair` writes for the same take alone.
    for t in TAKES:
        e = by[t]
        assert e["status"] == "ok", e
        assert e["method"] == "spline" and e["worker"].startswith("tcp://")
        assert e["seconds"] > 0 and e["ranges"], e
        want = direct_repair(data(f"cmu/bvh/{t}"), str(tmp_path / f"direct_{t}"), "--detect",
                             "--method", "spline")
        assert (out / t).read_bytes() == want, t
        tool = json.loads(open(e["tool_report"]).read())
        assert tool["ranges"] == e["ranges"]
        assert e["frames_filled"] > 0
    # 131_01's detected ranges include a bone with a length (most detections here are on
    # zero-length joints, which have none to keep).
    assert by["131_01.bvh"]["bone_lengths"][0]["max_mm"] > 0
    assert no_temporaries(out) == []

    page = html.read_text()
    assert "<svg" in page and "1 FAILED" in page
    for rel in by:
        assert rel in page

    # A rerun skips every finished take, touches none of their files, and tries the damaged
    # one again (still failing: exit 2).
    before = snapshot(out)
    rerun = subprocess.run(cmd[:-4] + ["--no-progress"] + cmd[-2:], capture_output=True,
                           text=True, env=env, timeout=240)
    assert rerun.returncode == 2, rerun.stdout[-3000:] + rerun.stderr[-3000:]
    doc2 = json.loads(report.read_text())
    assert doc2["summary"]["skipped"] == 4 and doc2["summary"]["failed"] == 1, doc2["summary"]
    assert snapshot(out) == before

    # What changed is redone: another method changes every key; another input changes one.
    dry = subprocess.run(farm_cmd("repair", str(inp), "--out", str(out), "--detect",
                                  "--method", "linear", "--dry-run"),
                         capture_output=True, text=True, env=env, timeout=120)
    assert dry.returncode == 0, dry.stderr
    assert dry.stdout.count("changed since the last run") == 4, dry.stdout
    os.remove(inp / TAKES[0])
    os.symlink(data("cmu/bvh/131_03.bvh"), inp / TAKES[0])
    dry = subprocess.run(farm_cmd("repair", str(inp), "--out", str(out), "--detect",
                                  "--method", "spline", "--dry-run"),
                         capture_output=True, text=True, env=env, timeout=120)
    lines = {ln.split()[1]: ln.split()[0] for ln in dry.stdout.splitlines()[:-1]}
    assert lines == {TAKES[0]: "run", TAKES[1]: "skip", TAKES[2]: "skip",
                     "day2/damaged.bvh": "run", "day2/walk_08_01.blend": "skip"}, dry.stdout
    assert snapshot(out) == before
    dry = subprocess.run(farm_cmd("repair", str(inp), "--out", str(out), "--detect",
                                  "--method", "spline", "--redo", "--dry-run"),
                         capture_output=True, text=True, env=env, timeout=120)
    # (TAKES[0] changed above; the other three finished takes run again only for --redo)
    assert dry.stdout.count("run again (--redo)") == 3, dry.stdout
    assert "5 takes: 5 to run" in dry.stdout, dry.stdout


def test_ranges_dir_refusals_and_an_interrupted_run(tmp_path):
    """--ranges-dir gives each take its ranges; an output the farm did not write is never
    replaced without --overwrite; a take with no ranges file fails with the reason; SIGINT
    (Ctrl-C) mid-run loses only what was in flight and the same command then finishes."""
    env = farm_env()
    inp = tmp_path / "shoot"
    inp.mkdir()
    takes = ["08_01_1.bvh", "12_01_1.bvh", "131_01.bvh"]
    for t in takes:
        os.symlink(data(f"cmu/bvh/{t}"), inp / t)
    ranges = tmp_path / "ranges"
    ranges.mkdir()
    marked = {"ranges": [{"bone": "LeftForeArm", "frame_start": 50, "frame_end": 89},
                         {"bone": "RightLeg", "frame_start": 100, "frame_end": 160}]}
    for t in takes[:2]:
        (ranges / (t[:-4] + ".json")).write_text(json.dumps(marked))
    out = tmp_path / "out"
    out.mkdir()
    (out / "12_01_1.bvh").write_text("someone else's file\n")
    cmd = farm_cmd("repair", str(inp), "--out", str(out), "--workers", "2", "--method", "pca",
                   "--ranges-dir", str(ranges), "--no-progress", "--dashboard", ":0")
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert run.returncode == 2, run.stdout + run.stderr
    doc = json.loads((out / "_farm" / "report.json").read_text())
    by = {e["rel"]: e for e in doc["takes"]}
    assert by["08_01_1.bvh"]["status"] == "ok"
    assert [r["bone"] for r in by["08_01_1.bvh"]["ranges"]] == ["LeftForeArm", "RightLeg"]
    assert by["08_01_1.bvh"]["frames_filled"] == 40 + 61
    want = direct_repair(data("cmu/bvh/08_01_1.bvh"), str(tmp_path / "d.bvh"), "--ranges",
                         str(ranges / "08_01_1.json"), "--method", "pca")
    assert (out / "08_01_1.bvh").read_bytes() == want
    assert "--overwrite" in by["12_01_1.bvh"]["error"]
    assert (out / "12_01_1.bvh").read_text() == "someone else's file\n"
    assert "no ranges file" in by["131_01.bvh"]["error"]

    # Ctrl-C while takes are in flight: exit 130, finished outputs kept, nothing half-written.
    # 131_01 names its bones the 3dsMax way.
    (ranges / "131_01.json").write_text(json.dumps(
        {"ranges": [{"bone": "LeftElbow", "frame_start": 300, "frame_end": 419},
                    {"bone": "RightKnee", "frame_start": 600, "frame_end": 700}]}))
    # As a terminal's Ctrl-C: SIGINT to the whole process group (client, nannies, workers).
    proc = subprocess.Popen(cmd + ["--overwrite", "--method", "mab"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, process_group=0)
    wait_for_start(out / "_farm" / "logs" / "131_01.bvh.log", proc)
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted" in stderr and "Traceback" not in stderr, stderr
    doc = json.loads((out / "_farm" / "report.json").read_text())
    assert doc["interrupted"] and doc["summary"]["interrupted"] >= 1, doc["summary"]
    # Every output is whole: the earlier pca repair, the new mab one, or the foreign file.
    wants = {t: {direct_repair(data(f"cmu/bvh/{t}"), str(tmp_path / f"{m}_{t}"), "--ranges",
                               str(ranges / (t[:-4] + ".json")), "--method", m)
                 for m in ("pca", "mab")} for t in takes}
    wants["12_01_1.bvh"].add(b"someone else's file\n")
    for t in takes:
        if (out / t).exists():
            assert (out / t).read_bytes() in wants[t], t
    again = subprocess.run(cmd + ["--overwrite", "--method", "mab"], capture_output=True,
                           text=True, env=env, timeout=240)
    assert again.returncode == 0, again.stdout + again.stderr
    doc = json.loads((out / "_farm" / "report.json").read_text())
    assert doc["all_ok"] and doc["summary"]["ok"] + doc["summary"]["skipped"] == 3
    for t in takes:
        assert (out / t).read_bytes() == (tmp_path / f"mab_{t}").read_bytes(), t
    assert no_temporaries(out) == []


def test_an_existing_scheduler_with_workers_that_lack_the_package(tmp_path):
    """`--scheduler`: a `dask scheduler` and a `dask worker` started by hand, as on a farm,
    whose Python has `distributed` but not mab_farm (the client uploads the worker side)."""
    env = farm_env()
    bare = {k: v for k, v in env.items() if k != "PYTHONPATH"}
    dask_cli = os.path.join(os.path.dirname(sys.executable), "dask")
    sched_file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen(
            [dask_cli, "scheduler", "--scheduler-file", str(sched_file), "--port", "0",
             "--dashboard-address", ":0", "--host", "127.0.0.1"], env=bare, cwd=tmp_path,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        t_end = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < t_end:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen(
            [dask_cli, "worker", address, "--nworkers", "2", "--nthreads", "1"], env=bare,
            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        inp = tmp_path / "shoot"
        inp.mkdir()
        for t in ("131_01.bvh", "39_05_2.bvh"):
            os.symlink(data(f"cmu/bvh/{t}"), inp / t)
        # An ASF/AMC take: the clip with its subject's skeleton beside it.
        (inp / "amc").mkdir()
        for f in ("09.asf", "09_10.amc"):
            os.symlink(data(f"cmu/subjects/09/{f}"), inp / "amc" / f)
        # A damaged .blend (cut short): Blender's own reason comes back.
        with open(FIXTURE_BLEND, "rb") as f:
            (inp / "cut.blend").write_bytes(f.read()[:100_000])
        out = tmp_path / "out"
        run = subprocess.run(farm_cmd("repair", str(inp), "--out", str(out), "--scheduler",
                                      address, "--no-progress"),
                             capture_output=True, text=True, env=env, timeout=180)
        assert run.returncode == 2, run.stdout + run.stderr
        assert f"scheduler {address}" in run.stdout
        doc = json.loads((out / "_farm" / "report.json").read_text())
        assert doc["summary"]["ok"] == 3 and doc["summary"]["failed"] == 1, doc["summary"]
        cut = next(e for e in doc["takes"] if e["rel"] == "cut.blend")
        # (Blender 3.4 says "Failed to read blend file '.../cut.blend': Missing DNA block")
        assert "cut.blend" in cut["error"] and "blend file" in cut["error"], cut
        assert not (out / "cut.blend").exists()
        for t in ("131_01.bvh", "39_05_2.bvh"):
            want = direct_repair(data(f"cmu/bvh/{t}"), str(tmp_path / t), "--detect")
            assert (out / t).read_bytes() == want, t
        want = direct_repair(data("cmu/subjects/09/09_10.amc"), str(tmp_path / "09_10.bvh"),
                             "--detect")
        assert (out / "amc" / "09_10.bvh").read_bytes() == want
        amc = next(e for e in doc["takes"] if e["rel"] == "amc/09_10.amc")
        assert amc["ranges"], amc  # its four all-zero first frames, at least
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_run_killed_outright_loses_only_takes_in_flight(tmp_path):
    """SIGKILL of the farm itself (no handler runs): the takes already recorded stay done and
    whole, no output is half-written, and the same command finishes the rest."""
    env = farm_env()
    inp = tmp_path / "shoot"
    inp.mkdir()
    ranges = tmp_path / "ranges"
    ranges.mkdir()
    takes = sorted(n for n in os.listdir(os.path.join(DATA, "cmu", "bvh"))
                   if n.startswith(("08_", "12_")))[:8]
    marked = {"ranges": [{"bone": "LeftForeArm", "frame_start": 50, "frame_end": 89},
                         {"bone": "RightLeg", "frame_start": 100, "frame_end": 160}]}
    for t in takes:
        os.symlink(data(f"cmu/bvh/{t}"), inp / t)
        (ranges / (t[:-4] + ".json")).write_text(json.dumps(marked))
    out = tmp_path / "out"
    cmd = farm_cmd("repair", str(inp), "--out", str(out), "--workers", "2", "--method", "mab",
                   "--ranges-dir", str(ranges), "--no-progress", "--dashboard", ":0")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env)
    manifest = out / "_farm" / "manifest"
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and proc.poll() is None:
        if manifest.is_dir() and any(manifest.iterdir()):
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.kill()
    proc.wait()
    time.sleep(1)  # the cluster's processes go with it (workers lose their nanny and scheduler)
    wants = {t: direct_repair(data(f"cmu/bvh/{t}"), str(tmp_path / t), "--ranges",
                              str(ranges / (t[:-4] + ".json")), "--method", "mab")
             for t in takes}
    records = [json.loads(p.read_text()) for p in manifest.iterdir()]
    # Done: recorded, and the output renamed into place (a kill between the two renames
    # leaves a record whose output checksum does not match, which the rerun redoes).
    done = {r["rel"] for r in records
            if all(os.path.isfile(o) and open(o, "rb").read() == wants[r["rel"]]
                   for o in r["outputs"])}
    assert done and len(done) < len(takes), done
    for t in takes:  # whatever is there is whole
        if (out / t).exists():
            assert (out / t).read_bytes() == wants[t], t
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert again.returncode == 0, again.stdout + again.stderr
    doc = json.loads((out / "_farm" / "report.json").read_text())
    assert doc["summary"]["skipped"] >= len(done) and doc["all_ok"], doc["summary"]
    assert {e["rel"] for e in doc["takes"] if e["status"] == "skipped"} >= done
    for t in takes:
        assert (out / t).read_bytes() == wants[t], t
    assert no_temporaries(out) == []


def test_methods_are_the_binarys(tmp_path):
    """--method takes what `mab methods --json` lists (the library's one registry) and
    refuses anything else before a run starts."""
    env = farm_env()
    inp = tmp_path / "shoot"
    inp.mkdir()
    os.symlink(data("cmu/bvh/39_05_1.bvh"), inp / "39_05_1.bvh")
    listed = json.loads(subprocess.run([MAB, "methods", "--json"], capture_output=True,
                                       text=True, check=True).stdout)
    names = [m["name"] for m in listed]
    assert {"mab", "blend", "pca", "spline", "linear"} <= set(names)
    for m in names:
        dry = subprocess.run(farm_cmd("repair", str(inp), "--out", str(tmp_path / "out"),
                                      "--method", m, "--dry-run"),
                             capture_output=True, text=True, env=env, timeout=120)
        assert dry.returncode == 0 and "1 to run" in dry.stdout, dry.stdout + dry.stderr
    bad = subprocess.run(farm_cmd("repair", str(inp), "--out", str(tmp_path / "out"),
                                  "--method", "cubic"),
                         capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode == 1, bad.stdout + bad.stderr
    assert "--method cubic" in bad.stderr and "blend" in bad.stderr, bad.stderr
    assert not (tmp_path / "out").exists()
