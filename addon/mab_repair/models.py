"""The models a repair can use: the library's embedded default, the user's fine-tuned models
(kept in the user's extension or config folder, never the add-on's own folder, which may be
read-only and is replaced on update), and any other file.
"""

import os
import zlib

from . import compat

SUFFIX = ".safetensors"
DEFAULT, FILE = "DEFAULT", "FILE"
USER_PREFIX = "USER:"


def user_models_dir(create=True):
    path = os.path.join(compat.user_data_dir(), "models")
    if create:
        os.makedirs(path, exist_ok=True)
    return path


def user_models():
    """[(name, path)] of the fine-tuned models saved so far, by name."""
    d = user_models_dir()
    out = []
    for n in sorted(os.listdir(d)):
        p = os.path.join(d, n)
        if n.endswith(SUFFIX) and os.path.isfile(p):
            out.append((n[: -len(SUFFIX)], p))
    return out


def safe_name(name):
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in name).strip("._")
    return keep or "finetuned"


def user_model_path(name):
    return os.path.join(user_models_dir(), safe_name(name) + SUFFIX)


def _value(identifier):
    # Enum values are stored as integers: a stable one per model keeps a saved choice pointing
    # at the same file when models are added or removed.
    return zlib.crc32(identifier.encode("utf-8")) & 0x3FFFFFFF | 0x40000000


# Blender keeps only pointers to the strings of dynamic enum items: they must stay referenced.
_items_cache = []


def enum_items(self, context):
    from . import native

    items = [(DEFAULT, "Embedded default",
              "The model built into libmab" + ("" if native.default_model_available()
                                               else " (this build has none)"), "PACKAGE", 0)]
    try:
        found = user_models()
    except OSError:
        found = []
    for name, path in found:
        ident = USER_PREFIX + name
        items.append((ident, name, f"Fine-tuned model {path}", "FILE_BLEND", _value(ident)))
    items.append((FILE, "Other file", "A model file chosen below", "FILEBROWSER", 1))
    _items_cache[:] = items
    return items


def chosen_path(settings):
    """The file of the chosen model ('' = the embedded default)."""
    choice = settings.model_choice
    if choice == FILE:
        return settings.model_path
    if choice and choice.startswith(USER_PREFIX):
        return os.path.join(user_models_dir(), choice[len(USER_PREFIX):] + SUFFIX)
    return ""


def choose_user_model(settings, name):
    settings.model_choice = USER_PREFIX + safe_name(name)


def save_atomically(native, handle, path):
    """Write the model beside `path` and move it into place in one step: an interrupted save
    (a crash, a full disk) leaves any earlier model of that name as it was."""
    partial = path + ".partial"
    try:
        native.save_model(handle, partial)
        os.replace(partial, path)
    finally:
        if os.path.exists(partial):
            os.remove(partial)
