"""pytest inside Blender, for both kinds:

    blender -b --factory-startup --python-exit-code 1 --python run_pytest.py -- [pytest args]
    .venv-bpy42/bin/python run_pytest.py [pytest args]

Debian's Blender 3.4 runs on the system Python (pytest from python3-pytest). Under the bpy
wheels the interpreter's teardown is skipped once pytest has reported: bpy 4.2 can crash there
(status 139) after the tests opened files and reset the scene, which would turn a passing run
into a failing one. The exit status is pytest's own either way.
"""

import os
import sys

import pytest

if "--" in sys.argv:
    args = sys.argv[sys.argv.index("--") + 1:]
else:
    args = sys.argv[1:]
code = int(pytest.main(args))
# The exit of the add-on's batch.py, which skips the bpy wheel's teardown likewise.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..",
                                "addon"))
from mab_repair.batch import _exit  # noqa: E402

_exit(code)
