//! Bidirectional LSTM, `(B, T, I) -> (B, T, 2H)`: the forward direction's hidden state in the
//! first `H` channels, the backward direction's (run from the last frame to the first, then put
//! back in frame order) in the last `H`. Gates are stacked i, f, g, o as in PyTorch, with two
//! biases per direction (`b_ih`, `b_hh`) so weights map one to one onto `nn.LSTM`.
//!
//! Two implementations of the same function:
//! - [`BiLstm::forward`], used by the network: the input projection of every frame and both
//!   directions is one matmul, then the recurrence runs inside one candle custom op in plain
//!   Rust over f32 buffers, the two directions on two threads, storing the gates for a
//!   hand-written backward pass (backpropagation through time). Driving candle one step at a
//!   time costs dozens of tiny ops per frame, and its backward grows badly with the sequence.
//! - [`BiLstm::forward_reference`]: the textbook step loop in candle ops, differentiated by
//!   candle's autograd. Slow; kept so tests can check the custom op against it.

use std::sync::{Mutex, MutexGuard};

use crate::simd::{wide, Panels};

use candle_core::{CpuStorage, CustomOp3, Device, Layout, Shape, Tensor};
use candle_nn::VarBuilder;

use crate::error::{Error, Result};

/// The weights of one direction, PyTorch's layout.
#[derive(Clone, Debug)]
pub struct LstmDirection {
    /// `(4H, I)`
    pub w_ih: Tensor,
    /// `(4H, H)`
    pub w_hh: Tensor,
    /// `(4H)`
    pub b_ih: Tensor,
    /// `(4H)`
    pub b_hh: Tensor,
}

impl LstmDirection {
    fn new(input: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(LstmDirection {
            w_ih: vb.get((4 * hidden, input), "w_ih")?,
            w_hh: vb.get((4 * hidden, hidden), "w_hh")?,
            b_ih: vb.get(4 * hidden, "b_ih")?,
            b_hh: vb.get(4 * hidden, "b_hh")?,
        })
    }
}

/// A bidirectional LSTM layer; weights `fwd.{w_ih,w_hh,b_ih,b_hh}` and `bwd.{...}`.
#[derive(Clone, Debug)]
pub struct BiLstm {
    pub fwd: LstmDirection,
    pub bwd: LstmDirection,
    input: usize,
    hidden: usize,
}

impl BiLstm {
    pub fn new(input: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        if input == 0 || hidden == 0 {
            return Err(Error::Config(format!(
                "BiLSTM sizes must be positive (input {input}, hidden {hidden})"
            )));
        }
        Ok(BiLstm {
            fwd: LstmDirection::new(input, hidden, vb.pp("fwd"))?,
            bwd: LstmDirection::new(input, hidden, vb.pp("bwd"))?,
            input,
            hidden,
        })
    }

    /// The same layer cut from the autograd graph (shares storage).
    pub fn detached(&self) -> BiLstm {
        let d = |x: &LstmDirection| LstmDirection {
            w_ih: x.w_ih.detach(),
            w_hh: x.w_hh.detach(),
            b_ih: x.b_ih.detach(),
            b_hh: x.b_hh.detach(),
        };
        BiLstm {
            fwd: d(&self.fwd),
            bwd: d(&self.bwd),
            input: self.input,
            hidden: self.hidden,
        }
    }

    pub fn input_size(&self) -> usize {
        self.input
    }

    pub fn hidden_size(&self) -> usize {
        self.hidden
    }

    fn check_input(&self, x: &Tensor) -> Result<(usize, usize)> {
        let (b, t, i) = x.dims3()?;
        if i != self.input {
            return Err(Error::Shape(format!(
                "BiLSTM expects {} input channels, got {i}",
                self.input
            )));
        }
        if b == 0 || t == 0 {
            return Err(Error::Shape(format!(
                "BiLSTM input is empty ({b} sequences of {t} frames)"
            )));
        }
        Ok((b, t))
    }

