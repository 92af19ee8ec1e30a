//! The MAB network (Zhu, Zhang, Xiao, "Attention-Based Recurrent Autoencoder for Motion Capture
//! Denoising"): an encoder of fully connected layers, multi-head self-attention over the window
//! with position information, a bidirectional LSTM, and a decoder mirroring the encoder.
//!
//! ```text
//! [x | mask] (B, T, 2C) ─ encoder.fc0..fc2 (act) ─ + sinusoidal positions ─ attention (+ residual)
//!   ─ bilstm (B, T, 2H) ─ dropout (training) ─ decoder.fc0..fc1 (act) ─ decoder.fc2 ─ pred (B, T, C)
//! out = mask·x + (1 − mask)·pred
//! ```
//!
//! Departures from the paper, and choices it leaves open, are listed in [`crate::config`]: the
//! mask as extra input channels, LeakyReLU, sinusoidal positions, a residual round the
//! attention, dropout on the BiLSTM's output. Observed entries are copied through exactly.
//!
//! Two implementations of the same function: [`Mab::forward`] runs the whole network as one
//! candle custom op with a hand-written backward pass (matmuls through candle's gemm, everything
//! between them fused into single passes), because candle's autograd spends most of a training
//! step on per-node zero-filled gradient buffers and page faults; [`Mab::forward_reference`]
//! builds it from candle ops and lets candle differentiate it. Tests hold the two together
//! (outputs to 1e-5, every gradient to 1e-4 relative) and the reference against numbers from an
//! independent NumPy implementation.
//!
//! Who validates: [`Mab::forward`] trusts its input (shapes are checked, values are not);
//! [`Mab::forward_checked`] rejects non-finite observed values and masks other than 0/1, and
//! ignores whatever lies under the mask.
//!
//! Initialisation and dropout draw from [`DropoutRng`], a seeded generator of our own, because
//! candle's CPU generator cannot be seeded and training must be reproducible; a training step
//! repeats bit for bit (no reduction depends on how rayon splits work). [`Adam`] is plain Adam in
//! one pass per tensor. For inference call [`Mab::detached`] once: its forward records no graph.

use std::sync::Mutex;

use candle_core::{
    CpuStorage, CustomOp3, DType, Device, InplaceOp1, Layout, Shape, Storage, Tensor,
};
use candle_nn::{VarBuilder, VarMap};
use mab_motion::masks::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::attention::SelfAttention;
use crate::bilstm::{
    fast_exp, lstm_backward, lstm_forward, BiLstm, Dims, LstmDirection, LstmTape, Projection,
};
// Lives in config (it needs no tensors, so the candle-free model-file decoder uses it too).
pub use crate::config::expected_shapes;
use crate::config::{Activation, Config, PositionEncoding};
use crate::error::{Error, Result};
use crate::profile::Marks;

pub use crate::dense::Dense;

fn activate(x: &Tensor, act: Activation) -> Result<Tensor> {
    Ok(match act {
        Activation::Relu => x.relu()?,
        Activation::LeakyRelu { slope } if (0.0..=1.0).contains(&slope) => {
            x.maximum(&(x * slope as f64)?)?
        }
        Activation::LeakyRelu { slope } => candle_nn::ops::leaky_relu(x, slope as f64)?,
        Activation::Tanh => x.tanh()?,
    })
}

/// Sinusoidal position encodings `(T, D)`: `sin(t / 10000^(2i/D))` in channel `2i`, `cos` in
/// `2i + 1`.
pub fn sinusoidal_positions(t: usize, dim: usize, scale: f32, device: &Device) -> Result<Tensor> {
    Ok(Tensor::from_vec(
        sinusoidal_values(t, dim, scale),
        (t, dim),
        device,
    )?)
}

fn sinusoidal_values(t: usize, dim: usize, scale: f32) -> Vec<f32> {
    let mut pe = vec![0f32; t * dim];
    for (ti, row) in pe.chunks_exact_mut(dim).enumerate() {
        for i in 0..dim / 2 {
            let freq = (10000f64).powf(-((2 * i) as f64) / dim as f64);
            let a = ti as f64 * freq;
            row[2 * i] = a.sin() as f32 * scale;
            row[2 * i + 1] = a.cos() as f32 * scale;
        }
    }
    pe
}

/// The seedable generator for initialisation and dropout masks: mab-motion's xoshiro256**
/// (seeded through SplitMix64), whose state can be saved and restored so an interrupted
/// training run resumes with the same masks.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
#[serde(from = "DropoutState", into = "DropoutState")]
pub struct DropoutRng {
    rng: Rng,
}

/// How a [`DropoutRng`] is written into checkpoints.
#[derive(Serialize, Deserialize)]
struct DropoutState {
    state: [u64; 4],
}

impl From<DropoutState> for DropoutRng {
    fn from(s: DropoutState) -> Self {
        DropoutRng::from_state(s.state)
    }
}

impl From<DropoutRng> for DropoutState {
    fn from(r: DropoutRng) -> Self {
        DropoutState { state: r.state() }
    }
}

impl DropoutRng {
    pub fn new(seed: u64) -> Self {
        DropoutRng {
            rng: Rng::new(seed),
        }
    }

    /// The generator's full state (for checkpoints).
    pub fn state(&self) -> [u64; 4] {
        self.rng.state()
    }

    pub fn from_state(state: [u64; 4]) -> Self {
        DropoutRng {
            rng: Rng::from_state(state),
        }
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.rng.next_u64()
    }

    /// Uniform in `[0, 1)` with 24 bits of resolution.
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// An inverted-dropout mask: each entry `1 / (1 − p)` with probability `1 − p`, else 0.
    pub fn dropout_mask(&mut self, shape: &[usize], p: f32, device: &Device) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        Ok(Tensor::from_vec(self.dropout_values(n, p), shape, device)?)
    }

    /// The values of [`DropoutRng::dropout_mask`], flat.
    pub fn dropout_values(&mut self, n: usize, p: f32) -> Vec<f32> {
        let keep = 1.0 / (1.0 - p);
        // Two draws per u64: 32 bits each are plenty for a Bernoulli trial.
        let threshold = (p as f64 * 4_294_967_296.0) as u64;
        let mut v = Vec::with_capacity(n);
        while v.len() < n {
            let r = self.next_u64();
            for half in [r & 0xFFFF_FFFF, r >> 32] {
                if v.len() < n {
                    v.push(if half >= threshold { keep } else { 0.0 });
                }
            }
        }
        v
    }
}

/// Adam (Kingma & Ba) with no weight decay, the same update as `candle_nn::AdamW` with
/// `weight_decay: 0.0`, done in one pass per tensor instead of a dozen candle ops (which
/// spent about a tenth of a training step). Moments are kept on the host.
pub struct Adam {
    vars: Vec<candle_core::Var>,
    /// First and second moment per variable, in the order given to [`Adam::new`].
    pub m: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
    /// Steps taken (for the bias correction).
    pub step: u64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Per variable, in order: the norms of the last step (all zero for a variable that had
    /// no gradient), for the training log.
    pub last: Vec<StepNorms>,
    /// Scale the gradients down to this global L2 norm when they exceed it (`None`: never).
    pub max_grad_norm: Option<f64>,
    /// The global gradient norm of the last step, before clipping (0 without clipping).
    pub last_global_norm: f64,
}

/// L2 norms of one variable's gradient, its update and its weights after the update.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepNorms {
    pub grad: f64,
    pub update: f64,
    pub weight: f64,
}

impl Adam {
    /// Betas 0.9 and 0.999, epsilon 1e-8 (candle's and PyTorch's defaults).
    pub fn new(vars: Vec<candle_core::Var>, lr: f64) -> Self {
        let m = vars.iter().map(|v| vec![0f32; v.elem_count()]).collect();
        let v = vars.iter().map(|v| vec![0f32; v.elem_count()]).collect();
        Adam {
            vars,
            m,
            v,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            last: Vec::new(),
            max_grad_norm: None,
            last_global_norm: 0.0,
        }
    }

    pub fn vars(&self) -> &[candle_core::Var] {
        &self.vars
    }

