#!/usr/bin/env bash
# Blender 3.4 in a real window under Xvfb (the bpy wheels cannot open one): checks that a repair
# is one undo step that undo reverts and redo restores, takes a screenshot of the panel on
# the repaired take, then runs a fine-tune from the button (modal: Blender's main loop keeps
# turning) and cancels it with Esc (nothing saved). The screenshot goes to
# target/addon/screenshot_panel.png, or $MAB_SCREENSHOT.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../../../.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cp "$root/blend_fixtures/walk_08_01.blend" "$work/"
shot="${MAB_SCREENSHOT:-$root/target/addon/screenshot_panel.png}"
mkdir -p "$(dirname "$shot")"
if ! command -v xvfb-run >/dev/null 2>&1; then
    echo "window/run.sh: xvfb-run missing (apt-get install xvfb xauth)" >&2
    exit 1
fi
# Blender draws with OpenGL; under Xvfb that is Mesa's software renderer.
export LIBGL_ALWAYS_SOFTWARE=1
BLENDER_USER_RESOURCES="$work/user" timeout 300 xvfb-run -a -s "-screen 0 1600x1000x24" \
    blender --factory-startup --enable-event-simulate --python-exit-code 1 \
    "$work/walk_08_01.blend" --python "$here/window_check.py" -- \
    --result "$work/result.json" --screenshot "$shot" >"$work/log.txt" 2>&1 || true
if [ ! -s "$work/result.json" ]; then
    echo "window/run.sh: Blender wrote no result; its log:" >&2
    tail -n 40 "$work/log.txt" >&2
    exit 1
fi
python3 - "$work/result.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
checks = [
    ("repair finished", r.get("repair") == ["FINISHED"]),
    ("repair changed the keys", r.get("changed_by_repair") is True),
    ("undo restored every key", r.get("restored_by_undo") is True),
    ("undo kept the marked ranges", r.get("ranges_after_undo", 0) > 0),
    ("redo brought the repair back", r.get("repaired_after_redo") is True),
    ("screenshot written", r.get("screenshot_bytes", 0) > 10000),
    ("fine-tune runs modally", r.get("finetune_invoke") == ["RUNNING_MODAL"]),
    ("UI kept running during the fine-tune", r.get("finetune_ticks", 0) >= 3),
    ("Esc cancelled the fine-tune", r.get("finetune_state") == "cancelled"),
    ("a cancelled fine-tune saved nothing", r.get("finetune_saved") is False),
]
failed = 0
for name, ok in checks:
    print(("ok   " if ok else "FAIL ") + name)
    failed += not ok
for k in ("finetune_ticks", "finetune_esc", "finetune_message", "curves_differing_after_undo", "curves_differing_repaired", "action_after_undo", "actions_after_undo"):
    if k in r:
        print(f"     {k}: {r[k]}")
if r.get("error"):
    print("error:", r["error"])
print(f"{len(checks) - failed} passed, {failed} failed")
sys.exit(1 if failed else 0)
PY