    /// `x: (B, T, I) -> (B, T, 2H)` through the custom op (CPU only).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t) = self.check_input(x)?;
        if !x.device().is_cpu() {
            // The recurrence is written for host memory; elsewhere the step loop still works.
            return self.forward_reference(x);
        }
        let h = self.hidden;
        let w_ih = Tensor::cat(&[&self.fwd.w_ih, &self.bwd.w_ih], 0)?;
        let gx = x
            .reshape((b * t, self.input))?
            .matmul(&w_ih.t()?)?
            .reshape((b, t, 8 * h))?;
        let w_hh = Tensor::stack(&[&self.fwd.w_hh, &self.bwd.w_hh], 0)?;
        let bias = Tensor::cat(
            &[
                (&self.fwd.b_ih + &self.fwd.b_hh)?,
                (&self.bwd.b_ih + &self.bwd.b_hh)?,
            ],
            0,
        )?;
        let record = gx.track_op() || w_hh.track_op() || bias.track_op();
        let op = BiLstmOp {
            batch: b,
            time: t,
            hidden: h,
            record,
            saved: SavedTape::new("bilstm"),
        };
        let out = if record {
            gx.apply_op3(&w_hh, &bias, op)?
        } else {
            gx.apply_op3_no_bwd(&w_hh, &bias, &op)?
        };
        Ok(out)
    }

    /// The same function as [`BiLstm::forward`] as a step loop of candle ops.
    pub fn forward_reference(&self, x: &Tensor) -> Result<Tensor> {
        self.check_input(x)?;
        let f = reference_direction(x, &self.fwd, false)?;
        let b = reference_direction(x, &self.bwd, true)?;
        Ok(Tensor::cat(&[f, b], 2)?)
    }
}

fn sigmoid_ops(x: &Tensor) -> candle_core::Result<Tensor> {
    (x.neg()?.exp()? + 1.0)?.recip()
}

fn reference_direction(x: &Tensor, d: &LstmDirection, reverse: bool) -> Result<Tensor> {
    let (b, t, _) = x.dims3()?;
    let h = d.w_hh.dim(1)?;
    let w_ih_t = d.w_ih.t()?;
    let w_hh_t = d.w_hh.t()?;
    let mut hs = Tensor::zeros((b, h), x.dtype(), x.device())?;
    let mut cs = hs.clone();
    let mut outs: Vec<Option<Tensor>> = vec![None; t];
    for s in 0..t {
        let ti = if reverse { t - 1 - s } else { s };
        let xt = x.narrow(1, ti, 1)?.squeeze(1)?.contiguous()?;
        let g = (xt.matmul(&w_ih_t)? + hs.matmul(&w_hh_t)?)?
            .broadcast_add(&d.b_ih)?
            .broadcast_add(&d.b_hh)?;
        let i = sigmoid_ops(&g.narrow(1, 0, h)?)?;
        let f = sigmoid_ops(&g.narrow(1, h, h)?)?;
        let gg = g.narrow(1, 2 * h, h)?.tanh()?;
        let o = sigmoid_ops(&g.narrow(1, 3 * h, h)?)?;
        cs = ((f * &cs)? + (i * gg)?)?;
        hs = (o * cs.tanh()?)?;
        outs[ti] = Some(hs.clone());
    }
    let outs: Vec<Tensor> = outs.into_iter().flatten().collect();
    Ok(Tensor::stack(&outs, 1)?)
}

/// What the forward pass keeps for the backward pass, per direction, `[step][batch][..]` with
/// steps in processing order (step `s` of the backward direction is frame `T − 1 − s`).
pub(crate) struct LstmTape {
    /// Activated gates i, f, g, o: `4H` per row.
    gates: [Vec<f32>; 2],
    /// Cell states: `H` per row.
    cells: [Vec<f32>; 2],
    /// `tanh` of the cell states.
    tanh_c: [Vec<f32>; 2],
    /// Hidden states.
    hidden: [Vec<f32>; 2],
}

/// Shapes of one recurrence.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Dims {
    pub batch: usize,
    pub time: usize,
    pub hidden: usize,
}