    /// One update from the gradients of a backward pass; variables without a gradient are
    /// left alone (their moments too).
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore) -> Result<()> {
        let mut marks = Marks::start();
        self.step += 1;
        let t = self.step.min(i32::MAX as u64) as i32;
        let scale_m = (1.0 / (1.0 - self.beta1.powi(t))) as f32;
        let scale_v = (1.0 / (1.0 - self.beta2.powi(t))) as f32;
        // Constants rounded from f64 once, as candle does.
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let (c1, c2) = ((1.0 - self.beta1) as f32, (1.0 - self.beta2) as f32);
        let (lr, eps) = (self.lr as f32, self.eps as f32);
        // Gradient clipping by the global norm over every variable.
        let mut clip = 1f32;
        if let Some(max) = self.max_grad_norm {
            let mut sq = 0f64;
            for var in &self.vars {
                if let Some(g) = grads.get(var.as_tensor()) {
                    sq += g
                        .to_dtype(DType::F64)?
                        .sqr()?
                        .sum_all()?
                        .to_scalar::<f64>()?;
                }
            }
            let norm = sq.sqrt();
            self.last_global_norm = norm;
            if norm > max {
                clip = (max / norm) as f32;
            }
        }
        self.last.clear();
        for ((var, m), v) in self.vars.iter().zip(&mut self.m).zip(&mut self.v) {
            let Some(g) = grads.get(var.as_tensor()) else {
                self.last.push(StepNorms::default());
                continue;
            };
            let mut g = values(&g.to_dtype(DType::F32)?)?;
            if clip < 1.0 {
                g.iter_mut().for_each(|v| *v *= clip);
            }
            let mut theta = values(&var.as_tensor().to_dtype(DType::F32)?)?;
            if g.len() != theta.len() || m.len() != theta.len() {
                return Err(Error::Shape(format!(
                    "Adam: gradient of {} values for a variable of {}",
                    g.len(),
                    theta.len()
                )));
            }
            // Per chunk: sums of squares of the gradient, the update and the new weights,
            // added in chunk order (the same figures on any thread count).
            let sums: Vec<[f64; 3]> = theta
                .par_chunks_mut(16384)
                .zip(m.par_chunks_mut(16384))
                .zip(v.par_chunks_mut(16384))
                .zip(g.par_chunks(16384))
                .map(|(((th, m), v), g)| {
                    let mut s = [0f64; 3];
                    for i in 0..th.len() {
                        m[i] = m[i] * b1 + g[i] * c1;
                        v[i] = v[i] * b2 + g[i] * g[i] * c2;
                        let adjusted = (m[i] * scale_m) / ((v[i] * scale_v).sqrt() + eps);
                        let du = adjusted * lr;
                        th[i] -= du;
                        s[0] += (g[i] as f64) * (g[i] as f64);
                        s[1] += (du as f64) * (du as f64);
                        s[2] += (th[i] as f64) * (th[i] as f64);
                    }
                    s
                })
                .collect();
            let total = sums
                .iter()
                .fold([0f64; 3], |a, s| [a[0] + s[0], a[1] + s[1], a[2] + s[2]]);
            self.last.push(StepNorms {
                grad: total[0].sqrt(),
                update: total[1].sqrt(),
                weight: total[2].sqrt(),
            });
            let t = Tensor::from_vec(theta, var.shape(), var.device())?.to_dtype(var.dtype())?;
            var.set(&t)?;
        }
        marks.mark("Adam update", 0.0);
        Ok(())
    }
}

/// The network. Weights are named by the module tree: `encoder.fc{i}.{weight,bias}`,
/// `attention.{q,k,v,out}_proj.{weight,bias}`, `bilstm.{fwd,bwd}.{w_ih,w_hh,b_ih,b_hh}`,
/// `decoder.fc{i}.{weight,bias}`.
#[derive(Clone, Debug)]
pub struct Mab {
    cfg: Config,
    pub encoder: Vec<Dense>,
    pub attention: SelfAttention,
    pub bilstm: BiLstm,
    pub decoder: Vec<Dense>,
}

