"""The headless batch entry end to end, in a subprocess of the same Blender flavour that runs
these tests (the bpy wheel's Python, or the blender binary with -b)."""

import json
import os
import shutil
import subprocess
import sys

import bpy

from conftest import FIXTURES, REPO, require_data

BATCH = os.path.join(REPO, "addon", "mab_repair", "batch.py")


def batch_command(args):
    binary = bpy.app.binary_path or ""
    if os.path.basename(binary).startswith("blender"):
        return [binary, "-b", "--factory-startup", "--python-exit-code", "1", "--python", BATCH,
                "--", *args]
    return [sys.executable, BATCH, *args]


def run_batch(args, tmp_path):
    env = dict(os.environ)
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "user")
    proc = subprocess.run(batch_command(args), capture_output=True, text=True, env=env,
                          timeout=600)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("[")]
    return proc, lines


def _fixture_with_ranges(tmp_path):
    """A copy of the walk fixture whose ranges are stored on the take, as an animator saves."""
    src = os.path.join(FIXTURES, "walk_08_01.blend")
    dst = tmp_path / "inputs" / "walk_08_01.blend"
    dst.parent.mkdir()
    shutil.copyfile(src, dst)
    bpy.ops.wm.open_mainfile(filepath=str(dst))
    from conftest import ensure_registered, mark_truth_ranges, truth_record

    ensure_registered()
    obj = bpy.data.objects["walk_08_01"]
    mark_truth_ranges(obj, truth_record("walk_08_01"))
    bpy.ops.wm.save_mainfile()
    return dst


def test_batch_repairs_blend_and_bvh_and_writes_its_report(tmp_path, lib):
    blend = _fixture_with_ranges(tmp_path)
    bvh = require_data("cmu/bvh/12_01_1.bvh")
    out = tmp_path / "out"
    report = tmp_path / "report.json"
    proc, lines = run_batch(["--input", str(blend.parent), bvh, "--output", str(out),
                             "--detect", "--method", "spline", "--report", str(report)], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert len(lines) == 2, proc.stdout
    r = json.loads(report.read_text())
    assert r["ok"] == 2 and r["failed"] == 0
    by_take = {e["take"]: e for e in r["takes"]}
    walk = by_take["walk_08_01"]
    assert walk["status"] == "ok" and walk["frames_filled"] > 0
    assert {x["bone"] for x in walk["ranges"]} >= {"LeftForeArm", "RightLeg", "Head"}
    for x in walk["ranges"]:
        assert set(x) >= {"bone", "frame_start", "frame_end", "kind", "score",
                          "scene_frame_start", "scene_frame_end"}
    assert walk["bone_lengths"] and "mean_mm" in walk["bone_lengths"][0]
    assert set(walk["timings_s"]) >= {"read_keys", "library", "write_keys", "total"}
    assert os.path.isfile(out / "walk_08_01.blend")
    assert os.path.isfile(out / "12_01_1.blend")
    # Outputs are never written over: a second run refuses, without --overwrite.
    proc2, _ = run_batch(["--input", str(blend), "--output", str(out), "--report",
                          str(tmp_path / "r2.json")], tmp_path)
    assert proc2.returncode == 1
    r2 = json.loads((tmp_path / "r2.json").read_text())
    assert "exists" in r2["takes"][0]["error"]
    proc3, _ = run_batch(["--input", str(blend), "--output", str(out), "--overwrite",
                          "--report", str(tmp_path / "r3.json")], tmp_path)
    assert proc3.returncode == 0, proc3.stdout[-2000:]


def test_batch_writes_bvh_and_never_over_an_input(tmp_path, lib):
    bvh = tmp_path / "in" / "08_01_1.bvh"
    bvh.parent.mkdir()
    shutil.copyfile(require_data("cmu/bvh/08_01_1.bvh"), bvh)
    proc, _ = run_batch(["--input", str(bvh), "--output", str(bvh.parent), "--format", "bvh",
                         "--overwrite", "--report", str(tmp_path / "r.json")], tmp_path)
    assert proc.returncode == 1
    r = json.loads((tmp_path / "r.json").read_text())
    assert "is an input" in r["takes"][0]["error"]
    out = tmp_path / "out"
    proc, _ = run_batch(["--input", str(bvh), "--output", str(out), "--format", "bvh",
                         "--detect", "--report", str(tmp_path / "r.json")], tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    text = (out / "08_01_1.bvh").read_text()
    assert text.startswith("HIERARCHY") and "Frames: 240" in text


def test_batch_bad_arguments_exit_2(tmp_path):
    proc, _ = run_batch(["--output", str(tmp_path)], tmp_path)
    assert proc.returncode == 2 and "error" in proc.stderr
    proc, _ = run_batch(["--input", str(tmp_path / "nothing.bvh"), "--output", str(tmp_path),
                         "--report", str(tmp_path / "r.json")], tmp_path)
    assert proc.returncode == 2 and "no such file" in proc.stderr


def test_batch_reports_a_failed_take_and_goes_on(tmp_path, lib):
    # A .blend without any armature: that input fails, the good one is still written.
    empty = tmp_path / "in" / "empty.blend"
    empty.parent.mkdir()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(empty))
    good = require_data("cmu/bvh/08_01_1.bvh")
    proc, lines = run_batch(["--input", str(empty), good, "--output", str(tmp_path / "out"),
                             "--detect", "--report", str(tmp_path / "r.json")], tmp_path)
    assert proc.returncode == 1
    r = json.loads((tmp_path / "r.json").read_text())
    assert [e["status"] for e in r["takes"]] == ["failed", "ok"]
    assert "no armature" in r["takes"][0]["error"]
    assert os.path.isfile(tmp_path / "out" / "08_01_1.blend")


def test_batch_help(tmp_path):
    proc, _ = run_batch(["--help"], tmp_path)
    assert proc.returncode == 0 and "--input" in proc.stdout


def test_batch_repairs_an_fbx_take(tmp_path, lib):
    # An FBX of the corrupted walk: Blender's exporter bakes and thins the keys (the curves
    # come back sparse, the deleted keys interpolated, the held values no longer exact
    # repeats), but the spikes stay in the motion: detected from positions and repaired.
    from conftest import compat, open_fixture

    open_fixture("walk_08_01", tmp_path)
    fbx = tmp_path / "in" / "walk.fbx"
    fbx.parent.mkdir()
    compat.ensure_addon("io_scene_fbx")
    bpy.ops.export_scene.fbx(filepath=str(fbx), bake_anim=True, add_leaf_bones=False)
    out = tmp_path / "out"
    proc, lines = run_batch(["--input", str(fbx), "--output", str(out), "--detect",
                             "--report", str(tmp_path / "r.json")], tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    r = json.loads((tmp_path / "r.json").read_text())
    take = r["takes"][0]
    assert take["status"] == "ok" and take["frames_filled"] > 0
    spikes = {x["bone"] for x in take["ranges"] if x["kind"] == "spike"}
    assert {"RightForeArm", "LeftUpLeg"} <= spikes, take["ranges"]
    assert abs(take["metres_per_unit"] - 0.0254 / 0.45) < 1e-6
