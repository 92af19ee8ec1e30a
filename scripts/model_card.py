#!/usr/bin/env python3
"""The figures of a model card from a mab model file (its training record) and, optionally,
`mab bench --json` output:

    python3 scripts/model_card.py native/mab-model/weights/default.safetensors [bench.json]

Prints markdown: configuration, data, seed, epochs, wall time, the loss per epoch, and the
bench cells for the `mab` rows. The prose of docs/MODEL_CARD.md is written by hand around it.
"""
import json
import struct
import sys


def metadata(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
    return {k: json.loads(v) if k in ("config", "joints", "parents", "normalisation", "training") else v
            for k, v in header["__metadata__"].items()}


def main(model, bench=None):
    meta = metadata(model)
    t, cfg = meta["training"], meta["config"]
    hist = t.get("history", [])
    wall = sum(h["seconds"] for h in hist)
    steps = sum(h["steps"] for h in hist)
    print(f"- configuration: `{json.dumps(cfg)}`")
    print(f"- prior: `{meta['normalisation'].get('prior', 'zero')}`")
    print(f"- data: `{t.get('data')}`, {len(t.get('train_clips', []))} training clips, "
          f"{len(t.get('validation_clips', []))} validation clips ({', '.join(t.get('validation_clips', []))})")
    print(f"- start: {t.get('init')}; seed {t.get('seed')}; batch {t.get('batch')}; lr {t.get('lr')}; "
          f"lambda {t.get('lambda')}; {t.get('optimizer')}")
    print(f"- epochs: {len(hist)} ({steps} steps), training wall time {wall / 60:.1f} min; "
          f"shipped weights: epoch {t.get('best_epoch')} (lowest validation loss)")
    print("\n| epoch | steps | train loss | val loss | val Loss_p | val Loss_b | val RMSE (mm) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for h in hist:
        print(f"| {h['epoch']} | {h['steps']} | {h['train_loss']:.6f} | {h['val_loss']:.6f} | "
              f"{h['val_loss_p']:.6f} | {h['val_loss_b']:.6f} | {h['val_rmse_mm']:.3f} |")
    if bench:
        rows = json.load(open(bench))["rows"]
        print("\n| protocol | setting | category | mab RMSE (mm) | mab BLE (mm) |")
        print("| --- | --- | --- | --- | --- |")
        for r in rows:
            if r["method"] == "mab":
                print(f"| {r['protocol']} | {r['setting']} | {r['category']} | {r['rmse_mm']:.1f} | {r['ble_mm']:.1f} |")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: model_card.py MODEL.safetensors [BENCH.json]")
    main(*sys.argv[1:])