impl Mab {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let mut encoder = Vec::new();
        let mut width = cfg.input_dim();
        let venc = vb.pp("encoder");
        for (i, &h) in cfg.encoder_hidden.iter().enumerate() {
            encoder.push(Dense::new(width, h, venc.pp(format!("fc{i}")))?);
            width = h;
        }
        let attention = SelfAttention::new(cfg.attention_heads, cfg.head_dim, vb.pp("attention"))?;
        let bilstm = BiLstm::new(width, cfg.lstm_hidden, vb.pp("bilstm"))?;
        width = cfg.lstm_output();
        let vdec = vb.pp("decoder");
        let mut decoder = Vec::new();
        for (i, &h) in cfg.decoder_hidden.iter().enumerate() {
            decoder.push(Dense::new(width, h, vdec.pp(format!("fc{i}")))?);
            width = h;
        }
        let last = cfg.decoder_hidden.len();
        decoder.push(Dense::new(
            width,
            cfg.output_dim(),
            vdec.pp(format!("fc{last}")),
        )?);
        Ok(Mab {
            cfg: cfg.clone(),
            encoder,
            attention,
            bilstm,
            decoder,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// A copy whose weights are cut from the autograd graph, for inference: ops on it record
    /// no backward graph, so intermediates are freed as soon as they are used and the BiLSTM
    /// keeps no gates. The weights share storage with `self`.
    pub fn detached(&self) -> Mab {
        Mab {
            cfg: self.cfg.clone(),
            encoder: self.encoder.iter().map(Dense::detached).collect(),
            attention: self.attention.detached(),
            bilstm: self.bilstm.detached(),
            decoder: self.decoder.iter().map(Dense::detached).collect(),
        }
    }

    /// `x: (B, T, C)` normalised positions with missing entries zeroed, `mask: (B, T, C)` f32,
    /// 1 = observed; `C = points × coords`. Returns `(B, T, C)` with observed entries copied
    /// from `x`. Dropout is applied when a generator is given (training).
    ///
    /// With `Config::stacked = K > 0`, `x` is `(B, T, (1 + K)·C)`: the positions, then the K
    /// stacked channels; the output is `(B, T, (1 + K)·C)`: the positions as above, then the
    /// K raw mixing weights (`train::filled` says how they combine).
    ///
    /// On the CPU the whole network runs as one candle op with a hand-written backward pass;
    /// gradients reach every weight (and `x` and `mask`) through candle's autograd as usual.
    /// Elsewhere it falls back to [`Mab::forward_reference`].
    ///
    /// This entry point trusts its input: values under the mask must be finite (0 × NaN is
    /// NaN). [`Mab::forward_checked`] validates and sanitises for untrusted data.
    pub fn forward(
        &self,
        x: &Tensor,
        mask: &Tensor,
        dropout: Option<&mut DropoutRng>,
    ) -> Result<Tensor> {
        let (b, t) = self.check_input(x, mask)?;
        if !x.device().is_cpu() {
            return self.forward_reference(x, mask, dropout);
        }
        let drop = match dropout {
            Some(rng) if self.cfg.dropout > 0.0 => {
                Some(rng.dropout_values(b * t * self.cfg.lstm_output(), self.cfg.dropout))
            }
            _ => None,
        };
        let params = self.params();
        let record = x.track_op() || mask.track_op() || params.iter().any(|p| p.track_op());
        let x = x.to_dtype(DType::F32)?.contiguous()?;
        let mask = mask.to_dtype(DType::F32)?.contiguous()?;
        let op = NetOp {
            net: self.clone(),
            batch: b,
            time: t,
            drop,
            record,
            saved: Mutex::new(None),
        };
        if record {
            let flat: Vec<Tensor> = params
                .iter()
                .map(|p| p.flatten_all())
                .collect::<candle_core::Result<_>>()?;
            let flat = Tensor::cat(&flat, 0)?;
            Ok(x.apply_op3(&mask, &flat, op)?)
        } else {
            let none = Tensor::zeros(1, DType::F32, &Device::Cpu)?;
            Ok(x.apply_op3_no_bwd(&mask, &none, &op)?)
        }
    }

    /// [`Mab::forward`] without dropout, then once with dropout per generator in `rngs`
    /// (Monte Carlo dropout), for inference: the encoder, attention and BiLSTM, which the
    /// dropout comes after, run once, and only the decoder runs again, on every pass's rows
    /// stacked into one product. Pass `i`'s output is `forward(x, mask, Some(&mut rngs[i]))`'s
    /// (each generator advances as that call would advance it) except that rows (window ×
    /// frame, `b·T + t`) that `rows` leaves out keep the output without dropout. Without
    /// dropout in the config every pass is the plain output.
    pub fn forward_passes(
        &self,
        x: &Tensor,
        mask: &Tensor,
        rngs: &mut [DropoutRng],
        rows: Option<&[bool]>,
    ) -> Result<Vec<Tensor>> {
        let (b, t) = self.check_input(x, mask)?;
        if !x.device().is_cpu() || self.cfg.dropout <= 0.0 {
            let mut outs = vec![self.forward(x, mask, None)?];
            for rng in rngs.iter_mut() {
                outs.push(self.forward(x, mask, Some(rng))?);
            }
            return Ok(outs);
        }
        let op = NetOp {
            net: self.clone(),
            batch: b,
            time: t,
            drop: None,
            record: false,
            saved: Mutex::new(None),
        };
        let f32s = |t: &Tensor| values(&t.to_dtype(DType::F32)?);
        let (xv, mv) = (f32s(x)?, f32s(mask)?);
        let outs = rayon::scope(|_| op.forward_passes(&xv, &mv, rngs, rows))?;
        let shape = (b, t, self.cfg.output_dim());
        Ok(outs
            .into_iter()
            .map(|o| cpu_tensor(o, shape))
            .collect::<candle_core::Result<_>>()?)
    }

    fn check_input(&self, x: &Tensor, mask: &Tensor) -> Result<(usize, usize)> {
        let (b, t, c) = x.dims3()?;
        if c != self.cfg.position_input() {
            return Err(Error::Shape(format!(
                "the model takes {} points × {} coordinates × {} groups (positions and {} \
                 stacked fills) = {} channels per frame, got {c}",
                self.cfg.points,
                self.cfg.coords,
                1 + self.cfg.stacked,
                self.cfg.stacked,
                self.cfg.position_input()
            )));
        }
        if mask.dims() != [b, t, self.cfg.channels()] {
            return Err(Error::Shape(format!(
                "mask {:?} does not fit positions {:?} ({} channels per frame)",
                mask.dims(),
                x.dims(),
                self.cfg.channels()
            )));
        }
        if b == 0 || t == 0 {
            return Err(Error::Shape(format!(
                "empty input ({b} windows of {t} frames)"
            )));
        }
        Ok((b, t))
    }

    /// The same function as [`Mab::forward`] built from candle ops (with the step-loop-free
    /// custom BiLSTM op), differentiated by candle's autograd: the reference the fused network
    /// is tested against, and the path on devices other than the CPU.
    pub fn forward_reference(
        &self,
        x: &Tensor,
        mask: &Tensor,
        dropout: Option<&mut DropoutRng>,
    ) -> Result<Tensor> {
        self.check_input(x, mask)?;
        let (b, t, _) = x.dims3()?;
        let c = self.cfg.channels();
        let act = self.cfg.activation;
        let main = x.narrow(2, 0, c)?;
        let mut parts = vec![main.clone(), mask.clone()];
        if self.cfg.stacked > 0 {
            parts.push(x.narrow(2, c, self.cfg.stacked * c)?);
        }
        let mut h = Tensor::cat(&parts, 2)?.reshape((b * t, self.cfg.input_dim()))?;
        for layer in &self.encoder {
            h = activate(&layer.forward(&h)?, act)?;
        }
        let dim = self.cfg.model_dim();
        let mut h = h.reshape((b, t, dim))?;
        if self.cfg.position == PositionEncoding::Sinusoidal {
            h = h.broadcast_add(&sinusoidal_positions(
                t,
                dim,
                self.cfg.position_scale,
                x.device(),
            )?)?;
        }
        let h = self.attention.forward(&h)?;
        let mut h = self.bilstm.forward(&h)?;
        if let Some(rng) = dropout {
            if self.cfg.dropout > 0.0 {
                let m = rng.dropout_mask(h.dims(), self.cfg.dropout, h.device())?;
                h = (h * m)?;
            }
        }
        let mut h = h.reshape((b * t, self.cfg.lstm_output()))?;
        let n = self.decoder.len();
        for (i, layer) in self.decoder.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < n {
                h = activate(&h, act)?;
            }
        }
        let pred = h.reshape((b, t, self.cfg.output_dim()))?;
        let keep = (mask * main)?;
        let fill = (mask.affine(-1.0, 1.0)? * pred.narrow(2, 0, c)?)?;
        let out = (keep + fill)?;
        if self.cfg.stacked == 0 {
            return Ok(out);
        }
        Ok(Tensor::cat(
            &[&out, &pred.narrow(2, c, self.cfg.stacked * c)?],
            2,
        )?)
    }

    /// [`Mab::forward`] without dropout, for untrusted input: checks shapes, that the mask
    /// holds only 0 and 1, and that every observed value is finite (naming the first bad
    /// window, frame and channel); values under the mask are ignored whatever they hold.
    pub fn forward_checked(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        if self.cfg.stacked > 0 {
            return Err(Error::Invalid(format!(
                "this model takes {} stacked fills beside its positions; fill through \
                 mab_model::infer, which makes them",
                self.cfg.stacked
            )));
        }
        let (b, t, c) = x.dims3()?;
        if mask.dims() != x.dims() {
            return Err(Error::Shape(format!(
                "mask {:?} and positions {:?} differ",
                mask.dims(),
                x.dims()
            )));
        }
        if c != self.cfg.channels() {
            return Err(Error::Shape(format!(
                "the model takes {} channels per frame ({} points), got {c}",
                self.cfg.channels(),
                self.cfg.points
            )));
        }
        let xs = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let ms = mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let mut clean = Vec::with_capacity(xs.len());
        for (idx, (&v, &m)) in xs.iter().zip(&ms).enumerate() {
            let at = || {
                let (w, rest) = (idx / (t * c), idx % (t * c));
                format!(
                    "window {w}, frame {}, point {}, coordinate {}",
                    rest / c,
                    (rest % c) / self.cfg.coords,
                    (rest % c) % self.cfg.coords
                )
            };
            if m == 1.0 {
                if !v.is_finite() {
                    return Err(Error::Invalid(format!("observed value {v} at {}", at())));
                }
                clean.push(v);
            } else if m == 0.0 {
                clean.push(0.0);
            } else {
                return Err(Error::Invalid(format!(
                    "mask value {m} (must be 0 or 1) at {}",
                    at()
                )));
            }
        }
        let dev = x.device();
        let x = Tensor::from_vec(clean, (b, t, c), dev)?;
        let mask = Tensor::from_vec(ms, (b, t, c), dev)?;
        self.forward(&x, &mask, None)
    }
}

/// Builds the network on a fresh `VarMap` with all weights zero (loading fills them in).
pub fn zeroed_varmap(cfg: &Config, device: &Device) -> Result<(VarMap, Mab)> {
    cfg.validate()?;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
    let mab = Mab::new(cfg, vb)?;
    Ok((vm, mab))
}

/// A fresh network with seeded weights on the CPU (see [`init_varmap_on`]).
pub fn init_varmap(cfg: &Config, seed: u64) -> Result<(VarMap, Mab)> {
    init_varmap_on(cfg, seed, &Device::Cpu)
}

/// A fresh network with seeded weights: fully connected and attention weights Xavier-uniform
/// (`±√(6 / (fan_in + fan_out))`), their biases zero; LSTM weights and biases uniform in
/// `±1/√H` (PyTorch's default). Each tensor draws from its own stream, seeded from `seed` and
/// its name, so the result does not depend on the order of the map.
pub fn init_varmap_on(cfg: &Config, seed: u64, device: &Device) -> Result<(VarMap, Mab)> {
    let (vm, mab) = zeroed_varmap(cfg, device)?;
    reseed_vars(&vm, cfg, seed, |_| true)?;
    Ok((vm, mab))
}

fn name_hash(name: &str) -> u64 {
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01B3);
    }
    h
}

/// The seeded initial value of one named tensor.
pub fn initial_tensor(
    name: &str,
    shape: &[usize],
    cfg: &Config,
    seed: u64,
    device: &Device,
) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut rng = DropoutRng::new(seed ^ name_hash(name));
    let bound = if name.starts_with("bilstm.") {
        1.0 / (cfg.lstm_hidden as f32).sqrt()
    } else if name.ends_with(".bias") {
        0.0
    } else if let [fan_out, fan_in] = shape {
        (6.0 / (*fan_in + *fan_out) as f32).sqrt()
    } else {
        return Err(Error::Config(format!(
            "no initialisation rule for {name} {shape:?}"
        )));
    };
    let v: Vec<f32> = if bound == 0.0 {
        vec![0.0; n]
    } else {
        (0..n)
            .map(|_| (2.0 * rng.next_f32() - 1.0) * bound)
            .collect()
    };
    Ok(Tensor::from_vec(v, shape, device)?)
}

