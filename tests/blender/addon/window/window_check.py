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
from mab_repair import compat, core, finetune  # noqa: E402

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


def step(fn):
    """A timer step: fn's result (None: run once), or on an exception the check ends with
    its traceback."""

    def run():
        try:
            return fn()
        except Exception:
            finish(traceback.format_exc())
            return None

    return run


@step
def step_repair():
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
        # As the button does: a call from Python pushes an undo step only when asked to.
        result["repair"] = sorted(bpy.ops.mab.repair("EXEC_DEFAULT", True))
        repaired = snapshot()
        result["changed_by_repair"] = repaired != before
        bpy.ops.ed.undo()
    with bpy.context.temp_override(window=win, area=area, region=region):
        undone = snapshot()
        result["restored_by_undo"] = undone == before
        result["curves_differing_after_undo"] = sum(undone.get(k) != v for k, v in before.items())
        result["curves_differing_repaired"] = sum(repaired.get(k) != v for k, v in before.items())
        result["action_after_undo"] = bpy.data.objects[NAME].animation_data.action.name
        result["actions_after_undo"] = sorted(a.name for a in bpy.data.actions)
        result["ranges_after_undo"] = len(bpy.data.objects[NAME].mab.ranges)
        bpy.ops.ed.redo()
    result["repaired_after_redo"] = snapshot() == repaired
    # The animator's view: sidebar open, the repaired bone's range in the preview.
    area.spaces[0].show_region_ui = True
    s = bpy.data.objects[NAME].mab
    if len(s.report):
        s.active_report = max(range(len(s.report)), key=lambda i: s.report[i].max_mm)
    scene = bpy.context.scene
    scene.frame_set(60)
    return None


@step
def step_widen():
    """Drag the sidebar's edge to the left, as one would to read its lists."""
    win, area, _ = view3d()
    ui = next(r for r in area.regions if r.type == "UI")
    x, y = ui.x + int(os.environ.get("MAB_EDGE_OFFSET", "0")), ui.y + ui.height // 3
    win.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
    win.event_simulate(type="LEFTMOUSE", value="PRESS", x=x, y=y)
    for dx in range(10, 181, 10):
        win.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x - dx, y=y)
    win.event_simulate(type="LEFTMOUSE", value="RELEASE", x=x - 180, y=y)
    return None


@step
def step_tab():
    """Open the MAB tab of the sidebar by clicking it (3.4 has no Python access to the active
    tab): the tabs run down the sidebar's right edge, MAB after Item, Tool and View."""
    win, area, region = view3d()
    with bpy.context.temp_override(window=win, area=area, region=region):
        bpy.ops.view3d.view_selected()
    ui = next(r for r in area.regions if r.type == "UI")
    result["sidebar"] = [ui.x, ui.y, ui.width, ui.height]
    x = ui.x + ui.width - 11
    y = ui.y + ui.height - int(os.environ.get("MAB_TAB_OFFSET", "160"))
    win.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
    win.event_simulate(type="LEFTMOUSE", value="PRESS", x=x, y=y)
    win.event_simulate(type="LEFTMOUSE", value="RELEASE", x=x, y=y)
    return None


@step
def step_shot():
    win, area, region = view3d()
    with bpy.context.temp_override(window=win, area=area, region=region):
        bpy.ops.screen.screenshot(filepath=SHOT)
    result["screenshot"] = SHOT
    result["screenshot_bytes"] = os.path.getsize(SHOT) if os.path.exists(SHOT) else 0
    bpy.app.timers.register(step_finetune_start, first_interval=0.5)
    return None


TINY = os.path.join(REPO, "blend_fixtures", "tiny_cmu31.safetensors")


@step
def step_finetune_start():
    """The Fine-tune button as the animator presses it: a long run, modal, in the window."""
    win, area, region = view3d()
    # The CMU ASF take (every CMU joint on the rig): appended beside the walk.
    path = os.path.join(REPO, "blend_fixtures", "acclaim_16_11.blend")
    with bpy.data.libraries.load(path, link=False) as (src, dst):
        dst.objects = ["acclaim_16_11"]
    obj = dst.objects[0]
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    s = obj.mab
    s.model_choice = "FILE"
    s.model_path = TINY
    s.finetune_epochs = 50000
    s.finetune_max_steps = 0
    s.finetune_batch = 4
    s.finetune_name = "window-test"
    result["finetune_ticks"] = 0
    with bpy.context.temp_override(window=win, area=area, region=region):
        result["finetune_invoke"] = sorted(bpy.ops.mab.finetune("INVOKE_DEFAULT"))
    bpy.app.timers.register(step_finetune_tick, first_interval=0.05)
    return None


@step
def step_finetune_tick():
    """Counts turns of Blender's main loop while the trainer runs (a frozen UI would count
    none), then presses Esc as the user would, and checks that nothing was saved."""
    job = finetune.current["job"]
    if job is None:
        finish("the Fine-tune button started no job")
        return None
    if job.running:
        result["finetune_ticks"] += 1
        if result["finetune_ticks"] >= 5 and not result.get("finetune_esc"):
            win, area, _ = view3d()
            x, y = area.x + area.width // 2, area.y + area.height // 2
            win.event_simulate(type="ESC", value="PRESS", x=x, y=y)
            win.event_simulate(type="ESC", value="RELEASE", x=x, y=y)
            result["finetune_esc"] = job.steps_done
        if result["finetune_ticks"] > 1200:
            job.cancel()
        return 0.05
    result["finetune_state"] = job.state
    result["finetune_message"] = job.message
    result["finetune_saved"] = os.path.exists(job.out_path)
    finish()
    return None


bpy.app.timers.register(step_repair, first_interval=1.0)
bpy.app.timers.register(step_widen, first_interval=2.5)
bpy.app.timers.register(step_tab, first_interval=4.0)
bpy.app.timers.register(step_shot, first_interval=6.0)
