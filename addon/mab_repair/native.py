"""The one module that loads libmab (ctypes) and wraps its calls.

It is loaded once per Blender session and never reloaded: a reloaded ctypes module would keep
the old library mapped anyway, so a new `.so` needs a restart (BLENDER_NOTES.md).

Where the library is looked for, in order:
  1. the path in the MAB_LIBRARY environment variable;
  2. the add-on's own `lib/` folder (what the build script puts in the zips);
  3. `target/release/` of the source tree the add-on sits in (tests run from the tree).
"""

import ctypes
import os
import sys

LIBRARY_NAMES = {"linux": "libmab.so", "darwin": "libmab.dylib", "win32": "mab.dll"}
# The ABI version this module was written against (cbindings/mab.h).
EXPECTED_ABI_VERSION = 1

_state = {"lib": None, "error": None, "path": None, "tried": None}


class LibraryError(Exception):
    """libmab could not be loaded or used; the message says what was tried."""


class MabError(Exception):
    """A libmab call returned a failure status."""

    def __init__(self, status, name, message):
        super().__init__(message)
        self.status = status
        self.name = name


def _library_file():
    for prefix, name in LIBRARY_NAMES.items():
        if sys.platform.startswith(prefix):
            return name
    return "libmab.so"


def candidate_paths():
    """Every path the loader tries, in order, with where each comes from."""
    here = os.path.dirname(os.path.abspath(__file__))
    name = _library_file()
    out = []
    env = os.environ.get("MAB_LIBRARY")
    if env:
        out.append((env, "MAB_LIBRARY"))
    out.append((os.path.join(here, "lib", name), "add-on lib/"))
    # addon/mab_repair -> the repository root two levels up.
    root = os.path.dirname(os.path.dirname(here))
    out.append((os.path.join(root, "target", "release", name), "source tree"))
    return out


def _load():
    tried = []
    for path, origin in candidate_paths():
        if not os.path.isfile(path):
            tried.append(f"{path} ({origin}: not found)")
            continue
        try:
            lib = ctypes.CDLL(path)
        except OSError as exc:
            tried.append(f"{path} ({origin}: {exc})")
            continue
        try:
            abi = lib.mab_abi_version
        except AttributeError:
            tried.append(f"{path} ({origin}: no mab_abi_version, not libmab)")
            continue
        abi.restype = ctypes.c_uint32
        abi.argtypes = []
        version = int(abi())
        if version != EXPECTED_ABI_VERSION:
            tried.append(
                f"{path} ({origin}: ABI version {version}, this add-on needs {EXPECTED_ABI_VERSION})"
            )
            continue
        _bind(lib)
        return lib, path, tried
    raise LibraryError(
        "libmab could not be loaded; tried:\n  " + "\n  ".join(tried)
        + "\nBuild it with scripts/build_addon.sh or set MAB_LIBRARY to its path."
    )


def library():
    """The loaded library; raises LibraryError naming every path tried."""
    if _state["lib"] is not None:
        return _state["lib"]
    if _state["error"] is not None:
        raise LibraryError(_state["error"])
    try:
        lib, path, tried = _load()
    except LibraryError as exc:
        _state["error"] = str(exc)
        raise
    _state.update(lib=lib, path=path, tried=tried)
    return lib


def available():
    try:
        library()
        return True
    except LibraryError:
        return False


def load_error():
    """Why the library is not loaded ('' when it is)."""
    try:
        library()
        return ""
    except LibraryError as exc:
        return str(exc)


def library_path():
    return _state["path"]


def _bind(lib):
    """Declare argument and result types of every call the add-on uses."""
    del lib


def default_model_available():
    return False