/// Where one direction's input projection lives: row `b·T + t` starts at
/// `b·T·stride + t·stride + offset` of `data` (the projection of both directions may share one
/// buffer, or each have its own).
#[derive(Clone, Copy)]
pub(crate) struct Projection<'a> {
    pub data: &'a [f32],
    pub stride: usize,
    pub offset: usize,
}

/// A custom op's f32 input as a slice, without copying; `what` (the op and the input) names it
/// in the error when it is not contiguous.
pub(crate) fn contiguous<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    l.contiguous_offsets()
        .and_then(|(a, b)| data.get(a..b))
        .ok_or_else(|| candle_core::Error::Msg(format!("{what} is not contiguous")))
}

/// What a custom op's forward pass keeps for its backward pass (the BiLSTM's gates, the fused
/// network's tapes), named by the op for its errors.
pub(crate) struct SavedTape<T> {
    op: &'static str,
    slot: Mutex<Option<T>>,
}

/// The recorded tape, locked while the backward pass reads it.
pub(crate) struct Recorded<'a, T>(MutexGuard<'a, Option<T>>);

impl<T> std::ops::Deref for Recorded<'_, T> {
    type Target = T;
    fn deref(&self) -> &T {
        // `SavedTape::recorded` hands out only a slot that holds a tape.
        self.0.as_ref().expect("a recorded tape")
    }
}

impl<T> SavedTape<T> {
    pub(crate) fn new(op: &'static str) -> Self {
        SavedTape {
            op,
            slot: Mutex::new(None),
        }
    }

    /// Keeps `tape` for the backward pass (under a poisoned lock it is dropped, and the
    /// backward pass says so).
    pub(crate) fn keep(&self, tape: T) {
        if let Ok(mut slot) = self.slot.lock() {
            *slot = Some(tape);
        }
    }

    /// The tape the forward pass kept; an error when the lock is poisoned or no forward pass
    /// recorded one.
    pub(crate) fn recorded(&self) -> candle_core::Result<Recorded<'_, T>> {
        let op = self.op;
        let slot = self
            .slot
            .lock()
            .map_err(|_| candle_core::Error::Msg(format!("{op}: saved state poisoned")))?;
        if slot.is_none() {
            return Err(candle_core::Error::Msg(format!(
                "{op}: backward without a recorded forward"
            )));
        }
        Ok(Recorded(slot))
    }
}

/// `e^x` to about 2e-7 relative, in plain arithmetic so the gate loops vectorise (a libm call
/// per element does not); the gates are most of the recurrence's non-matmul time.
#[inline(always)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    // Round x·log2(e) to the nearest integer with the 1.5·2^23 trick (no SSE4.1 round here).
    let shifted = x * std::f32::consts::LOG2_E + MAGIC;
    let n = shifted - MAGIC;
    // ln 2 split in two so r = x − n·ln 2 keeps its low bits.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    // 2^n from the integer already sitting in the low mantissa bits of `shifted` (the same
    // value as `n as i32`): integer adds and a shift vectorise, a saturating float-to-int cast
    // does not.
    let bits = shifted
        .to_bits()
        .wrapping_sub(MAGIC.to_bits())
        .wrapping_add(127);
    p * f32::from_bits(bits << 23)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

#[inline(always)]
fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (fast_exp(2.0 * x) + 1.0)
}

/// Frame index of processing step `s` for direction `dir`.
fn frame_of(dir: usize, s: usize, t: usize) -> usize {
    if dir == 0 {
        s
    } else {
        t - 1 - s
    }
}

/// One direction's buffers, for one thread.
struct DirBufs<'a> {
    gates: &'a mut [f32],
    cells: &'a mut [f32],
    tanh_c: &'a mut [f32],
    hidden: &'a mut [f32],
}

/// Where a step's gates and cells are stored: all steps are kept for training; inference
/// keeps two and alternates, which saves most of the memory (and its zero-filling).
#[derive(Clone, Copy)]
struct Slots {
    now: usize,
    prev: Option<usize>,
}

