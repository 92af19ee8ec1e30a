"""pytest inside a Blender binary (Debian's 3.4 runs on the system Python, with python3-pytest):

    blender -b --factory-startup --python-exit-code 1 --python run_pytest.py -- [pytest args]
"""

import sys

import pytest

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
sys.exit(pytest.main(args))
