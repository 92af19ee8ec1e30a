// ---------------------------------------------------------------------------------------------
// The attention core, per (window, head): scores, softmax and values forward; their gradients
// backward.
//
// A head's matrices are small (64 × 128 in the default config, 32 KiB each), so batched gemm
// calls spend much of their time setting up and in edge blocks, and each product reads its
// inputs back from memory. Here a head runs all its products and its softmax (or softmax
// gradient) one after the other while its matrices sit in L1/L2, on our packed kernel, and
// the heads are spread over rayon's threads.
// ---------------------------------------------------------------------------------------------

use rayon::prelude::*;

use super::fused::softmax_row;
use crate::simd::{wide, Panels};

/// Heads per rayon task: enough work (about 2^18 multiply-adds a product) that a task
/// outweighs its hand-over. One head at the default shape; thousands at tiny test shapes.
fn heads_per_task(t: usize, hd: usize) -> usize {
    ((1usize << 18) / (t * t * hd).max(1)).max(1)
}

/// `(p, o)` for `bh` heads of `q`, `k`, `v` (`(bh, t, hd)` each, `q` already scaled):
/// `p = softmax_rows(q · kᵀ)` `(bh, t, t)` and `o = p · v` `(bh, t, hd)`.
#[cfg(test)]
pub(super) fn core_forward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    bh: usize,
    t: usize,
    hd: usize,
) -> (Vec<f32>, Vec<f32>) {
    // One head per window: the rows layout is the heads' layout.
    core_forward_rows(q, k, v, (bh, 1), t, hd)
}

/// [`core_forward`] for `windows × heads` heads (window-major), with `o` written in the rows
/// layout the attention's output product reads: `(windows · t, heads · hd)`, row `w·t + i`
/// holding every head's values of frame `i` of window `w` side by side (no separate pass to
/// gather the heads).
pub(super) fn core_forward_rows(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    (windows, heads): (usize, usize),
    t: usize,
    hd: usize,
) -> (Vec<f32>, Vec<f32>) {
    let bh = windows * heads;
    let (tt, th) = (t * t, t * hd);
    assert!(
        q.len() == bh * th && k.len() == bh * th && v.len() == bh * th,
        "core_forward: q, k, v of {}, {}, {} values for {bh} x {t} x {hd}",
        q.len(),
        k.len(),
        v.len()
    );
    let mut p = vec![0f32; bh * tt];
    let mut o = vec![0f32; bh * th];
    if bh == 0 || t == 0 || hd == 0 {
        return (p, o);
    }
    let dim = heads * hd;
    p.par_chunks_mut(heads * tt)
        .zip(o.par_chunks_mut(heads * th))
        .enumerate()
        .with_min_len(heads_per_task(t, hd).div_ceil(heads))
        .for_each_init(
            || (Panels::empty(), Panels::empty()),
            |(kt, vp), (w, (p, o))| {
                for (hh, p) in p.chunks_exact_mut(tt).enumerate() {
                    let head = (w * heads + hh) * th..(w * heads + hh + 1) * th;
                    // kᵀ (hd × t) packed straight from k's rows.
                    kt.repack(&k[head.clone()], hd, t, (1, hd));
                    kt.product(&q[head.clone()], t, p);
                    wide(
                        #[inline(always)]
                        || {
                            // A `for` loop: `for_each` is a fold call that would run outside
                            // the wide mode.
                            for row in p.chunks_exact_mut(t) {
                                softmax_row(row);
                            }
                        },
                    );
                    vp.repack(&v[head], t, hd, (hd, 1));
                    vp.product_strided(p, t, &mut o[hh * hd..], dim);
                }
            },
        );
    (p, o)
}

/// One task's reusable buffers for [`core_backward`].
struct Scratch {
    a: Panels,
    b: Panels,
    /// `dp`, then `ds` in its place (`t × t`).
    ds: Vec<f32>,
    /// A transposed `t × t` left factor (`pᵀ`, then `dsᵀ`).
    tr: Vec<f32>,
}