/// The gates' pre-activations of one step before the recurrent product adds to them:
/// `gx + bias`, into the step's rows `gates` (`batch × 4H`).
#[inline(always)]
fn gate_inputs(d: Dims, dir: usize, s: usize, gx: Projection<'_>, bias: &[f32], gates: &mut [f32]) {
    let g4 = 4 * d.hidden;
    let ti = frame_of(dir, s, d.time);
    for (b, g) in gates.chunks_exact_mut(g4).enumerate() {
        let start = (b * d.time + ti) * gx.stride + gx.offset;
        let gx_row = &gx.data[start..start + g4];
        for ((g, x), bv) in g.iter_mut().zip(gx_row).zip(bias) {
            *g = x + bv;
        }
    }
}

/// One forward step of one direction once its gates' pre-activations are in place
/// ([`gate_inputs`] plus the recurrent product): the nonlinearities, then the cell update
/// (run through [`wide`], so its loops take the CPU's vector width).
#[inline(always)]
fn forward_step(d: Dims, s: usize, slots: Slots, buf: DirBufs<'_>) {
    let (batch, h) = (d.batch, d.hidden);
    let g4 = 4 * h;
    let zeros = vec![0f32; h];
    for b in 0..batch {
        let row = (slots.now * batch + b) * g4;
        let g = &mut buf.gates[row..row + g4];
        for v in &mut g[..2 * h] {
            *v = sigmoid(*v);
        }
        for v in &mut g[2 * h..3 * h] {
            *v = tanh(*v);
        }
        for v in &mut g[3 * h..] {
            *v = sigmoid(*v);
        }
        let now = (slots.now * batch + b) * h;
        let (c_prev, c_now): (&[f32], &mut [f32]) = match slots.prev {
            None => (&zeros, &mut buf.cells[now..now + h]),
            Some(p) => {
                let prev = (p * batch + b) * h;
                if prev < now {
                    let (lo, hi) = buf.cells.split_at_mut(now);
                    (&lo[prev..prev + h], &mut hi[..h])
                } else {
                    let (lo, hi) = buf.cells.split_at_mut(prev);
                    (&hi[..h], &mut lo[now..now + h])
                }
            }
        };
        let tc = &mut buf.tanh_c[now..now + h];
        let hrow = (s * batch + b) * h;
        let hs = &mut buf.hidden[hrow..hrow + h];
        let (gi, rest) = g.split_at(h);
        let (gf, rest) = rest.split_at(h);
        let (gg, go) = rest.split_at(h);
        for k in 0..h {
            let c = gf[k] * c_prev[k] + gi[k] * gg[k];
            c_now[k] = c;
            tc[k] = tanh(c);
            hs[k] = go[k] * tc[k];
        }
    }
}

/// One backward step of one direction: from `dh` (output gradient plus the recurrent part) and
/// the carried `dc`, the gradient of the gate pre-activations (into `dgates`) and the new `dc`
/// (run through [`wide`], as the forward step).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn backward_step(
    d: Dims,
    dir: usize,
    s: usize,
    grad_out: &[f32],
    dh_rec: &[f32],
    dc: &mut [f32],
    saved: (&[f32], &[f32], &[f32]),
    dgates: &mut [f32],
) {
    let (batch, time, h) = (d.batch, d.time, d.hidden);
    let g4 = 4 * h;
    let (gates, cells, tanh_c) = saved;
    let ti = frame_of(dir, s, time);
    for b in 0..batch {
        let row = (s * batch + b) * g4;
        let g = &gates[row..row + g4];
        let dg = &mut dgates[row..row + g4];
        let go = &grad_out[(b * time + ti) * 2 * h + dir * h..][..h];
        let hrow = (s * batch + b) * h;
        let tc = &tanh_c[hrow..hrow + h];
        for k in 0..h {
            let dh = go[k] + dh_rec[b * h + k];
            let (i, f, gg, o) = (g[k], g[h + k], g[2 * h + k], g[3 * h + k]);
            let c_prev = if s == 0 {
                0.0
            } else {
                cells[((s - 1) * batch + b) * h + k]
            };
            let dcv = dc[b * h + k] + dh * o * (1.0 - tc[k] * tc[k]);
            dg[k] = dcv * gg * i * (1.0 - i);
            dg[h + k] = dcv * c_prev * f * (1.0 - f);
            dg[2 * h + k] = dcv * i * (1.0 - gg * gg);
            dg[3 * h + k] = dh * tc[k] * o * (1.0 - o);
            dc[b * h + k] = dcv * f;
        }
    }
}

