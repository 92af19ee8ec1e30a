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
//! Initialisation and dropout draw from [`DropoutRng`], a seeded generator of our own, because
//! candle's CPU generator cannot be seeded and training must be reproducible.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::attention::SelfAttention;
use crate::bilstm::BiLstm;
use crate::config::{Activation, Config, PositionEncoding};
use crate::error::{Error, Result};

/// A fully connected layer, `y = x Wᵀ + b`, weights `weight (out, in)` and `bias (out)`.
#[derive(Clone, Debug)]
pub struct Dense {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl Dense {
    pub fn new(input: usize, output: usize, vb: VarBuilder) -> Result<Self> {
        // Zeros as the hint: a VarMap-backed builder would otherwise spend time drawing from
        // candle's unseeded generator, which `init_varmap` overwrites anyway.
        Ok(Dense {
            weight: vb.get_with_hints((output, input), "weight", Init::Const(0.0))?,
            bias: vb.get_with_hints(output, "bias", Init::Const(0.0))?,
        })
    }

    /// The same layer cut from the autograd graph (shares storage).
    pub fn detached(&self) -> Dense {
        Dense {
            weight: self.weight.detach(),
            bias: self.bias.detach(),
        }
    }

    /// `x: (N, in) -> (N, out)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?)
    }
}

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
pub fn sinusoidal_positions(t: usize, dim: usize, device: &Device) -> Result<Tensor> {
    let mut pe = vec![0f32; t * dim];
    for (ti, row) in pe.chunks_exact_mut(dim).enumerate() {
        for i in 0..dim / 2 {
            let freq = (10000f64).powf(-((2 * i) as f64) / dim as f64);
            let a = ti as f64 * freq;
            row[2 * i] = a.sin() as f32;
            row[2 * i + 1] = a.cos() as f32;
        }
    }
    Ok(Tensor::from_vec(pe, (t, dim), device)?)
}

/// A small, fast, seedable generator (xoshiro256**, seeded through SplitMix64) for
/// initialisation and dropout masks. Its state can be saved and restored so an interrupted
/// training run resumes with the same masks.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
pub struct DropoutRng {
    state: [u64; 4],
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl DropoutRng {
    pub fn new(seed: u64) -> Self {
        let mut s = seed;
        let state = [
            splitmix64(&mut s),
            splitmix64(&mut s),
            splitmix64(&mut s),
            splitmix64(&mut s),
        ];
        DropoutRng { state }
    }

    /// The generator's full state (for checkpoints).
    pub fn state(&self) -> [u64; 4] {
        self.state
    }

    pub fn from_state(state: [u64; 4]) -> Self {
        // An all-zero state would only ever yield zeros.
        if state == [0; 4] {
            return DropoutRng::new(0);
        }
        DropoutRng { state }
    }

    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.state;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)` with 24 bits of resolution.
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// An inverted-dropout mask: each entry `1 / (1 − p)` with probability `1 − p`, else 0.
    pub fn dropout_mask(&mut self, shape: &[usize], p: f32, device: &Device) -> Result<Tensor> {
        let n: usize = shape.iter().product();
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
        Ok(Tensor::from_vec(v, shape, device)?)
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
    /// This entry point trusts its input: values under the mask must be finite (0 × NaN is
    /// NaN). [`Mab::forward_checked`] validates and sanitises for untrusted data.
    pub fn forward(
        &self,
        x: &Tensor,
        mask: &Tensor,
        dropout: Option<&mut DropoutRng>,
    ) -> Result<Tensor> {
        let (b, t, c) = x.dims3()?;
        if c != self.cfg.channels() {
            return Err(Error::Shape(format!(
                "the model takes {} points × {} coordinates = {} channels per frame, got {c}",
                self.cfg.points,
                self.cfg.coords,
                self.cfg.channels()
            )));
        }
        if mask.dims() != x.dims() {
            return Err(Error::Shape(format!(
                "mask {:?} and positions {:?} differ",
                mask.dims(),
                x.dims()
            )));
        }
        if b == 0 || t == 0 {
            return Err(Error::Shape(format!(
                "empty input ({b} windows of {t} frames)"
            )));
        }
        let act = self.cfg.activation;
        let mut h = Tensor::cat(&[x, mask], 2)?.reshape((b * t, 2 * c))?;
        for layer in &self.encoder {
            h = activate(&layer.forward(&h)?, act)?;
        }
        let dim = self.cfg.model_dim();
        let mut h = h.reshape((b, t, dim))?;
        if self.cfg.position == PositionEncoding::Sinusoidal {
            h = h.broadcast_add(&sinusoidal_positions(t, dim, x.device())?)?;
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
        let pred = h.reshape((b, t, c))?;
        let keep = (mask * x)?;
        let fill = (mask.affine(-1.0, 1.0)? * pred)?;
        Ok((keep + fill)?)
    }

    /// [`Mab::forward`] without dropout, for untrusted input: checks shapes, that the mask
    /// holds only 0 and 1, and that every observed value is finite (naming the first bad
    /// window, frame and channel); values under the mask are ignored whatever they hold.
    pub fn forward_checked(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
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
