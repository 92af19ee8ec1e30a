"""Detection on the fixtures finds the injected ranges: precision and recall >= 0.8 (a range
counts as found when it overlaps the injected one on the same bone).

The source clips are real capture and have a few sharp moments of their own (131_01's right
thumb flips at frames 178 and 192). What the detectors find on the clean source is listed and
left out of the precision: it is in the data, not caused by the injection, and an animator
would be shown it either way.

Detect's ranges are those of `mab repair --detect` on the same take: both are libmab's take
detection (mab_motion::detect::detect_take).
"""

import json
import os
import subprocess

import bpy
import pytest

from conftest import REPO, FIXTURE_NAMES, import_clip, open_fixture, require_data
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


# ---------------------------------------------------------------------------------------------
# Detect in Blender is `mab repair --detect`: the same take, the same ranges.

def _mab_binary():
    """The `mab` binary: $MAB_BIN (scripts/test_blender.sh builds and sets it), else this tree's
    test-release build."""
    path = os.environ.get("MAB_BIN") or os.path.join(REPO, "target", "test-release", "mab")
    if not os.access(path, os.X_OK):
        message = f"the mab binary {path} is not built (cargo build -p mab-cli, or set MAB_BIN)"
        if os.environ.get("MAB_REQUIRE_LIBRARY") == "1":
            pytest.fail(message)
        pytest.skip(message)
    return path


def _bumped_bvh(src, dst, bumps):
    """A copy of a BVH file with `value` added to one channel of one joint over some frames:
    bumps [(joint, channel, frames, value)], degrees for rotations, file units for positions."""
    with open(src) as f:
        lines = f.read().split("\n")
    columns, at, joint = {}, 0, None
    for i, line in enumerate(lines):
        words = line.split()
        if words[:1] in (["ROOT"], ["JOINT"]):
            joint = words[1]
        elif words[:1] == ["CHANNELS"]:
            for k, name in enumerate(words[2:]):
                columns[(joint, name)] = at + k
            at += int(words[1])
        elif words[:2] == ["Frame", "Time:"]:
            first = i + 1
            break
    for joint, channel, frames, value in bumps:
        c = columns[(joint, channel)]
        for f in frames:
            row = lines[first + f].split()
            row[c] = f"{float(row[c]) + value:.6f}"
            lines[first + f] = " ".join(row)
    with open(dst, "w") as f:
        f.write("\n".join(lines))


def _command_line_ranges(bvh, tmp_path):
    out, report = os.path.join(tmp_path, "cli.bvh"), os.path.join(tmp_path, "cli.json")
    run = subprocess.run([_mab_binary(), "repair", bvh, "--detect", "-o", out, "--report", report],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    with open(report) as f:
        return {(r["bone"], r["frame_start"], r["frame_end"], r["kind"])
                for r in json.load(f)["ranges"]}


@pytest.mark.parametrize("clip, bumps", [
    # As captured: the right thumb flips a few times (3ds Max naming).
    ("131_01", []),
    # A clean walk (MotionBuilder naming) with an arm swung and a shin jerked for a frame or
    # two and the hips jumping up for two frames. (The upper arm's X axis runs along the bone:
    # a jump in LeftArm's Xrotation twists it, the elbow stays, and the range falls on
    # LeftForeArm, whose rotation is what moves the wrist; Zrotation swings the elbow.)
    ("08_01_1", [("LeftArm", "Zrotation", (100, 101), 25.0),
                 ("RightLeg", "Zrotation", (150,), 30.0),
                 ("Hips", "Yposition", (200, 201), 1.5)]),
])
def test_detect_finds_what_the_command_line_finds(clip, bumps, tmp_path, lib):
    bvh = os.path.join(str(tmp_path), f"{clip}.bvh")
    _bumped_bvh(require_data(f"cmu/bvh/{clip}.bvh"), bvh, bumps)
    cli = _command_line_ranges(bvh, str(tmp_path))
    assert cli, "the take has ranges to find"
    obj = import_clip(bvh)
    found = core.detect(bpy.context.scene, obj, report=lambda lvl, msg: None)
    addon = {(r["bone"], r["frame_start"], r["frame_end"], r["kind"]) for r in found}
    assert addon == cli
    bumped = {joint for joint, *_ in bumps}
    assert bumped <= {bone for bone, *_ in cli}
