//! The network's configuration: layer sizes, window and frame rate. Serialised as JSON into the
//! model file, so a checkpoint says what network it holds.
//!
//! Choices the paper leaves open, and ours:
//! - Input per frame: `points × 3` normalised positions with missing entries zeroed, then
//!   `points × 3` mask channels (1 = observed). The paper only multiplies the mask into the
//!   positions; with the mask as input a zero can never be mistaken for a position.
//!   Optionally (`stacked`, issue 11) classical fills follow as more groups of `points × 3`,
//!   each as its difference from the prior, and the network outputs a mixing weight per fill
//!   and channel beside its correction.
//! - Activation: LeakyReLU with slope 0.01 after every encoder layer and every decoder layer but
//!   the last, which is linear (positions are normalised to [−1, 1] but a linear output does not
//!   saturate near the edges the way tanh would).
//! - Position information: fixed sinusoidal encodings (Vaswani et al.) added to the encoder's
//!   output before the attention. Fixed rather than learned, so the network accepts windows of
//!   any length, including ones longer than it was trained on.
//! - Attention: 4 heads × 128 with a residual connection (the BiLSTM sees `x + attention(x)`).
//! - Dropout 0.4 on the BiLSTM's output (the paper puts its dropout "on the LSTM").

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Nonlinearity between fully connected layers.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Relu,
    LeakyRelu { slope: f32 },
    Tanh,
}

/// How the attention learns where a frame sits in the window.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum PositionEncoding {
    /// Fixed sin/cos encodings added to the attention's input.
    Sinusoidal,
    /// No position information (the BiLSTM still sees order).
    None,
}

/// The longest window a configuration may ask for (about nine minutes at 120 fps; the shipped
/// model's is 64 frames).
pub const MAX_WINDOW: usize = 1 << 16;

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default)]
pub struct Config {
    /// Points (joints taken as markers) per frame.
    pub points: usize,
    /// Coordinates per point.
    pub coords: usize,
    /// Output sizes of the encoder's fully connected layers; the last is the attention's width.
    pub encoder_hidden: Vec<usize>,
    pub attention_heads: usize,
    pub head_dim: usize,
    pub position: PositionEncoding,
    /// What the sinusoidal position encodings are multiplied by before they are added to the
    /// encoder's output. 1 is Vaswani et al.'s; a model file without the field has 1 (and 1
    /// is not written, so the files made before the field stay byte for byte the same).
    #[serde(default = "unit_scale", skip_serializing_if = "is_unit_scale")]
    pub position_scale: f32,
    /// Hidden units per direction of the bidirectional LSTM (its output is twice this).
    pub lstm_hidden: usize,
    /// Dropout probability on the BiLSTM's output, used in training only.
    pub dropout: f32,
    /// Output sizes of the decoder's hidden layers; a last layer to `points × coords` follows.
    pub decoder_hidden: Vec<usize>,
    pub activation: Activation,
    /// Frames per window in training and inference.
    pub window: usize,
    /// Capture rate the model was trained at (frames per second).
    pub fps: f32,
    /// Extra input groups of `points × coords` channels after the mask: the classical fills
    /// the model's normalisation names in `stacked` (each as its difference from the
    /// prior). The network then also outputs one mixing weight per fill and channel, so it
    /// can move each missing entry toward whichever fill it trusts there (see
    /// `train::filled`). 0 (the paper's input and output, and not written) by default.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub stacked: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

fn unit_scale() -> f32 {
    1.0
}

fn is_unit_scale(v: &f32) -> bool {
    *v == 1.0
}

impl Default for Config {
    fn default() -> Self {
        Config {
            points: 31,
            coords: 3,
            encoder_hidden: vec![256, 512, 512],
            attention_heads: 4,
            head_dim: 128,
            position: PositionEncoding::Sinusoidal,
            position_scale: 1.0,
            lstm_hidden: 256,
            dropout: 0.4,
            decoder_hidden: vec![512, 256],
            activation: Activation::LeakyRelu { slope: 0.01 },
            window: 64,
            fps: 120.0,
            stacked: 0,
        }
    }
}

impl Config {
    /// Position channels per frame (`points × coords`).
    pub fn channels(&self) -> usize {
        self.points * self.coords
    }

