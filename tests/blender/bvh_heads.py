"""Import a BVH with Blender's own importer and write every pose bone's head, in world space,
for every frame, as JSON.

    python bvh_heads.py IN.bvh OUT.json [IN2.bvh OUT2.json ...]   (a Python with `bpy`)

Each file is imported into a fresh factory-settings scene. The output is {"blender": version, "bones": [names], "frames": F, "frame_start": S,
"heads": [F][bones][3]} in the file's own units and axes: the import keeps Y up
(axis_forward='Y', axis_up='Z' is the identity axis conversion; Blender's default would turn
the file to Z up) and global_scale=1. Exit status 0 on success, 1 with a one-line reason on
stderr otherwise (bpy scripts must not end in a traceback that still exits 0).
"""

import json
import os
import sys
import tempfile


def heads(src):
    # Keep the import from writing into the user's ~/.config/blender.
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="mab-bpy-"))
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.import_anim.bvh(
        filepath=src,
        target="ARMATURE",
        global_scale=1.0,
        frame_start=1,
        use_fps_scale=False,
        update_scene_fps=False,
        update_scene_duration=True,
        rotate_mode="NATIVE",
        axis_forward="Y",
        axis_up="Z",
    )
    if "FINISHED" not in result:
        raise RuntimeError(f"Blender's BVH importer did not finish: {result}")
    arms = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    if len(arms) != 1:
        raise RuntimeError(f"expected one armature after import, found {len(arms)}")
    arm = arms[0]
    scene = bpy.context.scene
    start, end = scene.frame_start, scene.frame_end
    bones = list(arm.pose.bones)
    out = []
    for f in range(start, end + 1):
        scene.frame_set(f)
        world = arm.matrix_world
        out.append([list(world @ b.head) for b in bones])
    return {
        "blender": bpy.app.version_string,
        "bones": [b.name for b in bones],
        "frames": end - start + 1,
        "frame_start": start,
        "heads": out,
    }


def main(argv):
    if not argv or len(argv) % 2:
        print("usage: bvh_heads.py IN.bvh OUT.json [IN2.bvh OUT2.json ...]", file=sys.stderr)
        return 2
    for src, dst in zip(argv[::2], argv[1::2]):
        try:
            data = heads(src)
        except Exception as e:  # noqa: BLE001 - one line for the caller, whatever went wrong
            print(f"bvh_heads.py: {src}: {type(e).__name__}: {e}", file=sys.stderr)
            return 1
        with open(dst, "w") as f:
            json.dump(data, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
