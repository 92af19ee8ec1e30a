#!/usr/bin/env python3
"""Markdown tables from `mab bench --json FILE`: per protocol, RMSE and BLE (mm) per method,
the paper's reported figures (PAPER_TABLES.md, units unstated) beside ours, whether `mab` beats
every classical method in each cell (and, when the bench ran it, `blend+bones`: blend with the
bone-length projection that mab ends with), and, for protocol B, mab's RMSE over the spline's.

    python3 scripts/bench_tables.py bench.json > tables.md
"""
import json
import sys

CATEGORIES = ["walking", "basketball", "boxing", "everyday"]
SHORT = {"walking": "walk", "basketball": "bball", "boxing": "boxing", "everyday": "every"}
CLASSICAL = ["linear", "spline", "pca", "blend"]

# Zhu, Zhang and Xiao, Tables 1-3, row OURS (MAB), as transcribed in ../shared/docs/PAPER_TABLES.md.
PAPER = {
    ("A", "rmse_mm"): [0.68, 1.56, 2.23, 1.02, 2.82, 3.14, 1.24, 2.45, 2.99, 0.74, 2.57, 4.9],
    ("B", "rmse_mm"): [0.57, 0.94, 1.27, 1.06, 1.64, 2.16, 0.74, 1.27, 1.72, 0.77, 1.01, 1.29],
    ("B", "ble_mm"): [1.1, 1.43, 2.04, 1.35, 1.67, 1.95, 1.82, 1.95, 2.52, 2.04, 3.29, 3.5],
}
PAPER_TABLE = {("A", "rmse_mm"): 1, ("B", "rmse_mm"): 2, ("B", "ble_mm"): 3}


def main(path):
    rows = json.load(open(path))["rows"]
    cell = {(r["protocol"], r["category"], r["setting"], r["method"]): r for r in rows}
    methods = []
    for r in rows:
        if r["method"] not in methods:
            methods.append(r["method"])
    for protocol in sorted({r["protocol"] for r in rows}):
        settings = []
        for r in rows:
            if r["protocol"] == protocol and r["setting"] not in settings:
                settings.append(r["setting"])
        cats = [c for c in CATEGORIES if any(r["category"] == c for r in rows)]
        cols = [(c, s) for c in cats for s in settings]
        for metric, title in [("rmse_mm", "RMSE (mm)"), ("ble_mm", "BLE (mm)")]:
            print(f"\n**Protocol {protocol}, {title}**\n")
            print("| method | " + " | ".join(f"{SHORT[c]} {s}" for c, s in cols) + " |")
            print("| --- |" + " --- |" * len(cols))
            for m in methods:
                vals = [cell.get((protocol, c, s, m)) for c, s in cols]
                print(f"| {m} | " + " | ".join("-" if v is None else f"{v[metric]:.1f}" for v in vals) + " |")
            if "mab" in methods:
                wins = []
                for c, s in cols:
                    mine = cell.get((protocol, c, s, "mab"))
                    rivals = [cell[(protocol, c, s, k)][metric] for k in CLASSICAL if (protocol, c, s, k) in cell]
                    if mine is None or not rivals:
                        wins.append("-")
                    else:
                        wins.append("yes" if mine[metric] < min(rivals) else "**no**")
                print("| mab beats all classical | " + " | ".join(wins) + " |")
                if "blend+bones" in methods:
                    # The projection mab ends with, on blend alone: what the network adds.
                    over = []
                    for c, s in cols:
                        mine, rival = cell.get((protocol, c, s, "mab")), cell.get((protocol, c, s, "blend+bones"))
                        over.append("-" if not (mine and rival) else ("yes" if mine[metric] < rival[metric] else "**no**"))
                    print("| mab beats blend+bones | " + " | ".join(over) + " |")
                if protocol == "B" and metric == "rmse_mm":
                    ratios = []
                    for c, s in cols:
                        mine, spline = cell.get((protocol, c, s, "mab")), cell.get((protocol, c, s, "spline"))
                        ratios.append("-" if not (mine and spline) else f"{mine[metric] / spline[metric]:.2f}")
                    print("| mab / spline | " + " | ".join(ratios) + " |")
            paper = PAPER.get((protocol, metric))
            if paper and cats == CATEGORIES and len(settings) == 3:
                print(f"| paper's MAB, reported (Table {PAPER_TABLE[(protocol, metric)]}; units unstated) | "
                      + " | ".join(str(v) for v in paper) + " |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: bench_tables.py BENCH.json")
    main(sys.argv[1])
