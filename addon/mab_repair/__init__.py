"""mab: repair occluded motion capture on armatures (marks ranges, fills them through libmab,
writes the keys back, reports bone-length drift).

One source tree for both packagings: a 4.2+ extension (blender_manifest.toml, which Blender
reads instead of bl_info) and a legacy add-on on 3.x (bl_info below).
"""

bl_info = {
    "name": "MAB Mocap Repair",
    "author": "mab developers",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "3D View and Graph Editor > Sidebar > MAB",
    "description": "Mark occluded mocap ranges, fill them with libmab, report bone lengths",
    "category": "Animation",
}

# No importlib.reload of the submodules on "Reload Scripts": native.py holds the one loaded
# libmab and must stay as it is.
from . import ops, properties, ui

_modules = (properties, ops, ui)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
