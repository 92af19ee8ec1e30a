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

use candle_core::{
    CpuStorage, CustomOp3, DType, Device, InplaceOp1, Layout, Shape, Storage, Tensor,
};
use candle_nn::{VarBuilder, VarMap};
use mab_motion::masks::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::attention::SelfAttention;
use crate::bilstm::{
    backward_panels, contiguous, fast_exp, forward_panels, lstm_backward, lstm_forward, BiLstm,
    Dims, LstmDirection, LstmTape, Projection, SavedTape,
};
use crate::simd::{wide, Panels};
// Lives in config (it needs no tensors, so the candle-free model-file decoder uses it too).
pub use crate::config::expected_shapes;
use crate::config::{Activation, Config, PositionEncoding};
use crate::error::{Error, Result};
use crate::profile::Marks;

pub use crate::dense::Dense;

mod adam;
mod attention_core;
mod fused;
mod init;

pub use adam::{Adam, StepNorms};
use fused::{cpu_tensor, values, NetOp};
pub use init::*;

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
        let op = NetOp::new(self, b, t, drop, record);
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

    /// [`Mab::forward`] for inference on overlapping windows: `frames[b·T + t]` names the
    /// frame in row `t` of window `b`, and rows naming the same frame must hold the same
    /// input (an error otherwise). The encoder and the attention's input products then run
    /// once per frame instead of once per row; the output is `forward`'s to rounding (the
    /// positions' share of q, k and v is added after the product instead of before). That
    /// share costs `T` rows of those products whenever the weights change, so this pays when
    /// windows overlap; a row's output does not depend on which other windows share the call.
    pub fn forward_frames(&self, x: &Tensor, mask: &Tensor, frames: &[usize]) -> Result<Tensor> {
        let (b, t) = self.check_input(x, mask)?;
        self.check_frames(b, t, frames)?;
        if !x.device().is_cpu() {
            return self.forward_reference(x, mask, None);
        }
        let x = x.to_dtype(DType::F32)?.contiguous()?;
        let mask = mask.to_dtype(DType::F32)?.contiguous()?;
        let op = NetOp::new(self, b, t, None, false).with_frames(frames.to_vec());
        let none = Tensor::zeros(1, DType::F32, &Device::Cpu)?;
        Ok(x.apply_op3_no_bwd(&mask, &none, &op)?)
    }

    fn check_frames(&self, b: usize, t: usize, frames: &[usize]) -> Result<()> {
        if frames.len() != b * t {
            return Err(Error::Shape(format!(
                "{} frame labels for {b} windows of {t} frames",
                frames.len()
            )));
        }
        Ok(())
    }

    /// [`Mab::forward`] without dropout, then once with dropout per generator in `rngs`
    /// (Monte Carlo dropout), for inference: the encoder, attention and BiLSTM, which the
    /// dropout comes after, run once, and only the decoder runs again, on every pass's rows
    /// stacked into one product. Pass `i`'s output is `forward(x, mask, Some(&mut rngs[i]))`'s
    /// (each generator advances as that call would advance it) except that rows (window ×
    /// frame, `b·T + t`) that `rows` leaves out keep the output without dropout. Without
    /// dropout in the config every pass is the plain output. `frames`, when given, is as
    /// [`Mab::forward_frames`]'s.
    pub fn forward_passes(
        &self,
        x: &Tensor,
        mask: &Tensor,
        rngs: &mut [DropoutRng],
        rows: Option<&[bool]>,
        frames: Option<&[usize]>,
    ) -> Result<Vec<Tensor>> {
        let (b, t) = self.check_input(x, mask)?;
        if let Some(f) = frames {
            self.check_frames(b, t, f)?;
        }
        if !x.device().is_cpu() || self.cfg.dropout <= 0.0 {
            let mut outs = vec![match frames {
                Some(f) => self.forward_frames(x, mask, f)?,
                None => self.forward(x, mask, None)?,
            }];
            for rng in rngs.iter_mut() {
                outs.push(self.forward(x, mask, Some(rng))?);
            }
            return Ok(outs);
        }
        let mut op = NetOp::new(self, b, t, None, false);
        if let Some(f) = frames {
            op = op.with_frames(f.to_vec());
        }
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