fn reseed_vars(vm: &VarMap, cfg: &Config, seed: u64, pick: impl Fn(&str) -> bool) -> Result<()> {
    let data = vm
        .data()
        .lock()
        .map_err(|_| Error::Invalid("variable map lock poisoned".into()))?;
    for (name, var) in data.iter() {
        if pick(name) {
            let t = initial_tensor(name, var.dims(), cfg, seed, var.device())?;
            var.set(&t)?;
        }
    }
    Ok(())
}

/// Names of the layers that depend on the joint set: the encoder's first and the decoder's
/// last.
pub fn io_layer_prefixes(cfg: &Config) -> [String; 2] {
    [
        "encoder.fc0.".to_string(),
        format!("decoder.fc{}.", cfg.decoder_hidden.len()),
    ]
}

/// A network for a different joint set that keeps everything it can from `old`: the encoder's
/// first and the decoder's last layer are made anew (seeded by `seed`) for `points` points,
/// every other tensor is copied. Returns the new configuration, map and network (fine-tuning
/// starts from there).
pub fn reinit_io_layers(
    old: &VarMap,
    old_cfg: &Config,
    points: usize,
    seed: u64,
) -> Result<(Config, VarMap, Mab)> {
    let mut cfg = old_cfg.clone();
    cfg.points = points;
    let device = {
        let data = old
            .data()
            .lock()
            .map_err(|_| Error::Invalid("variable map lock poisoned".into()))?;
        data.values()
            .next()
            .map(|v| v.device().clone())
            .unwrap_or(Device::Cpu)
    };
    let (vm, mab) = init_varmap_on(&cfg, seed, &device)?;
    let io = io_layer_prefixes(&cfg);
    {
        let src = old
            .data()
            .lock()
            .map_err(|_| Error::Invalid("variable map lock poisoned".into()))?;
        let dst = vm
            .data()
            .lock()
            .map_err(|_| Error::Invalid("variable map lock poisoned".into()))?;
        for (name, var) in dst.iter() {
            if io.iter().any(|p| name.starts_with(p.as_str())) {
                continue;
            }
            let from = src
                .get(name)
                .ok_or_else(|| Error::Shape(format!("the old model has no tensor {name}")))?;
            if from.dims() != var.dims() {
                return Err(Error::Shape(format!(
                    "{name}: old shape {:?}, new {:?}",
                    from.dims(),
                    var.dims()
                )));
            }
            var.set(from.as_tensor())?;
        }
    }
    Ok((cfg, vm, mab))
}

// ---------------------------------------------------------------------------------------------
// The whole network as one candle op.
//
// candle's autograd pays, per node, for a zero-filled gradient buffer and an add, and the
// network as plain ops is several dozen nodes over (B·T, 512) tensors; most of a training step
// went there and to page faults. So `Mab::forward` runs the network as a single custom op whose
// forward and backward are written out here: matmuls go through candle (the AVX-512 gemm),
// everything between them (bias, activation, positions, head split, softmax, residual, LSTM
// gates, dropout, copy-through) is one fused pass over the rows. `Mab::forward_reference`
// is the same function in candle ops; tests hold the two together.
// ---------------------------------------------------------------------------------------------

fn cpu_tensor(v: Vec<f32>, shape: impl Into<Shape>) -> candle_core::Result<Tensor> {
    Tensor::from_vec(v, shape, &Device::Cpu)
}

/// Runs `f` on a contiguous f32 CPU tensor's values without copying them.
fn read<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let (st, layout) = t.storage_and_layout();
    match &*st {
        Storage::Cpu(cpu) => {
            let s = cpu.as_slice::<f32>()?;
            let v = layout
                .contiguous_offsets()
                .and_then(|(a, b)| s.get(a..b))
                .ok_or_else(|| candle_core::Error::Msg("mab: buffer not contiguous".into()))?;
            Ok(f(v))
        }
        _ => Err(candle_core::Error::Msg(
            "mab: the fused network runs on the CPU".into(),
        )),
    }
}

fn values(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// Something added row-wise after the activation: row `r` of the output gets row
/// `r % rows` of `data`.
#[derive(Clone, Copy)]
struct RowAdd<'a> {
    data: &'a [f32],
    rows: usize,
}

/// `act(pre + bias) (+ add)` over rows of width `bias.len()`, written over `pre` (a fresh
/// matmul output): no second buffer to allocate, zero and fault in.
fn bias_act(
    pre: Tensor,
    bias: &[f32],
    act: Option<Activation>,
    add: Option<RowAdd<'_>>,
) -> candle_core::Result<Tensor> {
    pre.inplace_op1(&BiasAct { bias, act, add })?;
    Ok(pre)
}

struct BiasAct<'a> {
    bias: &'a [f32],
    act: Option<Activation>,
    add: Option<RowAdd<'a>>,
}

/// The contiguous f32 values of a CPU storage, for writing in place.
fn values_mut<'s>(
    storage: &'s mut CpuStorage,
    layout: &Layout,
) -> candle_core::Result<&'s mut [f32]> {
    let range = layout.contiguous_offsets();
    match (storage, range) {
        (CpuStorage::F32(v), Some((a, b))) => v
            .get_mut(a..b)
            .ok_or_else(|| candle_core::Error::Msg("mab: layout outside its buffer".into())),
        _ => Err(candle_core::Error::Msg(
            "mab: in-place pass needs contiguous f32 values".into(),
        )),
    }
}

impl InplaceOp1 for BiasAct<'_> {
    fn name(&self) -> &'static str {
        "mab-bias-act"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let w = self.bias.len();
        let p = values_mut(storage, layout)?;
        if w == 0 || p.len() % w != 0 {
            return Err(candle_core::Error::Msg(format!(
                "mab: {} values are not rows of {w}",
                p.len()
            )));
        }
        let (bias, act, add) = (self.bias, self.act, self.add);
        p.par_chunks_mut(w)
            .enumerate()
            .with_min_len(32)
            .for_each(|(r, o)| {
                for (o, b) in o.iter_mut().zip(bias) {
                    *o += b;
                }
                activate_in_place(o, act);
                if let Some(a) = add {
                    let src = &a.data[(r % a.rows) * w..(r % a.rows + 1) * w];
                    for (o, s) in o.iter_mut().zip(src) {
                        *o += s;
                    }
                }
            });
        Ok(())
    }
}

/// A batched product `a (N, m, k) × b (N, k, n)` with the batch split over the rayon
/// threads: candle runs the batch of a product one matrix after another, and the attention's
/// matrices (64 × 128 × 64 per window and head) are too small for one product to spread over
/// threads by itself. Each matrix is computed exactly as in `a.matmul(b)`.
fn par_bmm(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let n = a.dim(0)?;
    let parts = rayon::current_num_threads().min(n);
    if parts <= 1 {
        return a.matmul(b);
    }
    let chunk = n.div_ceil(parts);
    let outs: Vec<Tensor> = (0..n.div_ceil(chunk))
        .into_par_iter()
        .map(|i| {
            let (start, len) = (i * chunk, chunk.min(n - i * chunk));
            a.narrow(0, start, len)?.matmul(&b.narrow(0, start, len)?)
        })
        .collect::<candle_core::Result<_>>()?;
    Tensor::cat(&outs, 0)
}

/// Softmax over rows of `width`, in place (the attention scores).
struct SoftmaxRows {
    width: usize,
}

impl InplaceOp1 for SoftmaxRows {
    fn name(&self) -> &'static str {
        "mab-softmax"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let p = values_mut(storage, layout)?;
        p.par_chunks_mut(self.width)
            .with_min_len(64)
            .for_each(|row| {
                let mx = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
                let mut sum = 0.0;
                for e in row.iter_mut() {
                    *e = fast_exp(*e - mx);
                    sum += *e;
                }
                let inv = 1.0 / sum;
                for e in row.iter_mut() {
                    *e *= inv;
                }
            });
        Ok(())
    }
}

