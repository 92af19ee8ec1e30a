"""Independent float64 NumPy implementation of the MAB forward pass, for the golden test.

Writes net_forward.json: a small configuration, the list of weight names and shapes the
network must have, and the output for weights and input given by closed formulas (the same
formulas are in tests/net_golden.rs). Run: python3 make_golden.py (needs numpy).
"""
import json
import math
import os

import numpy as np

CONFIG = {
    "points": 2, "coords": 3, "encoder_hidden": [8, 8], "attention_heads": 2, "head_dim": 4,
    "position": "sinusoidal", "lstm_hidden": 3, "dropout": 0.4, "decoder_hidden": [5],
    "activation": {"leaky_relu": {"slope": 0.01}}, "window": 5, "fps": 120.0,
}
B, T = 2, 5
SLOPE = 0.01


def shapes(cfg):
    c = cfg["points"] * cfg["coords"]
    out = {}
    width = 2 * c
    for i, h in enumerate(cfg["encoder_hidden"]):
        out[f"encoder.fc{i}.weight"] = [h, width]
        out[f"encoder.fc{i}.bias"] = [h]
        width = h
    d = cfg["attention_heads"] * cfg["head_dim"]
    for p in ["q_proj", "k_proj", "v_proj", "out_proj"]:
        out[f"attention.{p}.weight"] = [d, d]
        out[f"attention.{p}.bias"] = [d]
    h = cfg["lstm_hidden"]
    for dr in ["fwd", "bwd"]:
        out[f"bilstm.{dr}.w_ih"] = [4 * h, d]
        out[f"bilstm.{dr}.w_hh"] = [4 * h, h]
        out[f"bilstm.{dr}.b_ih"] = [4 * h]
        out[f"bilstm.{dr}.b_hh"] = [4 * h]
    width = 2 * h
    for i, hh in enumerate(cfg["decoder_hidden"] + [c]):
        out[f"decoder.fc{i}.weight"] = [hh, width]
        out[f"decoder.fc{i}.bias"] = [hh]
        width = hh
    return dict(sorted(out.items()))


def weight(k, shape):
    n = int(np.prod(shape))
    j = np.arange(n, dtype=np.float64)
    return (0.4 * np.sin(0.37 * j + 0.91 * k + 0.2)).reshape(shape)


def leaky(v):
    return np.where(v > 0, v, SLOPE * v)


def sigmoid(v):
    return 1.0 / (1.0 + np.exp(-v))


def lstm_dir(x, w_ih, w_hh, b_ih, b_hh, reverse):
    b, t, _ = x.shape
    h = w_hh.shape[1]
    hs = np.zeros((b, h))
    cs = np.zeros((b, h))
    out = np.zeros((b, t, h))
    order = range(t - 1, -1, -1) if reverse else range(t)
    for ti in order:
        g = x[:, ti] @ w_ih.T + b_ih + hs @ w_hh.T + b_hh
        i, f, gg, o = sigmoid(g[:, :h]), sigmoid(g[:, h:2 * h]), np.tanh(g[:, 2 * h:3 * h]), sigmoid(g[:, 3 * h:])
        cs = f * cs + i * gg
        hs = o * np.tanh(cs)
        out[:, ti] = hs
    return out


def forward(cfg, w, x, mask):
    b, t, c = x.shape
    h = np.concatenate([x, mask], axis=2)
    for i in range(len(cfg["encoder_hidden"])):
        h = leaky(h @ w[f"encoder.fc{i}.weight"].T + w[f"encoder.fc{i}.bias"])
    d = h.shape[2]
    pe = np.zeros((t, d))
    for ti in range(t):
        for i in range(d // 2):
            a = ti * 10000.0 ** (-(2 * i) / d)
            pe[ti, 2 * i] = math.sin(a)
            pe[ti, 2 * i + 1] = math.cos(a)
    h = h + pe
    nh, hd = cfg["attention_heads"], cfg["head_dim"]
    proj = lambda p, v: v @ w[f"attention.{p}.weight"].T + w[f"attention.{p}.bias"]
    q, k, v = proj("q_proj", h), proj("k_proj", h), proj("v_proj", h)
    mixed = np.zeros_like(h)
    for bi in range(b):
        for hh in range(nh):
            sl = slice(hh * hd, (hh + 1) * hd)
            s = q[bi, :, sl] @ k[bi, :, sl].T / math.sqrt(hd)
            s = np.exp(s - s.max(axis=1, keepdims=True))
            p = s / s.sum(axis=1, keepdims=True)
            mixed[bi, :, sl] = p @ v[bi, :, sl]
    h = h + proj("out_proj", mixed)
    l = lambda dr, rev: lstm_dir(h, w[f"bilstm.{dr}.w_ih"], w[f"bilstm.{dr}.w_hh"],
                                 w[f"bilstm.{dr}.b_ih"], w[f"bilstm.{dr}.b_hh"], rev)
    h = np.concatenate([l("fwd", False), l("bwd", True)], axis=2)
    n = len(cfg["decoder_hidden"]) + 1
    for i in range(n):
        h = h @ w[f"decoder.fc{i}.weight"].T + w[f"decoder.fc{i}.bias"]
        if i + 1 < n:
            h = leaky(h)
    return mask * x + (1 - mask) * h


def main():
    sh = shapes(CONFIG)
    w = {name: weight(k, s) for k, (name, s) in enumerate(sh.items())}
    c = CONFIG["points"] * CONFIG["coords"]
    bb, tt, cc = np.meshgrid(np.arange(B), np.arange(T), np.arange(c), indexing="ij")
    mask = ((bb * 7 + tt * 3 + cc) % 4 != 0).astype(np.float64)
    x = 0.8 * np.sin(0.3 * tt + 0.7 * cc + 1.1 * bb) * mask
    y = forward(CONFIG, w, x, mask)
    out = {
        "note": "made by make_golden.py (float64 NumPy); values rounded to 1e-7",
        "config": CONFIG,
        "batch": B,
        "frames": T,
        "tensors": [[k, s] for k, s in sh.items()],
        "output": [round(float(v), 7) for v in y.reshape(-1)],
    }
    here = os.path.dirname(os.path.abspath(__file__))
    with open(os.path.join(here, "net_forward.json"), "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
