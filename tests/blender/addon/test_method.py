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


def test_the_menu_and_the_batch_offer_the_librarys_methods(tmp_path, lib):
    listed = [m["name"] for m in native.methods()]
    assert {"mab", "blend", "pca", "spline", "linear"} <= set(listed), listed
    items = MAB_PG_settings.bl_rna.properties["method"].enum_items
    assert [i.identifier for i in items] == ["default", *listed]
    # A scene saved by an add-on with the four-item menu keeps its choice.
    numbers = {i.identifier: i.value for i in items}
    assert [numbers[n] for n in ("default", "mab", "spline", "linear")] == [0, 1, 2, 3]
    assert len(set(numbers.values())) == len(numbers)
    for m in listed:
        args = batch.parse_args(["--input", "x", "--output", "y", "--report", "z",
                                 "--method", m])
        assert args.method == m
    # The classical methods the old menu lacked repair a real take.
    for method in ("blend", "pca"):
        (tmp_path / method).mkdir()
        obj, record = open_fixture("walk_08_01", tmp_path / method)
        mark_truth_ranges(obj, record)
        obj.mab.method = method
        res = core.repair(bpy.context.scene, obj, keep_original=False,
                          report=lambda lvl, msg: None)
        assert res.method == method and res.frames_filled > 0, res