/// The activation over a row, with the variant chosen outside the loop so each loop vectorises.
fn activate_in_place(o: &mut [f32], act: Option<Activation>) {
    match act {
        None => {}
        Some(Activation::Relu) => o.iter_mut().for_each(|v| *v = v.max(0.0)),
        Some(Activation::LeakyRelu { slope }) => o
            .iter_mut()
            .for_each(|v| *v = if *v > 0.0 { *v } else { *v * slope }),
        Some(Activation::Tanh) => o.iter_mut().for_each(|v| *v = v.tanh()),
    }
}

/// The gradient through an activation, read off its output `y`.
fn act_grad(g: &Tensor, y: &Tensor, act: Activation) -> candle_core::Result<Tensor> {
    let shape = g.shape().clone();
    let out = read(g, |g| {
        read(y, |y| {
            let mut out = vec![0f32; g.len()];
            out.par_chunks_mut(4096)
                .zip(g.par_chunks(4096).zip(y.par_chunks(4096)))
                .for_each(|(o, (g, y))| {
                    let it = o.iter_mut().zip(g.iter().zip(y));
                    match act {
                        Activation::Relu => {
                            it.for_each(|(o, (g, y))| *o = if *y > 0.0 { *g } else { 0.0 })
                        }
                        Activation::LeakyRelu { slope } => {
                            it.for_each(|(o, (g, y))| *o = if *y > 0.0 { *g } else { *g * slope })
                        }
                        Activation::Tanh => it.for_each(|(o, (g, y))| *o = *g * (1.0 - y * y)),
                    }
                });
            out
        })
    })??;
    cpu_tensor(out, shape)
}

/// Sum over rows of an `(N, w)` buffer (a bias gradient). Blocks of rows are summed in
/// parallel and the partial sums added in block order, so the result does not depend on how
/// rayon happened to split the work (training runs must repeat bit for bit).
fn col_sum(t: &Tensor, w: usize) -> candle_core::Result<Vec<f32>> {
    read(t, |v| {
        let partial: Vec<Vec<f32>> = v
            .par_chunks(w * 256)
            .map(|block| {
                let mut acc = vec![0f32; w];
                for row in block.chunks_exact(w) {
                    for (a, x) in acc.iter_mut().zip(row) {
                        *a += x;
                    }
                }
                acc
            })
            .collect();
        let mut total = vec![0f32; w];
        for p in &partial {
            for (a, x) in total.iter_mut().zip(p) {
                *a += x;
            }
        }
        total
    })
}

/// Elementwise product with a saved buffer (dropout).
fn times(t: &Tensor, m: &[f32]) -> candle_core::Result<Tensor> {
    let shape = t.shape().clone();
    let v = read(t, |v| {
        v.iter().zip(m).map(|(a, b)| a * b).collect::<Vec<f32>>()
    })?;
    cpu_tensor(v, shape)
}

/// `(2, cols, rows)`: two `(rows, cols)` matrices, each transposed, stacked. A tiled loop:
/// candle's strided copy goes element by element and cost about 2 ms per call here.
fn transposed_pair(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let (rows, cols) = a.dims2()?;
    if b.dims2()? != (rows, cols) {
        return Err(candle_core::Error::Msg(
            "mab: recurrent weights of the two directions differ in shape".into(),
        ));
    }
    let mut out = vec![0f32; 2 * rows * cols];
    // Tiles of 8 output rows × 16 columns: each output cache line is written whole, and the
    // 8 rows open at once stay within the L1's ways (output rows 4 KiB apart alias there).
    const TILE_C: usize = 8;
    const TILE_R: usize = 16;
    for (m, dst) in [a, b].iter().zip(out.chunks_exact_mut(rows * cols)) {
        let m = m.detach().contiguous()?;
        read(&m, |src| {
            for c0 in (0..cols).step_by(TILE_C) {
                for r0 in (0..rows).step_by(TILE_R) {
                    let r1 = (r0 + TILE_R).min(rows);
                    for c in c0..(c0 + TILE_C).min(cols) {
                        let d = &mut dst[c * rows + r0..c * rows + r1];
                        for (i, dv) in d.iter_mut().enumerate() {
                            *dv = src[(r0 + i) * cols + c];
                        }
                    }
                }
            }
        })?;
    }
    cpu_tensor(out, (2, cols, rows))
}

/// The weights, as the fused passes want them.
struct HostWeights {
    enc: Vec<(Tensor, Vec<f32>)>,
    /// q, k and v weights `(D, D)` each (the forward runs three products: three outputs of
    /// `(N, D)` go through the gemm faster than one of `(N, 3D)`, and no concatenation).
    qkv_parts: [Tensor; 3],
    /// The three stacked `(3D, D)`, for the backward pass only.
    qkv_w: Option<Tensor>,
    qkv_b: Vec<f32>,
    out_w: Tensor,
    out_b: Vec<f32>,
    w_ih: [Tensor; 2],
    /// `(2, 4H, H)`, for the backward pass only.
    whh: Option<Tensor>,
    whh_t: Tensor,
    lstm_bias: [Vec<f32>; 2],
    dec: Vec<(Tensor, Vec<f32>)>,
}

/// What the forward pass keeps for the backward pass.
struct NetTape {
    trunk: TrunkKept,
    lstm: LstmTape,
    drop: Option<Vec<f32>>,
    hd: Tensor,
    dec: Vec<Tensor>,
}

struct NetOp {
    net: Mab,
    batch: usize,
    time: usize,
    drop: Option<Vec<f32>>,
    record: bool,
    saved: Mutex<Option<NetTape>>,
}

impl Mab {
    /// Every trainable tensor in a fixed order (the order of the fused op's flat weight input).
    fn params(&self) -> Vec<&Tensor> {
        let mut v = Vec::new();
        for l in &self.encoder {
            v.push(&l.weight);
            v.push(&l.bias);
        }
        let a = &self.attention;
        for l in [&a.q_proj, &a.k_proj, &a.v_proj, &a.out_proj] {
            v.push(&l.weight);
            v.push(&l.bias);
        }
        for d in [&self.bilstm.fwd, &self.bilstm.bwd] {
            v.extend([&d.w_ih, &d.w_hh, &d.b_ih, &d.b_hh]);
        }
        for l in &self.decoder {
            v.push(&l.weight);
            v.push(&l.bias);
        }
        v
    }

    /// The weights for one pass; `backward` adds the stacked copies only the backward pass
    /// reads.
    fn host_weights(&self, backward: bool) -> candle_core::Result<HostWeights> {
        let dense = |l: &Dense| -> candle_core::Result<(Tensor, Vec<f32>)> {
            Ok((l.weight.detach().contiguous()?, values(&l.bias)?))
        };
        let a = &self.attention;
        let qkv_parts = [
            a.q_proj.weight.detach().contiguous()?,
            a.k_proj.weight.detach().contiguous()?,
            a.v_proj.weight.detach().contiguous()?,
        ];
        let qkv_w = if backward {
            Some(Tensor::cat(&qkv_parts, 0)?)
        } else {
            None
        };
        let qkv_b: Vec<f32> = [&a.q_proj.bias, &a.k_proj.bias, &a.v_proj.bias]
            .iter()
            .map(|b| values(b))
            .collect::<candle_core::Result<Vec<_>>>()?
            .concat();
        let (f, b) = (&self.bilstm.fwd, &self.bilstm.bwd);
        let whh = if backward {
            Some(Tensor::stack(&[f.w_hh.detach(), b.w_hh.detach()], 0)?)
        } else {
            None
        };
        let whh_t = transposed_pair(&f.w_hh, &b.w_hh)?;
        let lb = |d: &LstmDirection| values(&(&d.b_ih.detach() + &d.b_hh.detach())?);
        Ok(HostWeights {
            enc: self
                .encoder
                .iter()
                .map(dense)
                .collect::<candle_core::Result<_>>()?,
            qkv_parts,
            qkv_w,
            qkv_b,
            out_w: a.out_proj.weight.detach().contiguous()?,
            out_b: values(&a.out_proj.bias)?,
            w_ih: [f.w_ih.detach().contiguous()?, b.w_ih.detach().contiguous()?],
            whh,
            whh_t,
            lstm_bias: [lb(f)?, lb(b)?],
            dec: self
                .decoder
                .iter()
                .map(dense)
                .collect::<candle_core::Result<_>>()?,
        })
    }
}

/// What the encoder and the attention keep of one pass for the backward pass.
struct TrunkKept {
    inp: Tensor,
    enc: Vec<Tensor>,
    a0: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    p: Tensor,
    om: Tensor,
    a1: Tensor,
}

