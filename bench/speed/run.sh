#!/usr/bin/env bash
# Times the candle MAB network (native/mab-model, bench target torch_compare) and the same
# architecture in PyTorch (bench/speed/mab_torch.py) on this machine, alternating the two for
# ROUNDS rounds, at each thread count of THREADS in turn, and prints one table per thread count
# of medians and ratios, all from this one sitting. See bench/speed/README.md.
#
#   bench/speed/run.sh [ROUNDS] [REPS]     (defaults 3 and 10; THREADS="1 2" by default)
#
# The machine's load average is printed at the start and the end. If it is above 0.5 at the
# start, the script waits up to IDLE_WAIT seconds (default 120) for it to fall, and then says
# whether it did.
#
# Creates .venv-torch at the repository root on first use (pip install torch numpy: PyPI's
# torch is the CUDA build, several GB, and runs on the CPU). Not part of the tests.
set -euo pipefail

ROUNDS=${1:-3}
REPS=${2:-10}
THREADS=${THREADS:-"1 2"}
IDLE_WAIT=${IDLE_WAIT:-120}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
VENV="$ROOT/.venv-torch"
NICE=(nice -n "${NICE_LEVEL:-19}")

if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import torch, numpy" 2>/dev/null; then
    echo "creating $VENV (pip install torch numpy; several GB)" >&2
    python3 -m venv "$VENV"
    "${NICE[@]}" "$VENV/bin/pip" install --quiet torch numpy
fi

cd "$ROOT"
# Build once, then run the executable itself so each round times only the bench.
BUILD_LOG=$(mktemp)
"${NICE[@]}" cargo bench -p mab-model --bench torch_compare --no-run 2>&1 | tee "$BUILD_LOG" >&2
EXE=$(sed -n 's/.*Executable .*(\(.*torch_compare-[^)]*\)).*/\1/p' "$BUILD_LOG" | tail -1)
rm -f "$BUILD_LOG"
if [ -z "$EXE" ] || [ ! -x "$EXE" ]; then
    echo "could not find the torch_compare bench executable in cargo's output" >&2
    exit 1
fi

OUT=$(mktemp -d)
load() { cut -d' ' -f1 /proc/loadavg; }
waited=0
while awk "BEGIN { exit !($(load) > 0.5) }" && [ "$waited" -lt "$IDLE_WAIT" ]; do
    sleep 10
    waited=$((waited + 10))
done
START="$(date -u '+%Y-%m-%d %H:%M UTC'); $(nproc) cores; load average at the start: $(cut -d' ' -f1-3 /proc/loadavg)"
if awk "BEGIN { exit !($(load) > 0.5) }"; then
    START="$START (LOADED: still above 0.5 after waiting ${waited} s; the figures are not an idle machine's)"
fi
echo "$START"
for threads in $THREADS; do
    mkdir -p "$OUT/t$threads"
    export RAYON_NUM_THREADS=$threads CANDLE_NUM_THREADS=$threads
    export OMP_NUM_THREADS=$threads MKL_NUM_THREADS=$threads MAB_BENCH_THREADS=$threads
    for i in $(seq 1 "$ROUNDS"); do
        # Alternate which side goes first so a load change does not always hit the same one.
        # PyTorch runs twice per round: with OpenMP's default (spinning) wait policy, and with
        # OMP_WAIT_POLICY=PASSIVE, which on a loaded machine is several times faster (a
        # spinning thread that loses its core stalls every barrier of the LSTM's 64 steps);
        # the table's ratio is against the faster of the two.
        if [ $((i % 2)) -eq 1 ]; then order="candle torch torch_passive"; else order="torch_passive torch candle"; fi
        for side in $order; do
            echo "$threads threads, round $i/$ROUNDS: $side (load $(load))" >&2
            case $side in
                candle) "${NICE[@]}" "$EXE" "$REPS" > "$OUT/t$threads/candle-$i.txt" ;;
                torch) "${NICE[@]}" "$VENV/bin/python" bench/speed/mab_torch.py "$REPS" > "$OUT/t$threads/torch-$i.txt" ;;
                torch_passive) OMP_WAIT_POLICY=PASSIVE "${NICE[@]}" "$VENV/bin/python" \
                    bench/speed/mab_torch.py "$REPS" > "$OUT/t$threads/torch_passive-$i.txt" ;;
            esac
        done
    done
done
echo "load average at the end: $(cut -d' ' -f1-3 /proc/loadavg)"
for threads in $THREADS; do
    echo
    echo "### $threads thread(s)"
    "$VENV/bin/python" bench/speed/table.py "$OUT/t$threads"
done
echo "raw results: $OUT" >&2
