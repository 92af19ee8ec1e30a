"""The PyTorch half of the parity harness: redoes in PyTorch the training step that
native/mab-model/examples/parity_dump.rs ran in candle, and compares every tensor.

For each configuration in the dump (`default`, the shipped network; `small`):
  * forward: the network written from `Mab::forward_reference` (src/network/mod.rs, attention.rs,
    bilstm.rs) as explicit tensor ops, on the dumped weights and batch, in float64;
  * loss: `train::loss` (src/train.rs) on the dumped constants (scale, centre, output gain,
    loss scales, bones, parents), float64;
  * gradients: autograd of that loss;
  * Adam: `torch.optim.Adam` (betas and eps from the dump, lr 1e-3), one step from zero moments,
    float64 on the torch gradients (end to end) and float32 on the Rust gradients (the
    optimizer alone).
and compares them with Rust's: forward output (rel 1e-4), losses (rel 1e-4), every gradient
(rel 1e-3 as ||a - b|| / ||b|| per tensor), every parameter after the step (rel 1e-4, or max
abs 1e-7). Rust's `forward_reference` path (candle ops + autograd) is checked the same way as
the fused `Mab::forward` the training uses.

Two cross-checks of the PyTorch side itself: the same network built from stock modules
(nn.Linear, nn.MultiheadAttention, nn.LSTM; weights mapped onto them) must agree with the
explicit port to 1e-9 in float64, so the port's weight layouts, LSTM gate order, head split and
attention scaling are PyTorch's own; and the explicit port run in float32 gives the float32
noise floor the tolerances sit above.

Usage: python parity.py DUMP.safetensors   (exit status 1 on any FAIL)
"""

import json
import math
import os
import sys

import numpy as np
import torch
from safetensors import safe_open
from torch import nn

TOL_FORWARD = 1e-4
TOL_LOSS = 1e-4
TOL_GRAD = 1e-3
TOL_AFTER = 1e-4
TOL_AFTER_ABS = 1e-7
TOL_STOCK = 1e-9
# A tensor whose float64 gradient is at most ZERO_GRAD × its layer's gradient norm has a zero
# gradient in exact arithmetic (the key bias: it adds the same q·b to every score of a row,
# which the softmax removes); Rust's must then be float32 noise, at most TOL_ZERO × the layer's.
ZERO_GRAD = 1e-12
TOL_ZERO = 1e-6
# An entry whose float64 gradient is at most UNSURE × its layer's largest has a sign float32
# cannot settle (see the after-step check; Rust's largest gradient error is about 1e-6 × its
# layer's largest).
UNSURE = 1e-5


# ------------------------------------------------------------------------------------------
# The network, from Mab::forward_reference.
# ------------------------------------------------------------------------------------------


def activation(cfg):
    a = cfg["activation"]
    if a == "relu":
        return torch.relu
    if a == "tanh":
        return torch.tanh
    if isinstance(a, dict) and "leaky_relu" in a:
        slope = float(a["leaky_relu"]["slope"])
        # network/mod.rs: max(x, slope·x) for a slope in [0, 1] (the same function as LeakyReLU).
        return lambda x: torch.maximum(x, x * slope)
    raise ValueError(f"unknown activation {a!r}")