/// The encoder, attention and BiLSTM of one pass (everything before the dropout).
struct Trunk {
    kept: TrunkKept,
    /// The BiLSTM's output, `(B·T, 2H)` row-major.
    hl: Vec<f32>,
    lstm: Option<LstmTape>,
}

/// The matrix-product FLOP of `rows` rows through dense `layers` (2 per multiply-add).
fn layers_flop(layers: &[(Tensor, Vec<f32>)], rows: usize) -> f64 {
    layers
        .iter()
        .map(|(w, _)| 2.0 * rows as f64 * w.elem_count() as f64)
        .sum()
}

impl NetOp {
    fn forward(&self, x: &[f32], m: &[f32]) -> candle_core::Result<(Vec<f32>, Option<NetTape>)> {
        let hw = self.net.host_weights(false)?;
        let Trunk { kept, hl, lstm } = self.trunk(&hw, x, m)?;
        let hl = match &self.drop {
            Some(mask) => hl.iter().zip(mask).map(|(a, b)| a * b).collect(),
            None => hl,
        };
        let n = self.batch * self.time;
        let mut marks = Marks::start();
        let hd_t = cpu_tensor(hl, (n, self.net.cfg.lstm_output()))?;
        let (pred, dec) = self.decode(&hw.dec, hd_t.clone())?;
        marks.mark("fwd dropout, decoder", layers_flop(&hw.dec, n));
        let ow = self.net.cfg.output_dim();
        let out = read(&pred, |pred| {
            let mut out = pred.to_vec();
            for (r, row) in out.chunks_exact_mut(ow).enumerate() {
                self.copy_through(row, r, x, m);
            }
            out
        })?;
        marks.mark("fwd copy-through", 0.0);
        let tape = match (self.record, lstm) {
            (true, Some(lstm)) => Some(NetTape {
                trunk: kept,
                lstm,
                drop: self.drop.clone(),
                hd: hd_t,
                dec,
            }),
            _ => None,
        };
        Ok((out, tape))
    }

    /// The output without dropout, then once per generator with dropout drawn from it (as
    /// [`NetOp::forward`] draws it), the trunk run once for all of them. In the dropout passes
    /// only the rows `rows` picks (all without it) go through the decoder again; the others
    /// keep the output without dropout. Each generator still draws the masks of every row, so
    /// its stream is the one `forward` would consume.
    fn forward_passes(
        &self,
        x: &[f32],
        m: &[f32],
        rngs: &mut [DropoutRng],
        rows: Option<&[bool]>,
    ) -> candle_core::Result<Vec<Vec<f32>>> {
        let cfg = &self.net.cfg;
        let hw = self.net.host_weights(false)?;
        let hl = self.trunk(&hw, x, m)?.hl;
        let (n, w, ow) = (self.batch * self.time, cfg.lstm_output(), cfg.output_dim());
        let picked = |r: usize| rows.is_none_or(|s| s.get(r).copied().unwrap_or(false));
        let Some(((w0, b0), rest)) = hw.dec.split_first() else {
            return Err(candle_core::Error::Msg(
                "mab: a decoder without layers".into(),
            ));
        };
        // The decoder's first layer is linear in its input, and dropout zeroes a fraction p
        // of it and scales the rest by s = 1/(1 − p): a pass's product is s·(W₀h − W₀h_d),
        // h_d the dropped entries only. So W₀h is made once, and each pass takes out the
        // columns of W₀ of its dropped entries (about p of them) instead of a whole product.
        let d0 = b0.len();
        let z0 = values(&cpu_tensor(hl.clone(), (n, w))?.matmul(&w0.t()?)?)?;
        let w0t = values(&w0.t()?.contiguous()?)?;
        let keep = 1.0 / (1.0 - cfg.dropout);
        // The first layer's output (before bias and activation) for every pass, stacked: the
        // rows without dropout, then each pass's picked rows.
        let mut stacked = z0.clone();
        let mut picks = Vec::new();
        for (i, rng) in rngs.iter_mut().enumerate() {
            let drop = rng.dropout_values(n * w, cfg.dropout);
            for r in (0..n).filter(|&r| picked(r)) {
                let at = stacked.len();
                stacked.extend_from_slice(&z0[r * d0..(r + 1) * d0]);
                let out = &mut stacked[at..];
                for (j, (h, d)) in hl[r * w..(r + 1) * w]
                    .iter()
                    .zip(&drop[r * w..(r + 1) * w])
                    .enumerate()
                {
                    if *d == 0.0 {
                        for (o, wj) in out.iter_mut().zip(&w0t[j * d0..(j + 1) * d0]) {
                            *o -= h * wj;
                        }
                    }
                }
                for o in out.iter_mut() {
                    *o *= keep;
                }
                picks.push((i, r));
            }
        }
        let total = stacked.len() / d0;
        let first = (!rest.is_empty()).then_some(cfg.activation);
        let h = bias_act(cpu_tensor(stacked, (total, d0))?, b0, first, None)?;
        let (pred, _) = self.decode(rest, h)?;
        read(&pred, |pred| {
            let mut base = pred[..n * ow].to_vec();
            for (r, row) in base.chunks_exact_mut(ow).enumerate() {
                self.copy_through(row, r, x, m);
            }
            let mut outs = vec![base; 1 + rngs.len()];
            for (k, &(i, r)) in picks.iter().enumerate() {
                let row = &mut outs[1 + i][r * ow..(r + 1) * ow];
                row.copy_from_slice(&pred[(n + k) * ow..(n + k + 1) * ow]);
                self.copy_through(row, r, x, m);
            }
            outs
        })
    }

    /// Decoder `layers` (the last one linear) over rows of their input: the last layer's
    /// output, and with a tape every layer's.
    fn decode(
        &self,
        layers: &[(Tensor, Vec<f32>)],
        h: Tensor,
    ) -> candle_core::Result<(Tensor, Vec<Tensor>)> {
        let act = self.net.cfg.activation;
        let mut h = h;
        let mut dec = Vec::new();
        let nd = layers.len();
        for (i, (w, bias)) in layers.iter().enumerate() {
            let a = (i + 1 < nd).then_some(act);
            h = bias_act(h.matmul(&w.t()?)?, bias, a, None)?;
            if self.record {
                dec.push(h.clone());
            }
        }
        Ok((h, dec))
    }

    /// Row `r` of the output: the positions with observed entries copied from the input, then
    /// the raw mixing weights.
    fn copy_through(&self, row: &mut [f32], r: usize, x: &[f32], m: &[f32]) {
        let cfg = &self.net.cfg;
        let (c, xw) = (cfg.channels(), cfg.position_input());
        for j in 0..c {
            let i = r * c + j;
            row[j] = m[i] * x[r * xw + j] + (1.0 - m[i]) * row[j];
        }
    }

