"""Reads the RESULT lines of bench/speed's runs (candle-N.txt, torch-N.txt, torch_passive-N.txt in
the folder given) and prints one table: medians over the rounds, and candle's ratio to the faster
PyTorch column."""

import statistics
import sys
from pathlib import Path

SIDES = [
    ("candle", "candle"),
    ("torch", "PyTorch"),
    ("torch_passive", "PyTorch PASSIVE"),
]
ROWS = [
    ("fill 1,000 frames, window 64 hop 48 (21 windows, 1 batch)", "fill_ms", "ms"),
    ("  same, CPU time (all threads)", "fill_ms_cpu", "CPU-ms"),
    ("  same, least CPU time of one call", "fill_ms_cpu_min", "CPU-ms"),
    ("fill 1,000 frames, no overlap (16 windows, 1 batch)", "fill_nooverlap_ms", "ms"),
    ("  same, CPU time (all threads)", "fill_nooverlap_ms_cpu", "CPU-ms"),
    ("  same, least CPU time of one call", "fill_nooverlap_ms_cpu_min", "CPU-ms"),
    ("training step 96 x 64 (fwd+bwd+Adam, MSE)", "train_ms", "ms"),
    ("  same, CPU time (all threads)", "train_ms_cpu", "CPU-ms"),
    ("matmul ceiling 2048^3 (best of 5)", "matmul_gflops", "GFLOP/s"),
    ("training step throughput", "train_gflops", "GFLOP/s"),
]


def read(path):
    out = {}
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "RESULT":
            out[parts[1]] = parts[2]
    return out


def main():
    folder = Path(sys.argv[1])
    runs = {}
    for side, _ in SIDES:
        runs[side] = []
        for p in sorted(folder.glob(f"{side}-*.txt")):
            r = read(p)
            if "train_gflops" in r:
                runs[side].append(r)
            else:
                print(f"warning: {p} has no complete result", file=sys.stderr)
    sides = [(s, n) for s, n in SIDES if runs[s]]
    if "candle" not in [s for s, _ in sides] or len(sides) < 2:
        sys.exit("no complete run on one side: see the logs in " + str(folder))
    torch_sides = [s for s, _ in sides if s != "candle"]

    def med(side, key):
        return statistics.median(float(r[key]) for r in runs[side])

    first = runs[torch_sides[0]][0]
    print(
        "rounds: "
        + ", ".join(f"{n} {len(runs[s])}" for s, n in sides)
        + f"; threads: candle {runs['candle'][0].get('threads')}, PyTorch {first.get('threads')}"
        + f"; torch {first.get('torch_version', '?')}"
    )
    w = 58
    head = f"| {'what':<{w}} | {'unit':<7} |" + "".join(f" {n:>15} |" for _, n in sides)
    print(head + " candle / best PyTorch |")
    print(f"|{'-' * (w + 2)}|{'-' * 9}|" + "".join(f"{'-' * 16}:|" for _ in sides) + f"{'-' * 22}:|")
    for label, key, unit in ROWS:
        if not all(key in r for s, _ in sides for r in runs[s]):
            continue  # a key older runs did not print
        vals = [med(s, key) for s, _ in sides]
        others = [med(s, key) for s in torch_sides]
        best = max(others) if unit == "GFLOP/s" else min(others)
        cells = "".join(f" {v:>15.1f} |" for v in vals)
        print(f"| {label:<{w}} | {unit:<7} |{cells} {vals[0] / best:>20.2f}x |")
    for s, n in sides:
        share = med(s, "train_gflops") / med(s, "matmul_gflops")
        print(f"{n}: training step at {100 * share:.0f}% of its own matmul ceiling")
    print(
        "training step per round (ms): "
        + "; ".join(n + " " + ", ".join(f"{float(r['train_ms']):.0f}" for r in runs[s]) for s, n in sides)
    )


if __name__ == "__main__":
    main()