def sinusoidal(t, dim):
    """network/mod.rs's sinusoidal_values: sin in channel 2i, cos in 2i + 1, computed in f64 and
    stored as f32 (the network's constant), returned as float64."""
    pe = np.zeros((t, dim), dtype=np.float64)
    for i in range(dim // 2):
        freq = 10000.0 ** (-(2 * i) / dim)
        a = np.arange(t, dtype=np.float64) * freq
        pe[:, 2 * i] = np.sin(a)
        pe[:, 2 * i + 1] = np.cos(a)
    return torch.from_numpy(pe.astype(np.float32).astype(np.float64))


def lstm_direction(x, p, prefix, reverse):
    """bilstm.rs's reference_direction: gates i, f, g, o; both biases; the backward direction
    runs from the last frame to the first and is put back in frame order."""
    b, t, _ = x.shape
    w_ih, w_hh = p[prefix + "w_ih"], p[prefix + "w_hh"]
    bias = p[prefix + "b_ih"] + p[prefix + "b_hh"]
    hdim = w_hh.shape[1]
    gx = x @ w_ih.T  # (B, T, 4H)
    h = x.new_zeros((b, hdim))
    c = x.new_zeros((b, hdim))
    outs = [None] * t
    for s in range(t):
        ti = t - 1 - s if reverse else s
        g = gx[:, ti] + h @ w_hh.T + bias
        i = torch.sigmoid(g[:, :hdim])
        f = torch.sigmoid(g[:, hdim : 2 * hdim])
        gg = torch.tanh(g[:, 2 * hdim : 3 * hdim])
        o = torch.sigmoid(g[:, 3 * hdim :])
        c = f * c + i * gg
        h = o * torch.tanh(c)
        outs[ti] = h
    return torch.stack(outs, 1)


def forward_explicit(p, x, mask, cfg):
    b, t, c = x.shape
    act = activation(cfg)
    h = torch.cat([x, mask], 2).reshape(b * t, 2 * c)
    for i in range(len(cfg["encoder_hidden"])):
        h = act(h @ p[f"encoder.fc{i}.weight"].T + p[f"encoder.fc{i}.bias"])
    nh, hd = cfg["attention_heads"], cfg["head_dim"]
    dim = nh * hd
    h = h.reshape(b, t, dim)
    if cfg["position"] == "sinusoidal":
        h = h + cfg.get("position_scale", 1.0) * sinusoidal(t, dim).to(h.dtype)
    # attention.rs: y = x + out_proj(softmax(q kᵀ / √d) v), heads = contiguous channel blocks.
    x2 = h.reshape(b * t, dim)

    def heads(name):
        y = x2 @ p[f"attention.{name}.weight"].T + p[f"attention.{name}.bias"]
        return y.reshape(b, t, nh, hd).permute(0, 2, 1, 3)

    q, k, v = heads("q_proj"), heads("k_proj"), heads("v_proj")
    scores = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(hd))
    att = torch.softmax(scores, -1)
    mixed = (att @ v).permute(0, 2, 1, 3).reshape(b * t, dim)
    y = mixed @ p["attention.out_proj.weight"].T + p["attention.out_proj.bias"]
    h = (x2 + y).reshape(b, t, dim)
    h = torch.cat(
        [lstm_direction(h, p, "bilstm.fwd.", False), lstm_direction(h, p, "bilstm.bwd.", True)],
        2,
    )
    h = h.reshape(b * t, 2 * cfg["lstm_hidden"])
    n = len(cfg["decoder_hidden"]) + 1
    for i in range(n):
        h = h @ p[f"decoder.fc{i}.weight"].T + p[f"decoder.fc{i}.bias"]
        if i + 1 < n:
            h = act(h)
    pred = h.reshape(b, t, c)
    # Observed entries copied through.
    return mask * x + (1.0 - mask) * pred


# The BiLSTM's weights: (the VarMap's name, torch's nn.LSTM attribute), both directions.
LSTM_NAMES = tuple(
    (f"bilstm.{d}.{ours}", theirs + suffix)
    for suffix, d in (("", "fwd"), ("_reverse", "bwd"))
    for ours, theirs in (("w_ih", "weight_ih_l0"), ("w_hh", "weight_hh_l0"),
                         ("b_ih", "bias_ih_l0"), ("b_hh", "bias_hh_l0"))
)