/// `dst = srcᵀ` for a square `t × t` matrix, eight source rows at a time: each step then
/// writes a run of eight.
fn transpose(src: &[f32], t: usize, dst: &mut [f32]) {
    const STRIP: usize = 8;
    let full = t - t % STRIP;
    for i0 in (0..full).step_by(STRIP) {
        let rows: [&[f32]; STRIP] = std::array::from_fn(|r| &src[(i0 + r) * t..][..t]);
        for (j, d) in (0..t).zip(dst.chunks_exact_mut(t)) {
            let d: &mut [f32; STRIP] = (&mut d[i0..i0 + STRIP]).try_into().expect("a strip");
            for (d, row) in d.iter_mut().zip(&rows) {
                *d = row[j];
            }
        }
    }
    for i in full..t {
        for j in 0..t {
            dst[j * t + i] = src[i * t + j];
        }
    }
}

/// `Σ a·b` as eight interleaved partial sums, which vectorise (one running sum does not).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    const LANES: usize = 8;
    let mut part = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let mut sum = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        sum += x * y;
    }
    for (x, y) in ca.zip(cb) {
        for ((p, x), y) in part.iter_mut().zip(x).zip(y) {
            *p += x * y;
        }
    }
    // Loops, not `sum()`: an iterator fold is a call outside the wide mode.
    for p in part {
        sum += p;
    }
    sum
}