    /// Input width per frame of the first layer: positions, mask channels, then the
    /// stacked fills.
    pub fn input_dim(&self) -> usize {
        (2 + self.stacked) * self.channels()
    }

    /// Width per frame of the position input [`crate::network::Mab::forward`] takes: the
    /// positions, then the stacked fills.
    pub fn position_input(&self) -> usize {
        (1 + self.stacked) * self.channels()
    }

    pub fn output_dim(&self) -> usize {
        (1 + self.stacked) * self.channels()
    }

    /// Width of the attention (and of the encoder's last layer).
    pub fn model_dim(&self) -> usize {
        self.attention_heads * self.head_dim
    }

    /// Width of the BiLSTM's output (both directions).
    pub fn lstm_output(&self) -> usize {
        2 * self.lstm_hidden
    }

    /// Checks that the sizes fit together; every constructor calls it.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.points == 0 || self.coords == 0 {
            return bad(format!(
                "points ({}) and coords ({}) must be positive",
                self.points, self.coords
            ));
        }
        if self.encoder_hidden.is_empty() {
            return bad("the encoder needs at least one layer".into());
        }
        if let Some(i) = self.encoder_hidden.iter().position(|&h| h == 0) {
            return bad(format!("encoder layer {i} has width 0"));
        }
        if let Some(i) = self.decoder_hidden.iter().position(|&h| h == 0) {
            return bad(format!("decoder layer {i} has width 0"));
        }
        if self.attention_heads == 0 || self.head_dim == 0 {
            return bad("attention heads and head_dim must be positive".into());
        }
        // The sizes also come from model files: past this check every width and weight count
        // derived from them fits in a usize, so arithmetic on them cannot overflow.
        if self.weight_count().is_none() {
            return bad(format!(
                "layer sizes too large: the network's weight count overflows \
                 (points {}, coords {}, heads {} × {}, lstm_hidden {})",
                self.points, self.coords, self.attention_heads, self.head_dim, self.lstm_hidden
            ));
        }
        let last = self.encoder_hidden[self.encoder_hidden.len() - 1];
        if last != self.model_dim() {
            return bad(format!(
                "the encoder's last layer ({last}) must equal heads × head_dim ({} × {} = {})",
                self.attention_heads,
                self.head_dim,
                self.model_dim()
            ));
        }
        if !(self.position_scale.is_finite() && self.position_scale >= 0.0) {
            return bad(format!(
                "position_scale {} is not a finite number ≥ 0",
                self.position_scale
            ));
        }
        if self.position == PositionEncoding::Sinusoidal && !self.model_dim().is_multiple_of(2) {
            return bad(format!(
                "sinusoidal positions need an even width, not {}",
                self.model_dim()
            ));
        }
        if self.lstm_hidden == 0 {
            return bad("lstm_hidden must be positive".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout {} is not in [0, 1)", self.dropout));
        }
        if let Activation::LeakyRelu { slope } = self.activation {
            // The backward pass reads the derivative off the output's sign, which needs a
            // slope in [0, 1].
            if !(0.0..=1.0).contains(&slope) {
                return bad(format!("leaky ReLU slope {slope} is not in [0, 1]"));
            }
        }
        if self.window == 0 {
            return bad("window must be at least one frame".into());
        }
        // Inference allocates per window frame, and the window comes from the model file.
        if self.window > MAX_WINDOW {
            return bad(format!(
                "window of {} frames is over the limit of {MAX_WINDOW}",
                self.window
            ));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return bad(format!("fps {} must be positive", self.fps));
        }
        Ok(())
    }

