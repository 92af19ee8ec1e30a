"""The ctypes structs of native.py match cbindings/mab.h field for field (names, types, order):
a field added to the header but not here would let the library write past the end of a
Python-owned struct. Needs no library, only the committed header."""

import os
import re

import ctypes
import pytest

from conftest import REPO
from mab_repair import native

HEADER = os.path.join(REPO, "cbindings", "mab.h")
C_TYPES = {
    "uint8_t": ctypes.c_uint8, "uint32_t": ctypes.c_uint32, "uint64_t": ctypes.c_uint64,
    "int32_t": ctypes.c_int32, "size_t": ctypes.c_size_t, "double": ctypes.c_double,
    "const char *": ctypes.c_char_p,
}
STRUCTS = {
    "mab_detect_options": native.DetectOptionsC,
    "mab_range": native.Range,
    "mab_fill_options": native.FillOptions,
    "mab_model_info": native.ModelInfo,
    "mab_motion_info": native.MotionInfo,
    "mab_repair_options": native.RepairOptions,
    "mab_repair_counts": native.RepairCounts,
    "mab_bone_report": native.BoneReport,
    "mab_train_options": native.TrainOptions,
    "mab_layout_names": native.LayoutNames,
    "mab_trainer_info": native.TrainerInfo,
}


def header_structs():
    text = open(HEADER).read()
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    out = {}
    for body, name in re.findall(r"typedef struct \{(.*?)\}\s*(\w+);", text, flags=re.S):
        fields = []
        for line in body.split(";"):
            line = " ".join(line.split())
            if not line:
                continue
            m = re.match(r"(.*?)(\w+)$", line)
            fields.append((m.group(2), m.group(1).strip()))
        out[name] = fields
    return out


@pytest.mark.parametrize("name", sorted(STRUCTS))
def test_ctypes_struct_matches_header(name):
    if not os.path.isfile(HEADER):
        pytest.fail(f"{HEADER} is missing")
    fields = header_structs()[name]
    ours = STRUCTS[name]._fields_
    assert [f for f, _ in ours] == [f for f, _ in fields], name
    for (f, ctype), (_, ctext) in zip(ours, fields):
        expected = C_TYPES.get(ctext) or STRUCTS.get(ctext)
        assert expected is ctype, (name, f, ctext)


def test_abi_version_matches_header():
    text = open(HEADER).read()
    m = re.search(r"#define MAB_ABI_VERSION (\d+)", text)
    assert m, "no MAB_ABI_VERSION in the header"
    if int(m.group(1)) != native.EXPECTED_ABI_VERSION:
        pytest.fail(f"cbindings/mab.h is ABI {m.group(1)}, native.py expects "
                    f"{native.EXPECTED_ABI_VERSION}")
    # Every call the add-on binds is declared in the header, with the name it binds.
    for name in native._SIGNATURES:
        assert re.search(rf"\b{name}\(", text), name
