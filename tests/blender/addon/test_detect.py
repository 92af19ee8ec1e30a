"""Detection on the fixtures finds the injected ranges: precision and recall >= 0.8 (a range
counts as found when it overlaps the injected one on the same bone).

The source clips are real capture and have a few sharp moments of their own (131_01's right
thumb flips at frames 178 and 192). What the detectors find on the clean source is listed and
left out of the precision: it is in the data, not caused by the injection, and an animator
would be shown it either way.
"""

import bpy
import pytest

from conftest import FIXTURE_NAMES, import_clip, open_fixture, require_data
from mab_repair import compat, core


def _overlap(a, b):
    return a["bone"] == b["bone"] and a["frame_start"] <= b["frame_end"] and b["frame_start"] <= a["frame_end"]


@pytest.mark.parametrize("name", FIXTURE_NAMES)
def test_detection_precision_and_recall(name, tmp_path, lib):
    obj, record = open_fixture(name, tmp_path)
    corrupted = obj.animation_data.action
    compat.assign_action(obj, bpy.data.actions[record["truth_action"]])
    in_source = core.detect(bpy.context.scene, obj, report=lambda lvl, msg: None)
    compat.assign_action(obj, corrupted)
    obj.mab.ranges.clear()
    found = core.detect(bpy.context.scene, obj, report=lambda lvl, msg: None)
    injected = record["ranges"]
    assert len(in_source) <= 4, in_source
    found_new = [f for f in found if not any(_overlap(f, s) for s in in_source)]
    hits = [f for f in found_new if any(_overlap(f, t) for t in injected)]
    recalled = [t for t in injected if any(_overlap(f, t) for f in found)]
    precision = len(hits) / max(len(found_new), 1)
    recall = len(recalled) / len(injected)
    missed = [(t["bone"], t["kind"]) for t in injected if t not in recalled]
    extra = [(f["bone"], f["kind"], f["frame_start"]) for f in found_new if f not in hits]
    source = [(f["bone"], f["kind"], f["frame_start"]) for f in in_source]
    print(f"{name}: precision {precision:.2f}, recall {recall:.2f}; missed {missed}; "
          f"extra {extra}; in the source {source}")
    assert precision >= 0.8 and recall >= 0.8
    # The proposals are stored on the object for review.
    assert len(obj.mab.ranges) == len(found)


def test_clean_take_gives_few_false_alarms(lib):
    obj = import_clip(require_data("cmu/bvh/08_01_1.bvh"))
    found = core.detect(bpy.context.scene, obj, report=lambda lvl, msg: None)
    assert len(found) <= 4, found