    /// How many numbers the network's weights hold (every tensor of [`expected_shapes`]),
    /// `None` where that overflows a usize.
    pub fn weight_count(&self) -> Option<usize> {
        let mut total = 0usize;
        let mut dense = |i: usize, o: usize| -> Option<()> {
            total = total.checked_add(o.checked_mul(i)?.checked_add(o)?)?;
            Some(())
        };
        let channels = self.points.checked_mul(self.coords)?;
        let mut w = channels.checked_mul(self.stacked.checked_add(2)?)?;
        for &h in &self.encoder_hidden {
            dense(w, h)?;
            w = h;
        }
        let d = self.attention_heads.checked_mul(self.head_dim)?;
        for _ in 0..4 {
            dense(d, d)?;
        }
        w = self.lstm_hidden.checked_mul(2)?;
        let out = channels.checked_mul(self.stacked.checked_add(1)?)?;
        for &o in self.decoder_hidden.iter().chain([&out]) {
            dense(w, o)?;
            w = o;
        }
        let h = self.lstm_hidden;
        let gates = h.checked_mul(4)?;
        // Per direction: w_ih (4H, d), w_hh (4H, H), b_ih and b_hh (4H).
        let per_dir = gates
            .checked_mul(d)?
            .checked_add(gates.checked_mul(h)?)?
            .checked_add(gates.checked_mul(2)?)?;
        total.checked_add(per_dir.checked_mul(2)?)
    }

    /// The configuration as JSON (the form stored in the model file).
    pub fn to_json(&self) -> String {
        // Serialising plain numbers, strings and vectors cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }

    /// Parses and validates a configuration stored as JSON.
    pub fn from_json(text: &str) -> Result<Self> {
        let cfg: Config =
            serde_json::from_str(text).map_err(|e| Error::Config(format!("config JSON: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }
}

/// The name and shape of every weight the configuration's network has, without building it
/// (so a model file's claims can be checked before anything is allocated). Sizes saturate
/// rather than overflow: [`Config::validate`] refuses such a configuration, and a saturated
/// shape matches no file.
pub fn expected_shapes(cfg: &Config) -> BTreeMap<String, Vec<usize>> {
    let mut out = BTreeMap::new();
    let mut dense = |name: String, i: usize, o: usize| {
        out.insert(format!("{name}.weight"), vec![o, i]);
        out.insert(format!("{name}.bias"), vec![o]);
    };
    let channels = cfg.points.saturating_mul(cfg.coords);
    let groups = 1usize.saturating_add(cfg.stacked);
    let mut w = channels.saturating_mul(groups.saturating_add(1));
    for (i, &h) in cfg.encoder_hidden.iter().enumerate() {
        dense(format!("encoder.fc{i}"), w, h);
        w = h;
    }
    let d = cfg.attention_heads.saturating_mul(cfg.head_dim);
    for p in ["q_proj", "k_proj", "v_proj", "out_proj"] {
        dense(format!("attention.{p}"), d, d);
    }
    w = cfg.lstm_hidden.saturating_mul(2);
    let outs: Vec<usize> = cfg
        .decoder_hidden
        .iter()
        .copied()
        .chain([channels.saturating_mul(groups)])
        .collect();
    for (i, &o) in outs.iter().enumerate() {
        dense(format!("decoder.fc{i}"), w, o);
        w = o;
    }
    let h = cfg.lstm_hidden;
    let gates = h.saturating_mul(4);
    for dir in ["fwd", "bwd"] {
        out.insert(format!("bilstm.{dir}.w_ih"), vec![gates, d]);
        out.insert(format!("bilstm.{dir}.w_hh"), vec![gates, h]);
        out.insert(format!("bilstm.{dir}.b_ih"), vec![gates]);
        out.insert(format!("bilstm.{dir}.b_hh"), vec![gates]);
    }
    out
}
