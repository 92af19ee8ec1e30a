#!/usr/bin/env bash
# The PyTorch parity harness: one training step of native/mab-model (the fused network, the
# loss, the backward pass, Adam) against the same step in PyTorch. See bench/parity/README.md.
#
#   bench/parity/run.sh [DUMP]     (DUMP: where the candle side writes its tensors; default a
#                                   temporary file under /tmp, removed afterwards)
#
# Creates .venv-torch at the repository root on first use (pip install torch numpy
# safetensors: PyPI's torch is the CUDA build, several GB, and runs on the CPU), or adds what
# an existing one lacks (bench/speed's has no safetensors). Needs the CMU data (shared/data, or
# MAB_DATA). Exits non-zero when any comparison fails. Not part of the tests.
#
# PARITY_PROFILE picks the cargo profile (default release; CI, which builds the tests in
# test-release, would reuse that build with PARITY_PROFILE=test-release).
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/../.." && pwd)
VENV="$ROOT/.venv-torch"
NICE=(nice -n "${NICE_LEVEL:-10}")
KEEP=1
if [ $# -ge 1 ]; then
    DUMP=$1
else
    DUMP=$(mktemp /tmp/mab-parity.XXXXXX.safetensors)
    KEEP=0
fi
cleanup() { if [ "$KEEP" = 0 ]; then rm -f "$DUMP"; fi; }
trap cleanup EXIT

t0=$(date +%s)
echo "$(date -u '+%Y-%m-%d %H:%M UTC'); $(nproc) cores; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import torch, numpy, safetensors" 2>/dev/null; then
    echo "setting up $VENV (pip install torch numpy safetensors; several GB)" >&2
    [ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
    "${NICE[@]}" "$VENV/bin/pip" install --quiet torch numpy safetensors
fi
t1=$(date +%s)

cd "$ROOT"
"${NICE[@]}" cargo run --profile "${PARITY_PROFILE:-release}" -p mab-model --example parity_dump -- "$DUMP"
t2=$(date +%s)

status=0
"${NICE[@]}" "$VENV/bin/python" bench/parity/parity.py "$DUMP" || status=$?
t3=$(date +%s)
echo "seconds: venv $((t1 - t0)), build and dump $((t2 - t1)), PyTorch and comparison $((t3 - t2)), total $((t3 - t0))"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
exit "$status"
