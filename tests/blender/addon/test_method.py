"""Method 'Default' is MAB when the library embeds a trained model and Spline, with a message
saying why, until then: these tests pass either way, checking whichever holds."""

import json

import bpy

from conftest import mark_truth_ranges, open_fixture
from mab_repair import batch, core, native
from mab_repair.properties import MAB_PG_settings, resolve_method


def test_default_method_follows_the_library(tmp_path, lib):
    has_default = native.default_model_available()
    expected = "mab" if has_default else "spline"
    assert resolve_method("default") == expected
    assert MAB_PG_settings.bl_rna.properties["method"].default == "default"
    assert batch.parse_args(["--input", "x", "--output", "y", "--report", "z"]).method == "default"
    obj, record = open_fixture("walk_08_01", tmp_path)
    mark_truth_ranges(obj, record)
    assert obj.mab.method == "default"
    messages = []
    res = core.repair(bpy.context.scene, obj, keep_original=False,
                      report=lambda lvl, msg: messages.append(msg))
    assert res.method == expected and res.frames_filled > 0
    fell_back = any("no trained default model" in m for m in messages)
    assert fell_back == (not has_default)


def test_batch_default_method_says_what_it_used(tmp_path, lib):
    from test_batch import _fixture_with_ranges, run_batch

    src = _fixture_with_ranges(tmp_path)
    report = tmp_path / "report.json"
    proc, lines = run_batch(["--input", str(src), "--output", str(tmp_path / "out"),
                             "--report", str(report)], tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r = json.loads(report.read_text())
    expected = "mab" if native.default_model_available() else "spline"
    assert r["method"] == "default" and r["method_used"] == expected
    assert [t["method"] for t in r["takes"]] == [expected]
    assert ("no trained default model" in proc.stdout) == (expected == "spline")