/// `(dq, dk, dv)` of the core from `d_o` (`(bh, t, hd)`) and the forward pass's `p`, `q`, `k`,
/// `v`: `dp = d_o · vᵀ`, `dv = pᵀ · d_o`, `ds = p ∘ (dp − rowsum(dp ∘ p))`, `dq = ds · k`,
/// `dk = dsᵀ · q`. `dq` is the gradient of the scaled `q`; the caller applies the scale.
#[allow(clippy::too_many_arguments)]
pub(super) fn core_backward(
    d_o: &[f32],
    p: &[f32],
    q: &[f32],
    k: &[f32],
    v: &[f32],
    bh: usize,
    t: usize,
    hd: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (tt, th) = (t * t, t * hd);
    assert!(
        [d_o, q, k, v].iter().all(|x| x.len() == bh * th) && p.len() == bh * tt,
        "core_backward: {} d_o, {} p values for {bh} x {t} x {hd}",
        d_o.len(),
        p.len()
    );
    let mut dq = vec![0f32; bh * th];
    let mut dk = vec![0f32; bh * th];
    let mut dv = vec![0f32; bh * th];
    if bh == 0 || t == 0 || hd == 0 {
        return (dq, dk, dv);
    }
    dq.par_chunks_mut(th)
        .zip(dk.par_chunks_mut(th))
        .zip(dv.par_chunks_mut(th))
        .enumerate()
        .with_min_len(heads_per_task(t, hd))
        .for_each_init(
            || Scratch {
                a: Panels::empty(),
                b: Panels::empty(),
                ds: vec![0f32; tt],
                tr: vec![0f32; tt],
            },
            |s, (h, ((dq, dk), dv))| {
                let head = h * th..(h + 1) * th;
                let (d_o, q, k, v) = (
                    &d_o[head.clone()],
                    &q[head.clone()],
                    &k[head.clone()],
                    &v[head],
                );
                let p = &p[h * tt..(h + 1) * tt];
                // dp = d_o · vᵀ.
                s.a.repack(v, hd, t, (1, hd));
                s.a.product(d_o, t, &mut s.ds);
                // The softmax's gradient, row by row over dp in place.
                wide(
                    #[inline(always)]
                    || {
                        for (g, y) in s.ds.chunks_exact_mut(t).zip(p.chunks_exact(t)) {
                            let dot = dot(g, y);
                            for (g, y) in g.iter_mut().zip(y) {
                                *g = y * (*g - dot);
                            }
                        }
                    },
                );
                // dv = pᵀ · d_o: the kernel wants its left factor row-major, and a t × t
                // transpose costs little beside a t × t × hd product.
                transpose(p, t, &mut s.tr);
                s.b.repack(d_o, t, hd, (hd, 1));
                s.b.product(&s.tr, t, dv);
                // dq = ds · k.
                s.a.repack(k, t, hd, (hd, 1));
                s.a.product(&s.ds, t, dq);
                // dk = dsᵀ · q.
                transpose(&s.ds, t, &mut s.tr);
                s.b.repack(q, t, hd, (hd, 1));
                s.b.product(&s.tr, t, dk);
            },
        );
    (dq, dk, dv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{CpuStorage, Device, InplaceOp1, Layout, Tensor, Var, D};
    use std::time::Instant;

    /// Values in [-scale, scale) from a small xorshift generator.
    fn values(len: usize, mut state: u64, scale: f32) -> Vec<f32> {
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                scale * ((state >> 40) as f32 / (1u64 << 23) as f32 - 1.0)
            })
            .collect()
    }

    fn tensor(v: &[f32], bh: usize, rows: usize, cols: usize) -> Tensor {
        Tensor::from_slice(v, (bh, rows, cols), &Device::Cpu).unwrap()
    }

    fn flat(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    /// A row's softmax as the op ran it before this module (one running maximum and sum).
    #[inline(always)]
    fn old_softmax_row(row: &mut [f32]) {
        let mx = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let mut sum = 0.0;
        for e in row.iter_mut() {
            *e = crate::bilstm::fast_exp(*e - mx);
            sum += *e;
        }
        let inv = 1.0 / sum;
        for e in row.iter_mut() {
            *e *= inv;
        }
    }

    /// The softmax over rows as the op ran it before this module (in place, on a candle
    /// tensor).
    struct SoftmaxRows {
        width: usize,
    }

    impl InplaceOp1 for SoftmaxRows {
        fn name(&self) -> &'static str {
            "test-softmax"
        }

        fn cpu_fwd(&self, storage: &mut CpuStorage, _: &Layout) -> candle_core::Result<()> {
            let CpuStorage::F32(p) = storage else {
                unreachable!("f32 scores")
            };
            p.par_chunks_mut(self.width)
                .with_min_len(64)
                .for_each(|row| {
                    wide(
                        #[inline(always)]
                        || old_softmax_row(row),
                    )
                });
            Ok(())
        }
    }

    /// The batched product the op ran before this module: candle's matmul on the batch split
    /// over the rayon threads.
    fn par_bmm(a: &Tensor, b: &Tensor) -> Tensor {
        let n = a.dim(0).unwrap();
        let parts = rayon::current_num_threads().min(n);
        if parts <= 1 {
            return a.matmul(b).unwrap();
        }
        let chunk = n.div_ceil(parts);
        let outs: Vec<Tensor> = (0..n.div_ceil(chunk))
            .into_par_iter()
            .map(|i| {
                let (start, len) = (i * chunk, chunk.min(n - i * chunk));
                a.narrow(0, start, len)
                    .unwrap()
                    .matmul(&b.narrow(0, start, len).unwrap())
                    .unwrap()
            })
            .collect();
        Tensor::cat(&outs, 0).unwrap()
    }

    /// The path this module replaced, as tensors, as the op ran it.
    fn old_forward(q: &Tensor, k: &Tensor, v: &Tensor) -> (Tensor, Tensor) {
        let p = par_bmm(q, &k.t().unwrap());
        let t = p.dim(2).unwrap();
        p.inplace_op1(&SoftmaxRows { width: t }).unwrap();
        let o = par_bmm(&p, v);
        (p, o)
    }

    fn old_backward(
        d_o: &Tensor,
        p: &Tensor,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
    ) -> (Tensor, Tensor, Tensor) {
        let t = p.dim(2).unwrap();
        let dp = par_bmm(d_o, &v.t().unwrap());
        let dv = par_bmm(&p.t().unwrap(), d_o);
        let (dpv, pv) = (flat(&dp), flat(p));
        let mut ds = vec![0f32; dpv.len()];
        ds.par_chunks_mut(t)
            .zip(dpv.par_chunks(t).zip(pv.par_chunks(t)))
            .with_min_len(64)
            .for_each(|(o, (g, y))| {
                let dot: f32 = g.iter().zip(y).map(|(a, b)| a * b).sum();
                for i in 0..o.len() {
                    o[i] = y[i] * (g[i] - dot);
                }
            });
        let ds = Tensor::from_vec(ds, p.shape(), &Device::Cpu).unwrap();
        let dq = par_bmm(&ds, k);
        let dk = par_bmm(&ds.t().unwrap(), q);
        (dq, dk, dv)
    }

    /// `got` against `want` to 1e-5 of `want`'s largest magnitude.
    fn close(what: &str, got: &[f32], want: &[f32]) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        let scale = want.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-30);
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-5 * scale,
                "{what}[{i}] = {g}, want {w} (scale {scale})"
            );
        }
    }

    /// The inputs of one shape: q already scaled by 1/√hd as the op scales it.
    fn inputs(bh: usize, t: usize, hd: usize) -> [Vec<f32>; 4] {
        let n = bh * t * hd;
        let seed = (bh * 1000 + t * 10 + hd) as u64;
        let sq = 3.0 / (hd as f32).sqrt();
        [
            values(n, seed + 1, sq),
            values(n, seed + 2, 1.0),
            values(n, seed + 3, 1.0),
            values(n, seed + 4, 1.0),
        ]
    }

    const SHAPES: [(usize, usize, usize); 6] = [
        (1, 64, 128),
        (3, 64, 128),
        (8, 64, 128),
        (1, 7, 5),
        (5, 7, 5),
        (2, 19, 33),
    ];

    /// Several heads per window: `p` as one head at a time gives it, `o` the same values with
    /// each window's heads side by side in its rows.
    #[test]
    fn rows_layout_is_the_heads_side_by_side() {
        for (windows, heads, t, hd) in [(3, 4, 64, 128), (2, 3, 7, 5)] {
            let bh = windows * heads;
            let [q, k, v, _] = inputs(bh, t, hd);
            let (p1, o1) = core_forward(&q, &k, &v, bh, t, hd);
            let (p, o) = core_forward_rows(&q, &k, &v, (windows, heads), t, hd);
            assert_eq!(p, p1);
            let dim = heads * hd;
            for w in 0..windows {
                for hh in 0..heads {
                    for i in 0..t {
                        let row = (w * t + i) * dim + hh * hd;
                        let src = ((w * heads + hh) * t + i) * hd;
                        assert_eq!(o[row..row + hd], o1[src..src + hd], "window {w} head {hh}");
                    }
                }
            }
        }
    }

    /// Forward and backward against the path they replaced, at the default shape and at
    /// shapes that leave panels and row blocks short.
    #[test]
    fn core_is_the_batched_matmul_path() {
        for (bh, t, hd) in SHAPES {
            let [q, k, v, d_o] = inputs(bh, t, hd);
            let (p, o) = core_forward(&q, &k, &v, bh, t, hd);
            let (qt, kt, vt) = (
                tensor(&q, bh, t, hd),
                tensor(&k, bh, t, hd),
                tensor(&v, bh, t, hd),
            );
            let (pr, or) = old_forward(&qt, &kt, &vt);
            let shape = format!("bh {bh} t {t} hd {hd}");
            close(&format!("p, {shape}"), &p, &flat(&pr));
            close(&format!("o, {shape}"), &o, &flat(&or));
            let (dq, dk, dv) = core_backward(&d_o, &p, &q, &k, &v, bh, t, hd);
            let (dqr, dkr, dvr) = old_backward(&tensor(&d_o, bh, t, hd), &pr, &qt, &kt, &vt);
            close(&format!("dq, {shape}"), &dq, &flat(&dqr));
            close(&format!("dk, {shape}"), &dk, &flat(&dkr));
            close(&format!("dv, {shape}"), &dv, &flat(&dvr));
        }
    }

    /// The backward pass against candle's autograd through its own softmax (true exp): the
    /// gradient of `sum(o ∘ d_o)` with respect to q, k, v, with no formula shared.
    #[test]
    fn core_backward_is_autograd() {
        for (bh, t, hd) in [(3, 64, 128), (2, 7, 5)] {
            let [q, k, v, d_o] = inputs(bh, t, hd);
            let (p, _) = core_forward(&q, &k, &v, bh, t, hd);
            let (dq, dk, dv) = core_backward(&d_o, &p, &q, &k, &v, bh, t, hd);
            let var = |x: &[f32]| Var::from_tensor(&tensor(x, bh, t, hd)).unwrap();
            let (qv, kv, vv) = (var(&q), var(&k), var(&v));
            let s = qv.matmul(&kv.t().unwrap()).unwrap();
            let pr = candle_nn::ops::softmax(&s, D::Minus1).unwrap();
            let o = pr.matmul(&vv).unwrap();
            let loss = (o * tensor(&d_o, bh, t, hd)).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            let g = |x: &Var| flat(grads.get(x.as_tensor()).unwrap());
            close(&format!("dq, t {t}"), &dq, &g(&qv));
            close(&format!("dk, t {t}"), &dk, &g(&kv));
            close(&format!("dv, t {t}"), &dv, &g(&vv));
        }
    }

    /// The result does not depend on how the heads fall to threads (training repeats bit for
    /// bit), nor on being run inside a rayon task.
    #[test]
    fn core_bits_do_not_depend_on_threads() {
        let (bh, t, hd) = (12, 64, 128);
        let [q, k, v, d_o] = inputs(bh, t, hd);
        let run = || {
            let (p, o) = core_forward(&q, &k, &v, bh, t, hd);
            let (dq, dk, dv) = core_backward(&d_o, &p, &q, &k, &v, bh, t, hd);
            [p, o, dq, dk, dv].map(|x| x.iter().map(|f| f.to_bits()).collect::<Vec<_>>())
        };
        let pool = |n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
        };
        let one = pool(1).install(run);
        let three = pool(3).install(run);
        let nested = pool(2).install(|| rayon::join(run, run));
        assert!(one == three && one == nested.0 && one == nested.1);
    }

    /// Milliseconds per call, the fastest of `reps` after one warm-up call.
    fn best_ms(reps: usize, mut f: impl FnMut()) -> f64 {
        f();
        (0..reps)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64() * 1e3
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// The core against the path it replaced at a batch of 21 windows × 4 heads, at one thread
    /// and two.
    /// `cargo test -p mab-model --profile test-release attention_core_timing -- --ignored
    /// --nocapture`
    #[test]
    #[ignore]
    fn attention_core_timing() {
        let (bh, t, hd) = (84, 64, 128);
        let [q, k, v, d_o] = inputs(bh, t, hd);
        let (qt, kt, vt, dot) = (
            tensor(&q, bh, t, hd),
            tensor(&k, bh, t, hd),
            tensor(&v, bh, t, hd),
            tensor(&d_o, bh, t, hd),
        );
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let reps = 30;
                let (p, _) = core_forward(&q, &k, &v, bh, t, hd);
                let (pr, _) = old_forward(&qt, &kt, &vt);
                let fwd_old = best_ms(reps, || drop(old_forward(&qt, &kt, &vt)));
                let fwd_new = best_ms(reps, || drop(core_forward(&q, &k, &v, bh, t, hd)));
                let bwd_old = best_ms(reps, || drop(old_backward(&dot, &pr, &qt, &kt, &vt)));
                let bwd_new = best_ms(reps, || {
                    drop(core_backward(&d_o, &p, &q, &k, &v, bh, t, hd))
                });
                let gflop =
                    |ms: f64, products: f64| products * 2.0 * (bh * t * t * hd) as f64 / ms / 1e6;
                println!(
                    "attention core, bh {bh} t {t} hd {hd}, {threads} thread(s): forward \
                     {fwd_old:.2} ms -> {fwd_new:.2} ms ({:.1} -> {:.1} GFLOP/s), backward \
                     {bwd_old:.2} ms -> {bwd_new:.2} ms ({:.1} -> {:.1} GFLOP/s)",
                    gflop(fwd_old, 2.0),
                    gflop(fwd_new, 2.0),
                    gflop(bwd_old, 4.0),
                    gflop(bwd_new, 4.0),
                );
            });
        }
    }
}