    fn trunk(&self, hw: &HostWeights, x: &[f32], m: &[f32]) -> candle_core::Result<Trunk> {
        let cfg = &self.net.cfg;
        let (b, t) = (self.batch, self.time);
        let n = b * t;
        let c = cfg.channels();
        // x holds per row the positions then the stacked fills; the first layer's input is
        // positions, mask, stacked fills.
        let (xw, iw) = (cfg.position_input(), cfg.input_dim());
        let act = cfg.activation;
        let record = self.record;
        let mut marks = Marks::start();
        let nf = n as f64;

        let mut inp = vec![0f32; n * iw];
        for (r, row) in inp.chunks_exact_mut(iw).enumerate() {
            let xr = &x[r * xw..(r + 1) * xw];
            row[..c].copy_from_slice(&xr[..c]);
            row[c..2 * c].copy_from_slice(&m[r * c..(r + 1) * c]);
            row[2 * c..].copy_from_slice(&xr[c..]);
        }
        let inp = cpu_tensor(inp, (n, iw))?;
        let dim = cfg.model_dim();
        let pe = match cfg.position {
            PositionEncoding::Sinusoidal => Some(sinusoidal_values(t, dim, cfg.position_scale)),
            PositionEncoding::None => None,
        };
        // Without a tape the positions go into the last encoder layer's pass; the tape keeps
        // that layer's activations without them (its gradient is read off them).
        let fuse_pe = !record && hw.enc.last().is_some_and(|(_, bias)| bias.len() == dim);
        let mut h = inp.clone();
        let mut enc = Vec::new();
        let ne = hw.enc.len();
        for (i, (w, bias)) in hw.enc.iter().enumerate() {
            let add = match &pe {
                Some(pe) if fuse_pe && i + 1 == ne => Some(RowAdd { data: pe, rows: t }),
                _ => None,
            };
            h = bias_act(h.matmul(&w.t()?)?, bias, Some(act), add)?;
            if record {
                enc.push(h.clone());
            }
        }
        let a0 = match &pe {
            Some(pe) if !fuse_pe => {
                let rows = RowAdd { data: pe, rows: t };
                let v = read(&h, |hv| {
                    let mut out = hv.to_vec();
                    out.par_chunks_mut(dim).enumerate().for_each(|(r, o)| {
                        let src = &rows.data[(r % t) * dim..(r % t + 1) * dim];
                        for (o, s) in o.iter_mut().zip(src) {
                            *o += s;
                        }
                    });
                    out
                })?;
                cpu_tensor(v, (n, dim))?
            }
            _ => h.clone(),
        };
        marks.mark("fwd encoder", layers_flop(&hw.enc, n));

        // Attention: q, k, v as three products, heads folded into the batch.
        let (nh, hd) = (cfg.attention_heads, cfg.head_dim);
        let scale = 1.0 / (hd as f32).sqrt();
        let window = t * dim;
        // (N, D) rows `b·T + t` -> (B·heads, T, d), plus bias, times `sc`; a window at a time.
        let split = |w: &Tensor, bias: &[f32], sc: f32| -> candle_core::Result<Tensor> {
            let proj = a0.matmul(&w.t()?)?;
            let v = read(&proj, |s| {
                let mut o = vec![0f32; n * dim];
                o.par_chunks_mut(window)
                    .zip(s.par_chunks(window))
                    .for_each(|(o, s)| {
                        for ti in 0..t {
                            let row = &s[ti * dim..(ti + 1) * dim];
                            for hh in 0..nh {
                                let dst = &mut o[(hh * t + ti) * hd..(hh * t + ti + 1) * hd];
                                let src = &row[hh * hd..(hh + 1) * hd];
                                let bb = &bias[hh * hd..(hh + 1) * hd];
                                for ((d, x), bv) in dst.iter_mut().zip(src).zip(bb) {
                                    *d = (x + bv) * sc;
                                }
                            }
                        }
                    });
                o
            })?;
            cpu_tensor(v, (b * nh, t, hd))
        };
        let [wq, wk, wv] = &hw.qkv_parts;
        let q = split(wq, &hw.qkv_b[..dim], scale)?;
        let k = split(wk, &hw.qkv_b[dim..2 * dim], 1.0)?;
        let v = split(wv, &hw.qkv_b[2 * dim..3 * dim], 1.0)?;
        let square = 2.0 * nf * (dim * dim) as f64;
        marks.mark("fwd attention q, k, v", 3.0 * square);
        let p = par_bmm(&q, &k.t()?)?;
        p.inplace_op1(&SoftmaxRows { width: t })?;
        let o = par_bmm(&p, &v)?;
        let core = 2.0 * 2.0 * nf * (t * dim) as f64;
        marks.mark("fwd attention scores, softmax, values", core);
        let om = read(&o, |o| {
            let mut om = vec![0f32; n * dim];
            om.par_chunks_mut(window)
                .zip(o.par_chunks(window))
                .for_each(|(om, o)| {
                    for (ti, row) in om.chunks_exact_mut(dim).enumerate() {
                        for hh in 0..nh {
                            let src = (hh * t + ti) * hd;
                            row[hh * hd..(hh + 1) * hd].copy_from_slice(&o[src..src + hd]);
                        }
                    }
                });
            om
        })?;
        drop(o);
        let om = cpu_tensor(om, (n, dim))?;
        let a1 = read(&a0, |a0v| -> candle_core::Result<Tensor> {
            bias_act(
                om.matmul(&hw.out_w.t()?)?,
                &hw.out_b,
                None,
                Some(RowAdd { data: a0v, rows: n }),
            )
        })??;
        marks.mark("fwd attention output", square);

        // BiLSTM: one input projection per direction, then the recurrence.
        let hdim = cfg.lstm_hidden;
        let gx0 = a1.matmul(&hw.w_ih[0].t()?)?;
        let gx1 = a1.matmul(&hw.w_ih[1].t()?)?;
        marks.mark(
            "fwd LSTM input products",
            2.0 * 2.0 * nf * (dim * 4 * hdim) as f64,
        );
        let d = Dims {
            batch: b,
            time: t,
            hidden: hdim,
        };
        let (hl, lstm) = read(&gx0, |g0| {
            read(&gx1, |g1| {
                let proj = |data| Projection {
                    data,
                    stride: 4 * hdim,
                    offset: 0,
                };
                lstm_forward(
                    d,
                    [proj(g0), proj(g1)],
                    [&hw.lstm_bias[0], &hw.lstm_bias[1]],
                    &hw.whh_t,
                    record,
                )
            })
        })???;
        drop((gx0, gx1));
        marks.mark(
            "fwd LSTM recurrence",
            2.0 * 2.0 * nf * (hdim * 4 * hdim) as f64,
        );
        Ok(Trunk {
            kept: TrunkKept {
                inp,
                enc,
                a0,
                q,
                k,
                v,
                p,
                om,
                a1,
            },
            hl,
            lstm,
        })
    }

    /// Gradients of `x`, `mask` and the flat weights from the output's gradient.
    fn backward(
        &self,
        tape: &NetTape,
        x: &[f32],
        m: &[f32],
        dout: &[f32],
    ) -> candle_core::Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let cfg = &self.net.cfg;
        let (b, t) = (self.batch, self.time);
        let n = b * t;
        let c = cfg.channels();
        let dim = cfg.model_dim();
        let act = cfg.activation;
        let hw = self.net.host_weights(true)?;
        let missing = || candle_core::Error::Msg("mab: backward weights not prepared".into());
        let qkv_w = hw.qkv_w.as_ref().ok_or_else(missing)?;
        let whh = hw.whh.as_ref().ok_or_else(missing)?;
        let mut marks = Marks::start();
        let nf = n as f64;
        // Each weight's gradient and the input's: twice the forward products.
        let twice = |layers: &[(Tensor, Vec<f32>)]| 2.0 * layers_flop(layers, n);
        // Gradients in `params()` order, filled from the back.
        let mut grads: Vec<Vec<f32>> = Vec::new();

        // Decoder (last layer linear).
        let pred = tape
            .dec
            .last()
            .ok_or_else(|| candle_core::Error::Msg("mab: decoder has no layers".into()))?;
        let pred_v = values(pred)?;
        let ow = cfg.output_dim();
        let mut dpred = dout.to_vec();
        for (r, row) in dpred.chunks_exact_mut(ow).enumerate() {
            for j in 0..c {
                row[j] *= 1.0 - m[r * c + j];
            }
        }
        let mut g = cpu_tensor(dpred, (n, ow))?;
        let nd = hw.dec.len();
        let mut dec_grads = Vec::new();
        for i in (0..nd).rev() {
            let (w, bias) = &hw.dec[i];
            let dpre = if i + 1 == nd {
                g
            } else {
                act_grad(&g, &tape.dec[i], act)?
            };
            let input = if i == 0 { &tape.hd } else { &tape.dec[i - 1] };
            let db = col_sum(&dpre, bias.len())?;
            let dw = dpre.t()?.matmul(input)?;
            g = dpre.matmul(w)?;
            dec_grads.push((values(&dw)?, db));
        }
        marks.mark("bwd decoder", twice(&hw.dec));

        // Dropout, then the BiLSTM.
        if let Some(mask) = &tape.drop {
            g = times(&g, mask)?;
        }
        let hdim = cfg.lstm_hidden;
        let d = Dims {
            batch: b,
            time: t,
            hidden: hdim,
        };
        let (dgx, dbias, dwhh) = read(&g, |gv| lstm_backward(d, &tape.lstm, gv, whh))??;
        marks.mark(
            "bwd LSTM recurrence",
            2.0 * 4.0 * nf * (hdim * 4 * hdim) as f64,
        );
        let [dgx0, dgx1] = dgx;
        let dgx0 = cpu_tensor(dgx0, (n, 4 * hdim))?;
        let dgx1 = cpu_tensor(dgx1, (n, 4 * hdim))?;
        let dwih0 = dgx0.t()?.matmul(&tape.trunk.a1)?;
        let dwih1 = dgx1.t()?.matmul(&tape.trunk.a1)?;
        let da1 = (dgx0.matmul(&hw.w_ih[0])? + dgx1.matmul(&hw.w_ih[1])?)?;
        drop((dgx0, dgx1));
        marks.mark(
            "bwd LSTM input products",
            2.0 * 4.0 * nf * (dim * 4 * hdim) as f64,
        );