class Stock(nn.Module):
    """The same network from stock PyTorch modules (as bench/speed/mab_torch.py builds it, for
    any configuration), with the dumped weights mapped onto them."""

    def __init__(self, cfg, p):
        super().__init__()
        c = cfg["points"] * cfg["coords"]
        self.cfg = cfg
        dims = [2 * c] + list(cfg["encoder_hidden"])
        self.encoder = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))
        dim = cfg["attention_heads"] * cfg["head_dim"]
        self.attention = nn.MultiheadAttention(dim, cfg["attention_heads"], batch_first=True)
        self.bilstm = nn.LSTM(dim, cfg["lstm_hidden"], batch_first=True, bidirectional=True)
        dims = [2 * cfg["lstm_hidden"]] + list(cfg["decoder_hidden"]) + [c]
        self.decoder = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))
        self.double()
        with torch.no_grad():
            for i, l in enumerate(self.encoder):
                l.weight.copy_(p[f"encoder.fc{i}.weight"])
                l.bias.copy_(p[f"encoder.fc{i}.bias"])
            a = self.attention
            a.in_proj_weight.copy_(
                torch.cat([p[f"attention.{n}_proj.weight"] for n in "qkv"], 0)
            )
            a.in_proj_bias.copy_(torch.cat([p[f"attention.{n}_proj.bias"] for n in "qkv"], 0))
            a.out_proj.weight.copy_(p["attention.out_proj.weight"])
            a.out_proj.bias.copy_(p["attention.out_proj.bias"])
            for ours, theirs in LSTM_NAMES:
                getattr(self.bilstm, theirs).copy_(p[ours])
            for i, l in enumerate(self.decoder):
                l.weight.copy_(p[f"decoder.fc{i}.weight"])
                l.bias.copy_(p[f"decoder.fc{i}.bias"])
        a = cfg["activation"]
        slope = a["leaky_relu"]["slope"] if isinstance(a, dict) else None
        self.act = (
            nn.LeakyReLU(slope) if slope is not None else (nn.ReLU() if a == "relu" else nn.Tanh())
        )

    def forward(self, x, mask):
        b, t, c = x.shape
        h = torch.cat([x, mask], 2)
        for l in self.encoder:
            h = self.act(l(h))
        if self.cfg["position"] == "sinusoidal":
            h = h + self.cfg.get("position_scale", 1.0) * sinusoidal(t, h.shape[2]).to(h.dtype)
        a, _ = self.attention(h, h, h, need_weights=False)
        h, _ = self.bilstm(h + a)
        for i, l in enumerate(self.decoder):
            h = l(h)
            if i + 1 < len(self.decoder):
                h = self.act(h)
        return mask * x + (1.0 - mask) * h

    def grads(self):
        """Gradients under the VarMap's names."""
        g = {}
        for i, l in enumerate(self.encoder):
            g[f"encoder.fc{i}.weight"], g[f"encoder.fc{i}.bias"] = l.weight.grad, l.bias.grad
        a = self.attention
        for j, n in enumerate("qkv"):
            dim = a.embed_dim
            g[f"attention.{n}_proj.weight"] = a.in_proj_weight.grad[j * dim : (j + 1) * dim]
            g[f"attention.{n}_proj.bias"] = a.in_proj_bias.grad[j * dim : (j + 1) * dim]
        g["attention.out_proj.weight"] = a.out_proj.weight.grad
        g["attention.out_proj.bias"] = a.out_proj.bias.grad
        for ours, theirs in LSTM_NAMES:
            g[ours] = getattr(self.bilstm, theirs).grad
        for i, l in enumerate(self.decoder):
            g[f"decoder.fc{i}.weight"], g[f"decoder.fc{i}.bias"] = l.weight.grad, l.bias.grad
        return g


# ------------------------------------------------------------------------------------------
# The loss, from train::loss and train::filled.
# ------------------------------------------------------------------------------------------


