#!/usr/bin/env bash
# Builds the Blender add-on for distribution:
#   1. compiles libmab (cargo build --release -p mab-ffi; MAB_CARGO_PROFILE picks another
#      profile) and places it, without debug info, in addon/mab_repair/lib/;
#   2. writes two zips of the same tree to target/addon/ (or $1):
#      mab_repair-<version>-extension.zip  Blender 4.2+ (Get Extensions > Install from Disk):
#                                          files at the zip's root, read via blender_manifest.toml
#      mab_repair-<version>-legacy.zip     Blender 3.x (Preferences > Add-ons > Install):
#                                          one top-level folder mab_repair/, read via bl_info
# The library links against this machine's glibc (Debian 12: 2.36); it loads on that glibc or
# newer. Build on the oldest system you support.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${1:-$root/target/addon}"
cd "$root"

profile="${MAB_CARGO_PROFILE:-release}"
cargo build --profile "$profile" -p mab-ffi
mkdir -p addon/mab_repair/lib
cp "target/$profile/libmab.so" addon/mab_repair/lib/libmab.so
# The release profile keeps debug info for profiling; the shipped copy goes without it.
if command -v strip >/dev/null 2>&1; then
    strip --strip-debug addon/mab_repair/lib/libmab.so
fi
mkdir -p "$out"

python3 - "$root/addon/mab_repair" "$out" <<'PY'
import os
import re
import sys
import zipfile

src, out = sys.argv[1], sys.argv[2]
with open(os.path.join(src, "blender_manifest.toml")) as f:
    version = re.search(r'^version\s*=\s*"([^"]+)"', f.read(), re.M).group(1)
with open(os.path.join(src, "__init__.py")) as f:
    legacy = re.search(r'"version":\s*\((\d+),\s*(\d+),\s*(\d+)\)', f.read())
if ".".join(legacy.groups()) != version:
    sys.exit(f"build_addon.sh: bl_info version {legacy.groups()} != manifest {version}")

files = []
for dirpath, dirnames, filenames in os.walk(src):
    # doc/ holds the README's screenshot: not part of the installed add-on.
    dirnames[:] = sorted(d for d in dirnames if d not in ("__pycache__", "doc"))
    for name in sorted(filenames):
        if name.endswith(".pyc") or name in (".gitignore", "README.md"):
            continue
        path = os.path.join(dirpath, name)
        files.append((path, os.path.relpath(path, src)))
if not any(rel == os.path.join("lib", "libmab.so") for _, rel in files):
    sys.exit("build_addon.sh: lib/libmab.so is missing")

for kind, prefix in (("extension", ""), ("legacy", "mab_repair/")):
    zpath = os.path.join(out, f"mab_repair-{version}-{kind}.zip")
    with zipfile.ZipFile(zpath, "w", zipfile.ZIP_DEFLATED) as z:
        for path, rel in files:
            z.write(path, prefix + rel.replace(os.sep, "/"))
    print(f"build_addon.sh: {zpath} ({os.path.getsize(zpath) // 1024} KiB, {len(files)} files)")
PY