        // Attention output projection and residual.
        let dwo = da1.t()?.matmul(&tape.trunk.om)?;
        let dbo = col_sum(&da1, dim)?;
        let dom = da1.matmul(&hw.out_w)?;
        marks.mark("bwd attention output", 4.0 * nf * (dim * dim) as f64);
        let (nh, hd) = (cfg.attention_heads, cfg.head_dim);
        let scale = 1.0 / (hd as f32).sqrt();
        // (N, D) rows `b·T + t` -> (B·heads, T, d), a window at a time.
        let d_o = read(&dom, |s| {
            let mut o = vec![0f32; n * dim];
            o.par_chunks_mut(t * dim)
                .zip(s.par_chunks(t * dim))
                .for_each(|(o, s)| {
                    for ti in 0..t {
                        for hh in 0..nh {
                            let dst = (hh * t + ti) * hd;
                            let src = ti * dim + hh * hd;
                            o[dst..dst + hd].copy_from_slice(&s[src..src + hd]);
                        }
                    }
                });
            o
        })?;
        let d_o = cpu_tensor(d_o, (b * nh, t, hd))?;
        let dp = par_bmm(&d_o, &tape.trunk.v.t()?)?;
        let dv = par_bmm(&tape.trunk.p.t()?, &d_o)?;
        let ds = read(&dp, |dp| {
            read(&tape.trunk.p, |p| {
                let mut ds = vec![0f32; dp.len()];
                ds.par_chunks_mut(t)
                    .zip(dp.par_chunks(t).zip(p.par_chunks(t)))
                    .with_min_len(64)
                    .for_each(|(o, (g, y))| {
                        let dot: f32 = g.iter().zip(y).map(|(a, b)| a * b).sum();
                        for i in 0..o.len() {
                            o[i] = y[i] * (g[i] - dot);
                        }
                    });
                ds
            })
        })??;
        let ds = cpu_tensor(ds, (b * nh, t, t))?;
        let dq = par_bmm(&ds, &tape.trunk.k)?;
        let dk = par_bmm(&ds.t()?, &tape.trunk.q)?;
        marks.mark(
            "bwd attention scores, softmax, values",
            4.0 * 2.0 * nf * (t * dim) as f64,
        );
        let dqkv = read(&dq, |dq| {
            read(&dk, |dk| {
                read(&dv, |dv| {
                    let mut out = vec![0f32; n * 3 * dim];
                    out.par_chunks_mut(3 * dim)
                        .enumerate()
                        .with_min_len(t)
                        .for_each(|(r, row)| {
                            let (bi, ti) = (r / t, r % t);
                            for hh in 0..nh {
                                let src = ((bi * nh + hh) * t + ti) * hd;
                                for e in 0..hd {
                                    let j = hh * hd + e;
                                    row[j] = dq[src + e] * scale;
                                    row[dim + j] = dk[src + e];
                                    row[2 * dim + j] = dv[src + e];
                                }
                            }
                        });
                    out
                })
            })
        })???;
        let dqkv = cpu_tensor(dqkv, (n, 3 * dim))?;
        let dbqkv = col_sum(&dqkv, 3 * dim)?;
        let dwqkv = values(&dqkv.t()?.matmul(&tape.trunk.a0)?)?;
        let da0 = (&da1 + dqkv.matmul(qkv_w)?)?;
        drop(da1);
        marks.mark("bwd attention q, k, v", 3.0 * 4.0 * nf * (dim * dim) as f64);

        // Encoder; positions are constants.
        let mut g = da0;
        let ne = hw.enc.len();
        let mut enc_grads = Vec::new();
        for i in (0..ne).rev() {
            let (w, bias) = &hw.enc[i];
            let dpre = act_grad(&g, &tape.trunk.enc[i], act)?;
            let input = if i == 0 {
                &tape.trunk.inp
            } else {
                &tape.trunk.enc[i - 1]
            };
            let db = col_sum(&dpre, bias.len())?;
            let dw = dpre.t()?.matmul(input)?;
            g = dpre.matmul(w)?;
            enc_grads.push((values(&dw)?, db));
        }
        marks.mark("bwd encoder", twice(&hw.enc));
        let dinp = values(&g)?;
        let (xw, iw) = (cfg.position_input(), cfg.input_dim());
        let mut dx = vec![0f32; n * xw];
        let mut dm = vec![0f32; n * c];
        for r in 0..n {
            for j in 0..c {
                let (i, o) = (r * c + j, r * ow + j);
                dx[r * xw + j] = dinp[r * iw + j] + m[i] * dout[o];
                dm[i] = dinp[r * iw + c + j] + dout[o] * (x[r * xw + j] - pred_v[o]);
            }
            dx[r * xw + c..(r + 1) * xw].copy_from_slice(&dinp[r * iw + 2 * c..(r + 1) * iw]);
        }

        // Flatten in `params()` order.
        for (dw, db) in enc_grads.into_iter().rev() {
            grads.push(dw);
            grads.push(db);
        }
        let dd = dim * dim;
        for part in 0..3 {
            grads.push(dwqkv[part * dd..(part + 1) * dd].to_vec());
            grads.push(dbqkv[part * dim..(part + 1) * dim].to_vec());
        }
        grads.push(values(&dwo)?);
        grads.push(dbo);
        let [db0, db1] = dbias;
        for (dir, (dwih, db)) in [(dwih0, db0), (dwih1, db1)].into_iter().enumerate() {
            grads.push(values(&dwih)?);
            grads.push(values(&dwhh.get(dir)?)?);
            grads.push(db.clone());
            grads.push(db);
        }
        for (dw, db) in dec_grads.into_iter().rev() {
            grads.push(dw);
            grads.push(db);
        }
        let flat = grads.concat();
        marks.mark("bwd input gradients, gather", 0.0);
        Ok((dx, dm, flat))
    }
}

impl CustomOp3 for NetOp {
    fn name(&self) -> &'static str {
        "mab-network"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        _s3: &CpuStorage,
        _l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        fn slice<'s>(s: &'s CpuStorage, l: &Layout) -> candle_core::Result<&'s [f32]> {
            let data = s.as_slice::<f32>()?;
            l.contiguous_offsets()
                .and_then(|(a, b)| data.get(a..b))
                .ok_or_else(|| candle_core::Error::Msg("mab: input not contiguous".into()))
        }
        let x = slice(s1, l1)?;
        let m = slice(s2, l2)?;
        let c = self.net.cfg.channels();
        let rows = self.batch * self.time;
        if x.len() != rows * self.net.cfg.position_input() || m.len() != rows * c {
            return Err(candle_core::Error::Msg(format!(
                "mab: {} positions and {} mask values for {} windows × {} frames × {c}",
                x.len(),
                m.len(),
                self.batch,
                self.time
            )));
        }
        // The whole pass runs on one of rayon's workers: its joins and parallel loops then
        // start from inside the pool instead of each waking a worker from outside (dozens of
        // thread hand-overs per call, which cost most at one thread).
        let (out, tape) = rayon::scope(|_| self.forward(x, m))?;
        if let Some(tape) = tape {
            if let Ok(mut slot) = self.saved.lock() {
                *slot = Some(tape);
            }
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((self.batch, self.time, self.net.cfg.output_dim())),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        mask: &Tensor,
        flat: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let slot = self
            .saved
            .lock()
            .map_err(|_| candle_core::Error::Msg("mab: saved state poisoned".into()))?;
        let tape = slot.as_ref().ok_or_else(|| {
            candle_core::Error::Msg("mab: backward without a recorded forward".into())
        })?;
        let (dx, dm, dw) = self.backward(tape, &values(x)?, &values(mask)?, &values(grad_res)?)?;
        if dw.len() != flat.elem_count() {
            return Err(candle_core::Error::Msg(format!(
                "mab: {} weight gradients for {} weights",
                dw.len(),
                flat.elem_count()
            )));
        }
        Ok((
            Some(cpu_tensor(dx, x.shape().clone())?),
            Some(cpu_tensor(dm, mask.shape().clone())?),
            Some(cpu_tensor(dw, flat.elem_count())?),
        ))
    }
}