def loss(out, d, lam, residual):
    """(total, Loss_p, Loss_b, squared error in metres²) as train.rs computes them."""
    x, mask, target = d["x"], d["mask"], d["target"]
    b, t, c = out.shape
    miss = 1.0 - mask
    if residual:
        # filled(): a missing entry is the output times the output gain plus the prior.
        filled = out * (mask + miss * d["gain"]) + miss * x
    else:
        filled = out
    q = filled * d["scale"] + d["centre"]
    qt = target * d["scale"] + d["centre"]
    diff = (q - qt) * miss
    missing = float((d["mask_np"] == 0).sum())
    pos_scale, bone_scale = (float(s) for s in d["loss_scales"])
    loss_p = (diff**2).sum() / (max(missing, 1.0) * pos_scale)
    sq_m = ((diff * d["metres"].reshape(b, 1, 1)) ** 2).sum()
    parents = [int(v) for v in d["parents_np"]]
    children = [j for j, p in enumerate(parents) if p >= 0]
    pars = [parents[j] for j in children]
    q4 = q.reshape(b, t, c // 3, 3)
    dv = q4[:, :, children] - q4[:, :, pars]
    length = torch.sqrt((dv**2).sum(3) + 1e-12)
    bones = d["bones"][:, children].reshape(b, 1, len(children))
    err = (length - bones) ** 2
    m = d["mask_np"]
    weight = ((m[:, :, [j * 3 for j in children]] == 0) | (m[:, :, [j * 3 for j in pars]] == 0))
    weighted = float(weight.sum())
    w = torch.from_numpy(weight.astype(np.float64)).to(out.dtype)
    loss_b = (err * w).sum() / (max(weighted, 1.0) * bone_scale)
    total = loss_p * lam + loss_b * (1.0 - lam)
    return total, loss_p, loss_b, sq_m


# ------------------------------------------------------------------------------------------
# Comparison.
# ------------------------------------------------------------------------------------------


def rel(a, b):
    """||a - b|| / ||b|| in float64 (0 when both are zero)."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    nb = np.linalg.norm(b)
    nd = np.linalg.norm(a - b)
    return 0.0 if nd == 0 else (nd / nb if nb > 0 else math.inf)


def max_abs(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def np64(t):
    return t.detach().to(torch.float64).numpy()


class Report:
    def __init__(self):
        self.failures = []
        self.worst = {}

    def note(self, category, value):
        self.worst[category] = max(self.worst.get(category, 0.0), value)

    def check(self, what, ok):
        if not ok:
            self.failures.append(what)
        return "PASS" if ok else "FAIL"


def run_config(tag, meta, get, report, threads):
    cfg = meta["config"]
    names = meta["names"]
    lam, lr, eps = meta["lambda"], meta["lr"], meta["eps"]
    betas = (meta["beta1"], meta["beta2"])
    residual = meta["residual"]
    n_params = sum(get(f"param/{n}").size for n in names)
    print(f"\n=== {tag}: {n_params} parameters in {len(names)} tensors; "
          f"{json.dumps(cfg, sort_keys=True)}")
    print(f"    lambda {lam}, lr {lr}, eps {eps:g}, betas {betas}, prior {meta['prior']}, "
          f"clip {meta['clip']} windows {meta['windows']}")

    def data(dtype):
        d = {k: torch.from_numpy(get(k).astype(np.float64)).to(dtype)
             for k in ("x", "mask", "target", "bones", "metres", "scale", "centre", "gain")}
        d["loss_scales"] = get("loss_scales").astype(np.float64)
        d["mask_np"] = get("mask")
        d["parents_np"] = get("parents")
        return d

    def params(dtype):
        return {n: torch.from_numpy(get(f"param/{n}").astype(np.float64)).to(dtype)
                .requires_grad_(True) for n in names}

    def step(dtype, model=None):
        """Forward, loss, gradients in `dtype`: (out, losses, grads by name)."""
        d = data(dtype)
        if model is None:
            p = params(dtype)
            out = forward_explicit(p, d["x"], d["mask"], cfg)
        else:
            out = model(d["x"], d["mask"])
        ls = loss(out, d, lam, residual)
        ls[0].backward()
        grads = model.grads() if model is not None else {n: p[n].grad for n in names}
        return out, [float(v.detach()) for v in ls], grads

    out64, loss64, grad64 = step(torch.float64)
    out32, loss32, grad32 = step(torch.float32)
    stock = Stock(cfg, {n: torch.from_numpy(get(f"param/{n}").astype(np.float64)) for n in names})
    stock.train()
    out_st, loss_st, grad_st = step(torch.float64, stock)

    # A layer's gradient norm (float64): the scale a tensor whose exact gradient is zero is
    # measured against.
    g64 = {n: np64(grad64[n]) for n in names}
    layer_norm = {}
    for n in names:
        layer_norm[layer(n)] = math.hypot(layer_norm.get(layer(n), 0.0), np.linalg.norm(g64[n]))
    zero = {n: np.linalg.norm(g64[n]) <= ZERO_GRAD * layer_norm[layer(n)] for n in names}
    zero_names = [n for n in names if zero[n]]

    def grad_err(a, n):
        """rel(a, torch's), or for a tensor whose exact gradient is zero, ||a - torch's||
        over its layer's gradient norm."""
        if zero[n]:
            return float(np.linalg.norm(np.asarray(a, np.float64) - g64[n]) / layer_norm[layer(n)])
        return rel(a, g64[n])

    # The PyTorch side against itself: explicit port vs stock modules (float64).
    st = [rel(np64(out_st), np64(out64)), rel(loss_st, loss64),
          max(grad_err(np64(grad_st[n]), n) for n in names)]
    st_ok = max(st) <= TOL_STOCK
    print(f"torch explicit port vs stock nn modules (float64): forward {st[0]:.1e}, "
          f"losses {st[1]:.1e}, gradients (max) {st[2]:.1e}  "
          f"[{report.check(f'{tag}: stock modules', st_ok)} <= {TOL_STOCK:g}]")
    f32 = [rel(np64(out32), np64(out64)), rel(loss32, loss64),
           max(grad_err(np64(grad32[n]), n) for n in names)]
    print(f"torch float32 vs float64 (the float32 noise floor): forward {f32[0]:.1e}, "
          f"losses {f32[1]:.1e}, gradients (max) {f32[2]:.1e}")
    for k, v in zip(("forward", "loss", "grad"), f32):
        report.note(f"torch f32 vs f64: {k}", v)
    if zero_names:
        print(f"zero in exact arithmetic (float64 gradient <= {ZERO_GRAD:g} x its layer's): "
              f"{', '.join(zero_names)}; their rows compare ||rust - torch|| / ||layer "
              f"gradient|| (noise, <= {TOL_ZERO:g}) instead of a relative error")

    # Forward and loss.
    print(f"\n{'what':<34} {'rust (fused)':>14} {'torch f64':>14} {'rel err':>9} "
          f"{'ref rel':>9}  status")
    r_out, ref_out = get("out"), get("ref_out")
    e, er = rel(r_out, np64(out64)), rel(ref_out, np64(out64))
    report.note("forward", max(e, er))
    ok = report.check(f"{tag}: forward", max(e, er) <= TOL_FORWARD)
    print(f"{'forward output (B,T,C), norm':<34} {np.linalg.norm(r_out):>14.7e} "
          f"{np.linalg.norm(np64(out64)):>14.7e} {e:>9.1e} {er:>9.1e}  {ok}")
    r_loss, ref_loss = get("loss"), get("ref_loss")
    for i, label in enumerate(("loss total", "Loss_p", "Loss_b", "squared error, metres^2")):
        e, er = rel(r_loss[i], loss64[i]), rel(ref_loss[i], loss64[i])
        report.note("loss", max(e, er))
        ok = report.check(f"{tag}: {label}", max(e, er) <= TOL_LOSS)
        print(f"{label:<34} {float(r_loss[i]):>14.7e} {loss64[i]:>14.7e} {e:>9.1e} "
              f"{er:>9.1e}  {ok}")

    # Adam: float64 on the torch gradients (end to end), float32 on Rust's (the optimizer).
    def adam(dtype, grads):
        ps = {n: torch.from_numpy(get(f"param/{n}").astype(np.float64)).to(dtype)
              .requires_grad_(True) for n in names}
        opt = torch.optim.Adam(list(ps.values()), lr=lr, betas=betas, eps=eps, foreach=False)
        for n in names:
            ps[n].grad = grads[n].detach().to(dtype).clone()
        opt.step()
        return {n: np64(ps[n]) for n in names}

    after64 = adam(torch.float64, grad64)
    after_rust_g = adam(torch.float32,
                        {n: torch.from_numpy(get(f"grad/{n}")) for n in names})
    layer_max = {}
    for n in names:
        layer_max[layer(n)] = max(layer_max.get(layer(n), 0.0), float(np.abs(g64[n]).max()))

    print(f"\n{'parameter':<28} {'shape':>9} {'grad rel':>9} {'ref grad':>9} {'after rel':>9} "
          f"{'max abs':>8} {'flips':>5} {'tosses':>6} {'adam-only':>9}  status")
    for n in names:
        before = get(f"param/{n}").astype(np.float64)
        eg, egr = grad_err(get(f"grad/{n}"), n), grad_err(get(f"ref_grad/{n}"), n)
        tol_g = TOL_ZERO if zero[n] else TOL_GRAD
        after_r = get(f"after/{n}").astype(np.float64)
        # Adam's first step is about lr·sign(g) (with eps 1e-12): where the exact gradient is
        # within float32 noise of zero its sign, and so the step's, is a coin toss. Entries
        # whose sign differs from float64's while the float64 value is that small ("coin
        # tosses") are held only to Adam's bound |step| <= lr; every other entry to the
        # tolerance (a sign flip on a larger gradient fails). In a tensor whose exact gradient
        # is zero every entry is a coin toss.
        g_r = get(f"grad/{n}")
        flipped = np.sign(g_r) != np.sign(g64[n])
        flips = int(flipped.sum())
        unsure = flipped & (np.abs(g64[n]) <= UNSURE * layer_max[layer(n)])
        if zero[n]:
            # Noise everywhere: Rust's (float32 noise, ~1e-11, well above eps) takes whole
            # steps of ±lr, float64's (~1e-20) almost none.
            unsure[:] = True
        sure = ~unsure
        if sure.any():
            ea = rel(after_r[sure], after64[n][sure])
            ma = max_abs(after_r[sure], after64[n][sure])
        else:
            ea = ma = 0.0
        bound_ok = bool(np.all(np.abs(after_r - before)[unsure] <= lr * (1 + 1e-5)))
        eo = max_abs(after_r, after_rust_g[n])
        report.note("grad (fused)" + (" [zero]" if zero[n] else ""), eg)
        report.note("grad (reference)" + (" [zero]" if zero[n] else ""), egr)
        report.note("after step (rel)", ea)
        report.note("after step (max abs)", ma)
        report.note("Adam alone (max abs)", eo)
        ok = (eg <= tol_g and egr <= tol_g and (ea <= TOL_AFTER or ma <= TOL_AFTER_ABS)
              and bound_ok and eo <= TOL_AFTER_ABS)
        status = report.check(f"{tag}: {n}", ok) + (" (zero)" if zero[n] else "")
        shape = "x".join(str(s) for s in before.shape)
        print(f"{n:<28} {shape:>9} {eg:>9.1e} {egr:>9.1e} {ea:>9.1e} {ma:>8.1e} "
              f"{flips:>5} {int(unsure.sum()):>6} {eo:>9.1e}  {status}")


def layer(name):
    """train.rs's layer_of: the name without its last component."""
    return name.rsplit(".", 1)[0]


def main():
    path = sys.argv[1] if len(sys.argv) > 1 else "/tmp/mab-parity.safetensors"
    threads = int(os.environ.get("PARITY_THREADS", "1"))
    torch.set_num_threads(threads)
    print(f"torch {torch.__version__}, numpy {np.__version__}, {threads} thread(s); dump {path}")
    print(f"tolerances: forward rel {TOL_FORWARD:g}, loss rel {TOL_LOSS:g}, gradient rel "
          f"{TOL_GRAD:g} (||a-b||/||b|| per tensor), after the step rel {TOL_AFTER:g} or max abs "
          f"{TOL_AFTER_ABS:g}; Adam alone (torch's on Rust's gradients, float32) max abs "
          f"{TOL_AFTER_ABS:g}")
    report = Report()
    with safe_open(path, "np") as f:
        meta = json.loads(f.metadata()["parity"])
        for tag in meta:
            run_config(tag, meta[tag], lambda k, tag=tag: f.get_tensor(f"{tag}/{k}"), report,
                       threads)
    print("\nworst per category (all configurations):")
    order = ["forward", "loss", "grad (fused)", "grad (reference)", "grad (fused) [zero]",
             "grad (reference) [zero]", "after step (rel)", "after step (max abs)",
             "Adam alone (max abs)", "torch f32 vs f64: forward", "torch f32 vs f64: loss",
             "torch f32 vs f64: grad"]
    for k in order + sorted(set(report.worst) - set(order)):
        if k in report.worst:
            print(f"  {k:<30} {report.worst[k]:.2e}")
    if report.failures:
        print(f"\nFAIL: {len(report.failures)} check(s): " + ", ".join(report.failures))
        sys.exit(1)
    print("\nPASS")


if __name__ == "__main__":
    main()
