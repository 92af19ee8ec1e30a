#!/usr/bin/env bash
# Per-op profile of the fused network (native/mab-model/src/profile.rs): the 21-window fill of
# 1,000 frames and one training step at batch 96 × 64, at 1 and 2 threads in one sitting, each
# section's milliseconds and GFLOP/s against the matmul ceiling measured in the same run.
#
#   bench/speed/profile.sh [REPS]      (default 10; THREADS="1 2" by default)
set -euo pipefail
REPS=${1:-10}
THREADS=${THREADS:-"1 2"}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
cd "$ROOT"
BUILD_LOG=$(mktemp)
cargo bench -p mab-model --bench torch_compare --no-run 2>&1 | tee "$BUILD_LOG" >&2
EXE=$(sed -n 's/.*Executable .*(\(.*torch_compare-[^)]*\)).*/\1/p' "$BUILD_LOG" | tail -1)
rm -f "$BUILD_LOG"
if [ -z "$EXE" ] || [ ! -x "$EXE" ]; then
    echo "could not find the torch_compare bench executable in cargo's output" >&2
    exit 1
fi
echo "$(date -u '+%Y-%m-%d %H:%M UTC'); $(nproc) cores; load average at the start: $(cut -d' ' -f1-3 /proc/loadavg)"
for threads in $THREADS; do
    echo
    echo "### $threads thread(s)"
    RAYON_NUM_THREADS=$threads CANDLE_NUM_THREADS=$threads "$EXE" profile "$REPS"
done
echo
echo "load average at the end: $(cut -d' ' -f1-3 /proc/loadavg)"
