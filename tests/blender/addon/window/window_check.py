"""Runs inside Blender with a window (see run.sh): undo/redo of a repair, and a screenshot."""

import json
import os
import sys
import traceback

import bpy

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(HERE))))
sys.path.insert(0, os.path.join(REPO, "addon"))

import numpy as np  # noqa: E402

import mab_repair  # noqa: E402
from mab_repair import compat, core  # noqa: E402

args = sys.argv[sys.argv.index("--") + 1:]
RESULT = args[args.index("--result") + 1]
SHOT = args[args.index("--screenshot") + 1]
NAME = "walk_08_01"
result = {}


def snapshot():
    obj = bpy.data.objects[NAME]
    out = {}
    for fc in compat.fcurves(obj, obj.animation_data.action):
        co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[(fc.data_path, fc.array_index)] = co.tobytes()
    return out


def view3d():
    win = bpy.context.window_manager.windows[0]
    area = max((a for a in win.screen.areas if a.type == "VIEW_3D"),
               key=lambda a: a.width * a.height)
    region = next(r for r in area.regions if r.type == "WINDOW")
    return win, area, region


def finish(error=None):
    if error:
        result["error"] = error
    with open(RESULT, "w") as f:
        json.dump(result, f, indent=1)
    bpy.ops.wm.quit_blender()


def step_repair():
    try:
        mab_repair.register()
        win, area, region = view3d()
        obj = bpy.data.objects[NAME]
        truth = json.loads(bpy.data.texts["mab_truth.json"].as_string())
        with bpy.context.temp_override(window=win, area=area, region=region):
            bpy.context.view_layer.objects.active = obj
            obj.select_set(True)
            for r in truth["ranges"]:
                core.add_range(obj, r["bone"], r["scene_frame_start"], r["scene_frame_end"])
            bpy.ops.ed.undo_push(message="Mark ranges")
            before = snapshot()
            result["repair"] = sorted(bpy.ops.mab.repair())
            repaired = snapshot()
            result["changed_by_repair"] = repaired != before
            bpy.ops.ed.undo()
        with bpy.context.temp_override(window=win, area=area, region=region):
            result["restored_by_undo"] = snapshot() == before
            result["ranges_after_undo"] = len(bpy.data.objects[NAME].mab.ranges)
            bpy.ops.ed.redo()
        result["repaired_after_redo"] = snapshot() == repaired
        # The animator's view: sidebar open, the repaired bone's range in the preview.
        area.spaces[0].show_region_ui = True
        scene = bpy.context.scene
        scene.frame_set(60)
        return None
    except Exception:
        finish(traceback.format_exc())
        return None


def step_tab(n=[0]):
    """Ctrl+Tab over the sidebar steps through its tabs (3.4 has no Python access to the
    active tab); MAB is the last one."""
    try:
        win, area, _ = view3d()
        ui = next(r for r in area.regions if r.type == "UI")
        x, y = ui.x + ui.width // 2, ui.y + ui.height // 2
        win.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
        win.event_simulate(type="TAB", value="PRESS", x=x, y=y, ctrl=True)
        win.event_simulate(type="TAB", value="RELEASE", x=x, y=y, ctrl=True)
        n[0] += 1
        return 0.3 if n[0] < int(os.environ.get("MAB_TAB_PRESSES", "3")) else None
    except Exception:
        finish(traceback.format_exc())
        return None


def step_shot():
    try:
        win, area, region = view3d()
        with bpy.context.temp_override(window=win, area=area, region=region):
            bpy.ops.screen.screenshot(filepath=SHOT)
        result["screenshot"] = SHOT
        result["screenshot_bytes"] = os.path.getsize(SHOT) if os.path.exists(SHOT) else 0
        finish()
    except Exception:
        finish(traceback.format_exc())
    return None


bpy.app.timers.register(step_repair, first_interval=1.0)
bpy.app.timers.register(step_tab, first_interval=3.0)
bpy.app.timers.register(step_shot, first_interval=5.0)
