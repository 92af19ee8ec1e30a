"""An armature's rest skeleton and unit/rate detection (the kinematics is libmab's).

Blender's pose is, for a bone j with parent p,
    pose_j = pose_p @ rest_p^-1 @ rest_j @ basis_j,  basis_j = T(location_j) @ R(rotation_j)
with rest_j the bone's `matrix_local` in armature space. The skeleton handed to the library
(core.abi_skeleton) is that chain split per bone: a rest offset and a rest orientation
(`matrix_local`'s rotation); the local rotation is the pose rotation.
"""

import numpy as np

from . import rotations

# CMU's length unit (ASF `units length 0.45`; cgspeed's BVH files keep it): metres per unit.
CMU_METRES_PER_UNIT = 0.0254 / 0.45
# A standing adult, for takes whose units cannot be told otherwise.
TYPICAL_HEIGHT_M = 1.7
PLAUSIBLE_HEIGHT_M = (1.0, 2.3)


class Skeleton:
    """Rest data of an armature in armature space (Blender units, z up)."""

    def __init__(self, obj, names, parents):
        bones = obj.data.bones
        self.names = list(names)
        self.parents = list(parents)
        self.rest = np.stack([np.array(bones[n].matrix_local, dtype=np.float64) for n in names])
        # The root's rest orientation: its location channels are taken in it.
        self.root_orientation = rotations.from_matrix(self.rest[0, :3, :3])
        self.heads = self.rest[:, :3, 3].copy()
        self.tails = np.stack([np.array(bones[n].tail_local, dtype=np.float64) for n in names])

    def made_up_tail(self, j):
        """True for a bone whose tail Blender's BVH importer invented: a zero-length joint gets
        its tail 0.1 units up the file's y axis (z here), which is no measured point."""
        d = self.tails[j] - self.heads[j]
        n = np.linalg.norm(d)
        return abs(n - 0.1) < 1e-4 and np.max(np.abs(d)) > 0.1 - 1e-4

    def children(self, j):
        return [k for k, p in enumerate(self.parents) if p == j]

    def descendants(self, j):
        out = []
        stack = self.children(j)
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(self.children(k))
        return out

    def height_units(self):
        """Standing height of the rest pose along armature z, in Blender units."""
        pts = np.concatenate((self.heads, self.tails))
        return float(pts[:, 2].max() - pts[:, 2].min())


def scene_metres_per_unit(scene, obj):
    scale = float(scene.unit_settings.scale_length) if scene.unit_settings.system != "NONE" else 1.0
    obj_scale = float(np.mean(np.abs(np.array(obj.matrix_world.to_scale()))))
    return scale * obj_scale


def detect_metres_per_unit(scene, obj, skel, cmu_like):
    """(metres per armature unit, how it was found).

    The scene's unit scale when it makes the rest skeleton a plausible human height; otherwise
    CMU's unit for a CMU-named rig (cgspeed BVH keeps ASF units, about 24 units tall);
    otherwise the scale that makes the skeleton a typical standing height.
    """
    height = skel.height_units()
    if height <= 0:
        return scene_metres_per_unit(scene, obj), "scene unit scale (skeleton has no height)"
    via_scene = scene_metres_per_unit(scene, obj)
    if PLAUSIBLE_HEIGHT_M[0] <= height * via_scene <= PLAUSIBLE_HEIGHT_M[1]:
        return via_scene, "scene unit scale"
    obj_scale = float(np.mean(np.abs(np.array(obj.matrix_world.to_scale()))))
    cmu = CMU_METRES_PER_UNIT * obj_scale
    if cmu_like and PLAUSIBLE_HEIGHT_M[0] <= height * cmu <= PLAUSIBLE_HEIGHT_M[1]:
        return cmu, "CMU units (0.0254/0.45 m)"
    return TYPICAL_HEIGHT_M / height, f"skeleton height taken as {TYPICAL_HEIGHT_M} m"


def detect_fps(scene, obj):
    """(capture rate, how it was found): the rate recorded at import, else the scene's."""
    stored = obj.get("mab_source_fps") if hasattr(obj, "get") else None
    if stored:
        return float(stored), "recorded at import"
    return float(scene.render.fps) / float(scene.render.fps_base), "scene frame rate"