/// The recurrent weights `w_hh` (`4H × H`, row-major, one per direction) packed for the forward
/// steps' products `h · W_hhᵀ`.
pub(crate) fn forward_panels(w_hh: [&[f32]; 2], h: usize) -> [Panels; 2] {
    w_hh.map(|w| Panels::pack(w, h, 4 * h, (1, h)))
}

/// The same weights packed for the backward steps' products `dgates · W_hh`.
pub(crate) fn backward_panels(w_hh: [&[f32]; 2], h: usize) -> [Panels; 2] {
    w_hh.map(|w| Panels::pack(w, 4 * h, h, (h, 1)))
}

/// The recurrence of both directions over precomputed input projections. `bias[dir]` is the
/// sum of both biases (`4H`), `whh` the recurrent weights as [`forward_panels`]. Returns the
/// output `(B·T, 2H)` (row `b·T + t`) and, when `record`, what the backward pass needs.
pub(crate) fn lstm_forward(
    d: Dims,
    gx: [Projection<'_>; 2],
    bias: [&[f32]; 2],
    whh: &[Panels; 2],
    record: bool,
) -> candle_core::Result<(Vec<f32>, Option<LstmTape>)> {
    let (bsz, t, h) = (d.batch, d.time, d.hidden);
    let g4 = 4 * h;
    for (dir, p) in gx.iter().enumerate() {
        let need = (bsz * t - 1) * p.stride + p.offset + g4;
        if p.data.len() < need || bias[dir].len() != g4 {
            return Err(candle_core::Error::Msg(format!(
                "bilstm: direction {dir}: input projection of {} values or bias of {} do not fit \
                 B={bsz} T={t} H={h}",
                p.data.len(),
                bias[dir].len()
            )));
        }
    }
    let kept = if record { t } else { t.min(2) };
    let alloc = |steps: usize, w: usize| [vec![0f32; steps * bsz * w], vec![0f32; steps * bsz * w]];
    let mut gates = alloc(kept, g4);
    let mut cells = alloc(kept, h);
    let mut tanh_c = alloc(kept, h);
    let mut hidden = alloc(t, h);
    // Each direction runs its whole recurrence on its own thread: one hand-over per call
    // instead of one per step (which, at two threads, cost more than the steps' gate work).
    let run_dir = |dir: usize,
                   gates: &mut [f32],
                   cells: &mut [f32],
                   tanh_c: &mut [f32],
                   hidden: &mut [f32]|
     -> candle_core::Result<()> {
        for s in 0..t {
            let slots = if record {
                Slots {
                    now: s,
                    prev: s.checked_sub(1),
                }
            } else {
                Slots {
                    now: s % 2,
                    prev: (s > 0).then_some((s + 1) % 2),
                }
            };
            let step = &mut gates[slots.now * bsz * g4..(slots.now + 1) * bsz * g4];
            let (gx, bias) = (gx[dir], bias[dir]);
            wide(
                #[inline(always)]
                || gate_inputs(d, dir, s, gx, bias, step),
            );
            if s > 0 {
                let hprev = &hidden[(s - 1) * bsz * h..s * bsz * h];
                whh[dir].product_add(hprev, bsz, step);
            }
            let buf = DirBufs {
                gates: &mut *gates,
                cells: &mut *cells,
                tanh_c: &mut *tanh_c,
                hidden: &mut *hidden,
            };
            wide(
                #[inline(always)]
                || forward_step(d, s, slots, buf),
            );
        }
        Ok(())
    };
    {
        let [g0, g1] = &mut gates;
        let [c0, c1] = &mut cells;
        let [t0, t1] = &mut tanh_c;
        let [h0, h1] = &mut hidden;
        let (r0, r1) = rayon::join(|| run_dir(0, g0, c0, t0, h0), || run_dir(1, g1, c1, t1, h1));
        r0?;
        r1?;
    }
    let mut out = vec![0f32; bsz * t * 2 * h];
    for (dir, hs) in hidden.iter().enumerate() {
        for s in 0..t {
            let ti = frame_of(dir, s, t);
            for b in 0..bsz {
                let src = (s * bsz + b) * h;
                let dst = (b * t + ti) * 2 * h + dir * h;
                out[dst..dst + h].copy_from_slice(&hs[src..src + h]);
            }
        }
    }
    let tape = record.then_some(LstmTape {
        gates,
        cells,
        tanh_c,
        hidden,
    });
    Ok((out, tape))
}

/// Per direction: gradient of the input projection and of the bias; then of `w_hh (2, 4H, H)`.
pub(crate) type LstmGrads = ([Vec<f32>; 2], [Vec<f32>; 2], Tensor);

/// Backpropagation through time. `grad_out (B·T, 2H)`, `whh` as [`backward_panels`]. Returns the gradient
/// of each direction's input projection (`(B·T, 4H)`, row `b·T + t`), of its bias (`4H`), and
/// of the recurrent weights `(2, 4H, H)`.
pub(crate) fn lstm_backward(
    d: Dims,
    tape: &LstmTape,
    grad_out: &[f32],
    whh: &[Panels; 2],
) -> candle_core::Result<LstmGrads> {
    let (bsz, t, h) = (d.batch, d.time, d.hidden);
    let g4 = 4 * h;
    if grad_out.len() != bsz * t * 2 * h {
        return Err(candle_core::Error::Msg(format!(
            "bilstm: output gradient of {} values for B={bsz} T={t} H={h}",
            grad_out.len()
        )));
    }
    let mut dgates = [vec![0f32; t * bsz * g4], vec![0f32; t * bsz * g4]];
    let mut dh_rec = vec![0f32; 2 * bsz * h];
    let mut dc = vec![0f32; 2 * bsz * h];
    for s in (0..t).rev() {
        let [dg0, dg1] = &mut dgates;
        let (dc0, dc1) = dc.split_at_mut(bsz * h);
        let (dh0, dh1) = dh_rec.split_at(bsz * h);
        let sv = |dir: usize| {
            (
                &tape.gates[dir][..],
                &tape.cells[dir][..],
                &tape.tanh_c[dir][..],
            )
        };
        rayon::join(
            || {
                wide(
                    #[inline(always)]
                    || backward_step(d, 0, s, grad_out, dh0, dc0, sv(0), dg0),
                )
            },
            || {
                wide(
                    #[inline(always)]
                    || backward_step(d, 1, s, grad_out, dh1, dc1, sv(1), dg1),
                )
            },
        );
        if s > 0 {
            for (dir, (dg, dh)) in dgates
                .iter()
                .zip(dh_rec.chunks_exact_mut(bsz * h))
                .enumerate()
            {
                let step = &dg[s * bsz * g4..(s + 1) * bsz * g4];
                whh[dir].product(step, bsz, dh);
            }
        }
    }
    let mut dgx = [vec![0f32; bsz * t * g4], vec![0f32; bsz * t * g4]];
    let mut dbias = [vec![0f32; g4], vec![0f32; g4]];
    for dir in 0..2 {
        let db = &mut dbias[dir];
        for s in 0..t {
            let ti = frame_of(dir, s, t);
            for b in 0..bsz {
                let src = (s * bsz + b) * g4;
                let row = &dgates[dir][src..src + g4];
                let dst = (b * t + ti) * g4;
                dgx[dir][dst..dst + g4].copy_from_slice(row);
                for (a, v) in db.iter_mut().zip(row) {
                    *a += v;
                }
            }
        }
    }
    // The recurrent weight's gradient is one large product per direction:
    // sum over steps of dgates_sᵀ h_{s−1}.
    let mut dwhh = Vec::with_capacity(2);
    for (dir, dg) in dgates.into_iter().enumerate() {
        let mut hprev = vec![0f32; t * bsz * h];
        hprev[bsz * h..].copy_from_slice(&tape.hidden[dir][..(t - 1) * bsz * h]);
        let dg_t = Tensor::from_vec(dg, (t * bsz, g4), &Device::Cpu)?;
        let hp = Tensor::from_vec(hprev, (t * bsz, h), &Device::Cpu)?;
        dwhh.push(dg_t.t()?.matmul(&hp)?);
    }
    Ok((dgx, dbias, Tensor::stack(&dwhh, 0)?))
}

/// The recurrence as a candle op. Inputs: `gx (B, T, 8H)` the input projection without bias
/// (forward direction's gates in the first `4H`), `w_hh (2, 4H, H)`, `bias (8H)` the sum of both
/// biases per direction. Output `(B, T, 2H)`.
struct BiLstmOp {
    batch: usize,
    time: usize,
    hidden: usize,
    record: bool,
    saved: SavedTape<LstmTape>,
}

impl BiLstmOp {
    fn dims(&self) -> Dims {
        Dims {
            batch: self.batch,
            time: self.time,
            hidden: self.hidden,
        }
    }
}

impl CustomOp3 for BiLstmOp {
    fn name(&self) -> &'static str {
        "mab-bilstm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.dims();
        let (bsz, t, h) = (d.batch, d.time, d.hidden);
        let g4 = 4 * h;
        let gx = contiguous(s1, l1, "bilstm: gx")?;
        let whh = contiguous(s2, l2, "bilstm: w_hh")?;
        let bias = contiguous(s3, l3, "bilstm: bias")?;
        if gx.len() != bsz * t * 2 * g4 || whh.len() != 2 * g4 * h || bias.len() != 2 * g4 {
            return Err(candle_core::Error::Msg(format!(
                "bilstm: buffer sizes {}, {}, {} do not fit B={bsz} T={t} H={h}",
                gx.len(),
                whh.len(),
                bias.len()
            )));
        }
        let (w0, w1) = whh.split_at(g4 * h);
        let panels = forward_panels([w0, w1], h);
        let proj = |offset| Projection {
            data: gx,
            stride: 2 * g4,
            offset,
        };
        let (b0, b1) = bias.split_at(g4);
        let (out, tape) = lstm_forward(d, [proj(0), proj(g4)], [b0, b1], &panels, self.record)?;
        if let Some(tape) = tape {
            self.saved.keep(tape);
        }
        Ok((CpuStorage::F32(out), Shape::from((bsz, t, 2 * h))))
    }

    fn bwd(
        &self,
        _gx: &Tensor,
        w_hh: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims();
        let (bsz, t, h) = (d.batch, d.time, d.hidden);
        let g4 = 4 * h;
        let tape = self.saved.recorded()?;
        let grad_out = grad_res
            .to_device(&Device::Cpu)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let whh = w_hh
            .detach()
            .to_device(&Device::Cpu)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let (w0, w1) = whh.split_at(g4 * h);
        let (dgx, dbias, dwhh) = lstm_backward(d, &tape, &grad_out, &backward_panels([w0, w1], h))?;
        // Interleave the directions back into the op's input layout.
        let mut both = vec![0f32; bsz * t * 2 * g4];
        for (r, row) in both.chunks_exact_mut(2 * g4).enumerate() {
            row[..g4].copy_from_slice(&dgx[0][r * g4..(r + 1) * g4]);
            row[g4..].copy_from_slice(&dgx[1][r * g4..(r + 1) * g4]);
        }
        let dev = w_hh.device();
        let [db0, db1] = dbias;
        let dbias: Vec<f32> = db0.into_iter().chain(db1).collect();
        Ok((
            Some(Tensor::from_vec(both, (bsz, t, 2 * g4), dev)?),
            Some(dwhh.to_device(dev)?),
            Some(Tensor::from_vec(dbias, 2 * g4, dev)?),
        ))
    }
}
