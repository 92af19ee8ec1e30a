"""The PyTorch half of bench/speed: the MAB network of native/mab-model (Config::default) built
from stock PyTorch modules, timed on the same shapes as benches/torch_compare.rs.

Layers, as src/config.rs and src/network/ have them:
  [x | mask] (B, T, 186) -> Linear 256 -> LeakyReLU(0.01) -> Linear 512 -> LeakyReLU
    -> Linear 512 -> LeakyReLU -> + sinusoidal positions (T, 512)
    -> x + MultiheadAttention(512, 4 heads)(x, x, x)
    -> bidirectional LSTM, 256 per direction (output 512) -> Dropout(0.4)
    -> Linear 512 -> LeakyReLU -> Linear 256 -> LeakyReLU -> Linear 93
  out = mask * x + (1 - mask) * pred

Prints `RESULT <key> <value>` lines with the same keys as the candle side.
Usage: python mab_torch.py [reps]   (threads from MAB_BENCH_THREADS, default 2)
"""

import math
import os
import sys
import time

import numpy as np
import torch
from torch import nn

POINTS, COORDS = 31, 3
C = POINTS * COORDS
WINDOW = 64
FRAMES = 1000
MAX_BATCH = 64  # infer.rs's InferOptions::default().max_batch


def sinusoidal(t, dim):
    pe = np.zeros((t, dim), dtype=np.float32)
    pos = np.arange(t, dtype=np.float64)[:, None]
    freq = 10000.0 ** (-(2 * np.arange(dim // 2)) / dim)
    pe[:, 0::2] = np.sin(pos * freq)
    pe[:, 1::2] = np.cos(pos * freq)
    return torch.from_numpy(pe)


class Mab(nn.Module):
    def __init__(self):
        super().__init__()
        act = lambda: nn.LeakyReLU(0.01)
        self.encoder = nn.Sequential(
            nn.Linear(2 * C, 256), act(), nn.Linear(256, 512), act(), nn.Linear(512, 512), act()
        )
        self.attention = nn.MultiheadAttention(512, 4, batch_first=True)
        self.bilstm = nn.LSTM(512, 256, batch_first=True, bidirectional=True)
        self.dropout = nn.Dropout(0.4)
        self.decoder = nn.Sequential(
            nn.Linear(512, 512), act(), nn.Linear(512, 256), act(), nn.Linear(256, C)
        )
        self.register_buffer("pe", sinusoidal(WINDOW, 512), persistent=False)

    def forward(self, x, mask):
        t = x.shape[1]
        h = self.encoder(torch.cat([x, mask], dim=2))
        h = h + (self.pe[:t] if t <= WINDOW else sinusoidal(t, 512))
        a, _ = self.attention(h, h, h, need_weights=False)
        h, _ = self.bilstm(h + a)
        pred = self.decoder(self.dropout(h))
        return mask * x + (1.0 - mask) * pred


def fade(k, window, overlap):
    if overlap == 0:
        return 1.0
    e = (min(k, window - 1 - k) + 0.5) / overlap
    return 1.0 if e >= 1.0 else 0.5 - 0.5 * math.cos(math.pi * e)


def window_starts(frames, window, hop):
    # infer.rs's window_starts: every hop frames, the last one flush with the end.
    if frames <= window:
        return [0]
    starts = list(range(0, frames - window, max(hop, 1)))
    if not starts or starts[-1] != frames - window:
        starts.append(frames - window)
    return starts


def fill(net, x, m, hop):
    """x, m: (FRAMES, C) float32 numpy arrays. Same cut, batching and blend as the candle side."""
    starts = window_starts(FRAMES, WINDOW, hop)
    w = np.array([fade(k, WINDOW, WINDOW - hop) for k in range(WINDOW)], dtype=np.float32)
    out = np.zeros((FRAMES, C), dtype=np.float32)
    total = np.zeros(FRAMES, dtype=np.float32)
    with torch.inference_mode():
        for i in range(0, len(starts), MAX_BATCH):
            batch = starts[i : i + MAX_BATCH]
            bx = torch.from_numpy(np.stack([x[s : s + WINDOW] for s in batch]))
            bm = torch.from_numpy(np.stack([m[s : s + WINDOW] for s in batch]))
            y = net(bx, bm).numpy()
            for b, s in enumerate(batch):
                out[s : s + WINDOW] += w[:, None] * y[b]
                total[s : s + WINDOW] += w
    return out / total[:, None]


def forward_flop():
    # The candle side's count: matmuls only, per frame of the forward pass.
    macs = 2 * C * 256 + 256 * 512 + 512 * 512
    macs += 4 * 512 * 512 + 2 * WINDOW * 512
    macs += 2 * (4 * 256 * 512 + 4 * 256 * 256)
    macs += 512 * 512 + 512 * 256 + 256 * C
    return 2.0 * macs


def main():
    reps = max(1, int(sys.argv[1]) if len(sys.argv) > 1 else 10)
    # `fill` as a second argument: the two fills only (as the candle side's `fill`).
    fill_only = "fill" in sys.argv[2:]
    threads = int(os.environ.get("MAB_BENCH_THREADS", "2"))
    torch.set_num_threads(threads)
    torch.manual_seed(7)
    rng = np.random.default_rng(1)
    print(f"RESULT threads {torch.get_num_threads()}")
    print(f"RESULT torch_version {torch.__version__}")

    if not fill_only:
        n = 2048
        a, b = torch.rand(n, n) * 2 - 1, torch.rand(n, n) * 2 - 1
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            c = a @ b
            float(c.sum())
            best = min(best, time.perf_counter() - t0)
        print(f"RESULT matmul_gflops {2.0 * n**3 / best / 1e9:.1f}")

    net = Mab()
    net.eval()
    m = (rng.random((FRAMES, C)) < 0.7).astype(np.float32)
    x = ((rng.random((FRAMES, C)) * 2 - 1) * m).astype(np.float32)
    for key, hop in (("fill_ms", WINDOW * 3 // 4), ("fill_nooverlap_ms", WINDOW)):
        times, cpu, cpu_min = [], 0.0, float("inf")
        for i in range(reps + 2):
            c0, t0 = time.process_time(), time.perf_counter()
            fill(net, x, m, hop)
            if i >= 2:
                times.append(time.perf_counter() - t0)
                cpu += time.process_time() - c0
                cpu_min = min(cpu_min, time.process_time() - c0)
        print(f"RESULT {key} {1e3 * float(np.median(times)):.3f}")
        print(f"RESULT {key}_cpu {1e3 * cpu / reps:.3f}")
        print(f"RESULT {key}_cpu_min {1e3 * cpu_min:.3f}")
    if fill_only:
        return

    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    mask = torch.from_numpy((rng.random((96, WINDOW, C)) < 0.7).astype(np.float32))
    target = torch.from_numpy((rng.random((96, WINDOW, C)) * 2 - 1).astype(np.float32))
    xin = target * mask
    steps = max(3, reps // 2)
    times, cpu = [], 0.0
    for i in range(steps + 1):
        c0, t0 = time.process_time(), time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = torch.mean((net(xin, mask) - target) ** 2)
        loss.backward()
        opt.step()
        if i >= 1:
            times.append(time.perf_counter() - t0)
            cpu += time.process_time() - c0
    step = float(np.median(times))
    print(f"RESULT train_ms {1e3 * step:.1f}")
    print(f"RESULT train_ms_cpu {1e3 * cpu / steps:.1f}")
    print(f"RESULT train_gflops {3.0 * forward_flop() * 96 * WINDOW / step / 1e9:.1f}")


if __name__ == "__main__":
    main()
