//! Training on the CMU clips: `λ·Loss_p + (1 − λ)·Loss_b` (the paper's equations 4–6), Adam,
//! seeded initialisation, data and dropout, a validation loss per epoch, a CSV log,
//! checkpoints after every epoch and resume.
//!
//! The loss, our reading of the paper:
//! - Both terms are computed in the preprocessing's local space (root-centred facing frame,
//!   scaled to the reference height, units ≈ metres of the reference actor): the network's
//!   normalised output is mapped back through the per-coordinate scale and centre (a
//!   differentiable affine map). In that space distances are isotropic, so `Loss_p` follows
//!   the benchmark's RMSE and `Loss_b` its bone-length error (both up to the clip's scale).
//! - `Loss_p` is the mean squared coordinate error over the **missing** entries of the batch.
//!   Observed entries are copied through by the network, so their error is zero; averaging
//!   over all entries would only scale the loss by a missing fraction that changes from batch
//!   to batch.
//! - `Loss_b` is the mean absolute difference between each bone's length in the output and
//!   the clip's bone length (from the ground truth, scaled like the clip), over the (frame,
//!   bone) pairs with at least one missing end, using the model's parents (the CMU hierarchy).
//!
//! Adam: `candle_nn::AdamW` with `weight_decay: 0.0` is exactly plain Adam, but its moments
//! are private and cannot be checkpointed; the network's [`Adam`] performs the same update
//! (checked against `AdamW` in its tests) with its moments in the open.
//!
//! Missing entries hold zero at the network's input (the paper) or the linear fill across the
//! gap, or the classical blend fill ([`Prior`]). With a residual prior the output is a
//! correction added to that fill, and a fresh network starts with its last layer scaled down
//! ([`RESIDUAL_OUTPUT_SCALE`]), i.e. close to the classical fill.
//!
//! Reproducibility: the weights come from [`init_varmap`] (seeded); epoch `e` masks and cuts
//! its windows with a generator seeded by `(seed, e)`, shuffles with another, and draws its
//! dropout masks from a [`DropoutRng`] seeded by `(seed, e)`. So the whole random state at an
//! epoch boundary is `(seed, epoch)`, which the checkpoint holds with the weights and Adam's
//! moments; a resumed run continues exactly as an uninterrupted one.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use mab_motion::masks::Rng;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::data::{self, stream_seed, Batch, ClipData, Windows};
use crate::error::{Error, Result};
use crate::modelfile::{self, ModelFile};
use crate::network::{
    init_varmap, io_layer_prefixes, locked_vars, same_dims, Adam, DropoutRng, Mab,
};
use crate::preprocess::{Layout, Normalisation, Prior};

/// Where the starting weights come from.
#[derive(Clone, Debug, PartialEq)]
pub enum Init {
    /// The model embedded in the library.
    Default,
    /// A model file.
    File(PathBuf),
}

#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// The shared data folder (holding `cmu/subjects`).
    pub data: PathBuf,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub lambda: f64,
    pub seed: u64,
    /// The model file written at the end (the best validation epoch's weights).
    pub out: PathBuf,
    /// Start from a trained model (fine-tuning) rather than from seeded weights; its config
    /// and normalisation are kept.
    pub init: Option<Init>,
    /// Continue from the checkpoint in `checkpoint_dir` when there is one.
    pub resume: bool,
    pub checkpoint_dir: PathBuf,
    /// The network to train (ignored with `init` or when resuming: theirs is kept).
    pub config: Config,
    /// Train on these clips only (default: every clip that is neither test nor validation).
    pub clips: Option<Vec<String>>,
    /// Validation clips (default: [`data::VALIDATION_CLIPS`]).
    pub validation: Vec<String>,
    /// At most this many steps per epoch (default: one pass over the epoch's windows).
    pub max_steps_per_epoch: Option<usize>,
    /// What missing entries hold at the network's input (a fresh model's choice; a model
    /// started from a file or checkpoint keeps its own).
    pub prior: Prior,
    /// Start no epoch after this many seconds of this run (the model file is still written,
    /// from the best epoch so far).
    pub max_seconds: Option<f64>,
    /// Write the model file's weights as f16 (half the size; the shipped default model).
    pub f16: bool,
    /// Clip each step's gradients to this global L2 norm (`None`: no clipping).
    pub max_grad_norm: Option<f64>,
    /// Mask variants the epochs cycle through (`None`: [`data::MaskCache`]'s default).
    pub mask_variants: Option<u64>,
    /// Classical fills given to a fresh network as extra input channels beside its prior
    /// ([`Normalisation::stacked`]); a model started from a file or checkpoint keeps its own.
    pub stacked: Vec<mab_motion::fill::Method>,
    /// Project the prior's and the stacked fills onto each clip's observed bone lengths
    /// ([`Normalisation::project_fills`]); a model started from a file or checkpoint that
    /// does not is switched to it.
    pub project_fills: bool,
    /// Which benchmark settings the training masks draw from.
    pub masks: data::MaskFamily,
    /// Train on every training clip and its mirror image too ([`data::mirrored`]).
    pub mirror: bool,
    /// Also train on every training clip (and mirror image) played at these speeds
    /// ([`data::at_speed`]); empty: none.
    pub speeds: Vec<f64>,
    /// Ramp the learning rate up linearly over the optimiser's first `warmup` steps. A run
    /// from `init` starts with empty Adam moments, whose first steps move every weight by
    /// about `lr` whatever its gradient: a jolt to a trained network. 0: no ramp.
    pub warmup: usize,
    /// With `init`: switch the model to `prior` when its own differs (e.g. from a model that
    /// predicts positions to a correction over `blend`). Its last layer is then scaled down
    /// as a fresh network's is, and its output scale measured anew on the first windows.
    pub switch_prior: bool,
}

impl TrainOptions {
    /// The paper's settings: batch 96, learning rate 1e-3, λ = 0.95; the default network.
    pub fn new(data: PathBuf, out: PathBuf, checkpoint_dir: PathBuf) -> TrainOptions {
        TrainOptions {
            data,
            epochs: 10,
            batch: 96,
            lr: 1e-3,
            lambda: 0.95,
            seed: 0,
            out,
            init: None,
            resume: false,
            checkpoint_dir,
            config: Config::default(),
            clips: None,
            validation: data::VALIDATION_CLIPS
                .iter()
                .map(|s| s.to_string())
                .collect(),
            max_steps_per_epoch: None,
            prior: Prior::Blend,
            max_seconds: None,
            f16: false,
            max_grad_norm: None,
            mask_variants: None,
            stacked: Vec::new(),
            project_fills: false,
            masks: data::MaskFamily::Mixed,
            mirror: false,
            speeds: Vec::new(),
            warmup: 0,
            switch_prior: false,
        }
    }
}

/// What the callback is told.
#[derive(Clone, Debug)]
pub struct Progress {
    /// 0-based epoch.
    pub epoch: usize,
    pub epochs: usize,
    /// Steps done in this epoch.
    pub step: usize,
    pub steps: usize,
    /// The last step's training loss.
    pub loss: f64,
    /// Set once the epoch's validation is done.
    pub validation_loss: Option<f64>,
    /// With the validation: the network's RMSE over the validation windows' missing entries
    /// and its prior's, millimetres.
    pub validation_rmse_mm: Option<(f64, f64)>,
    pub step_seconds: f64,
    pub elapsed_seconds: f64,
}

impl Progress {
    /// The step as a line of a training log: `epoch E step S/N loss L (T s/step)`, the epoch
    /// counted from 1.
    pub fn step_line(&self) -> String {
        let (epoch, step, steps) = (self.epoch + 1, self.step, self.steps);
        let (loss, seconds) = (self.loss, self.step_seconds);
        format!("epoch {epoch} step {step}/{steps} loss {loss:.6} ({seconds:.2} s/step)")
    }
}

/// One epoch of the log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// 1-based: the number of epochs done after it.
    pub epoch: usize,
    pub steps: usize,
    pub train_loss: f64,
    pub train_loss_p: f64,
    pub train_loss_b: f64,
    /// The prior's loss on the same training batches (see [`StepLoss::prior`]).
    #[serde(default)]
    pub train_prior_loss: f64,
    pub val_loss: f64,
    pub val_loss_p: f64,
    pub val_loss_b: f64,
    /// RMSE over the validation windows' missing coordinates, millimetres.
    pub val_rmse_mm: f64,
    pub seconds: f64,
    /// Adam steps taken by the end of this epoch (over the whole run, resumes included).
    #[serde(default)]
    pub total_steps: usize,
    /// The prior's own RMSE over the same validation entries, millimetres (what the network
    /// corrects).
    #[serde(default)]
    pub val_prior_rmse_mm: f64,
    /// The RMS of the network's correction (its fill minus its prior's) over the same
    /// entries, millimetres: 0 for a network that leaves the prior as it is.
    #[serde(default)]
    pub val_correction_rms_mm: f64,
    /// Per layer ([`layer_of`]), the mean over the epoch's steps of the gradient's L2 norm
    /// and of the update's norm over the weights' norm.
    #[serde(default)]
    pub layers: Vec<LayerNorms>,
}

/// One layer's figures in an [`EpochRecord`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerNorms {
    pub layer: String,
    pub grad_norm: f64,
    pub update_ratio: f64,
}

/// The layer a variable belongs to: its name without the last component
/// (`encoder.fc0.weight` → `encoder.fc0`, `bilstm.fwd.w_ih` → `bilstm.fwd`).
pub fn layer_of(name: &str) -> &str {
    name.rsplit_once('.').map_or(name, |(l, _)| l)
}

/// The per-layer norms of one Adam step, `names` being the variables' names in Adam's order.
fn step_layer_norms(adam: &Adam, names: &[String]) -> Vec<LayerNorms> {
    let mut out: Vec<(String, [f64; 3])> = Vec::new();
    for (n, s) in names.iter().zip(&adam.last) {
        let l = layer_of(n);
        if out.last().is_none_or(|(k, _)| k != l) {
            out.push((l.to_string(), [0.0; 3]));
        }
        if let Some((_, acc)) = out.last_mut() {
            acc[0] += s.grad * s.grad;
            acc[1] += s.update * s.update;
            acc[2] += s.weight * s.weight;
        }
    }
    out.into_iter()
        .map(|(layer, a)| LayerNorms {
            layer,
            grad_norm: a[0].sqrt(),
            update_ratio: a[1].sqrt() / a[2].sqrt().max(1e-30),
        })
        .collect()
}

/// What one training step gives back.
#[derive(Clone, Copy, Debug)]
pub struct StepLoss {
    pub total: f64,
    pub position: f64,
    pub bone: f64,
    /// The loss of the prior alone (no correction) on the same batch: the loss's units make
    /// it 1 on the first epoch's windows, but batches differ (a mask that hides a limb over
    /// a long gap is harder than one that hides a few markers), so progress is the ratio.
    pub prior: f64,
}

/// One training step: the network's forward pass (dropout from `dropout` when given), the
/// loss, the backward pass and Adam's update. The one step `train`, the C ABI's fine-tuning
/// and the overfit tests run. The caller checks the loss is finite.
pub fn train_step(
    mab: &Mab,
    adam: &mut Adam,
    space: &LossSpace,
    batch: &Batch,
    lambda: f64,
    dropout: Option<&mut DropoutRng>,
) -> Result<StepLoss> {
    let device = Device::Cpu;
    let bt = BatchTensors::new(batch, space, &device)?;
    let out = mab.forward(&bt.input, &bt.mask, dropout)?;
    let (total, lp, lb, _) = loss(&out, &bt, space, lambda)?;
    let grads = total.backward()?;
    adam.step(&grads)?;
    let prior = loss(&prior_output(&bt, space)?, &bt, space, lambda)?.0;
    Ok(StepLoss {
        total: scalar(&total)?,
        position: scalar(&lp)?,
        bone: scalar(&lb)?,
        prior: scalar(&prior)?,
    })
}

/// The learning rate of the optimiser's step `taken + 1`: `lr` scaled by `(taken + 1) /
/// warmup` until the ramp is done. A function of the optimiser's own step count, so a
/// resumed run continues the ramp where it was.
pub fn warmed_lr(lr: f64, warmup: usize, taken: u64) -> f64 {
    if warmup == 0 {
        return lr;
    }
    lr * ((taken + 1) as f64 / warmup as f64).min(1.0)
}

/// The loss scales of a run and, for a fresh model over a residual prior, its output scale:
/// both from the run's first-epoch training windows.
pub fn calibrate(
    windows: &Windows,
    layout: &Layout,
    norm: &mut Normalisation,
    fresh: bool,
) -> LossScales {
    if fresh && norm.prior.residual() {
        norm.output_scale = residual_output_scale(windows);
    }
    LossScales::measure(windows, layout, norm)
}

/// The prior's RMSE over `windows`' missing coordinates, millimetres.
pub fn prior_rmse_mm(windows: &Windows, norm: &Normalisation) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0.0f64);
    for (w, k, d) in prior_errors(windows) {
        sum += (d * norm.scale[k] * windows.metres_per_unit[w] as f64).powi(2);
        n += 1.0;
    }
    (sum / n.max(1.0)).sqrt() * 1000.0
}

#[derive(Clone, Debug)]
pub struct TrainReport {
    pub history: Vec<EpochRecord>,
    /// 1-based epoch whose weights went into the model file.
    pub best_epoch: Option<usize>,
    pub cancelled: bool,
    /// The model file, when one was written.
    pub out: Option<PathBuf>,
    /// Seconds spent in this call.
    pub wall_seconds: f64,
    pub mean_step_seconds: f64,
    pub train_clips: usize,
    pub validation_clips: usize,
    pub validation_windows: usize,
    /// The validation loss of the starting weights (NaN without validation clips).
    pub initial_val_loss: f64,
}

/// Adam's ε in training. The usual 1e-8 assumes gradients far above it; ours are not: the
/// loss is in metres² of a well-filled clip (about 3e-4 over a classical prior), and with the
/// residual prior's zeroed output layer the gradients reaching the encoder start near 1e-9
/// (measured: Adam's second moment 1e-16 to 1e-18 there), so `m / (√v + 1e-8)` held every
/// layer but the last almost still and training over the blend prior learned nothing in
/// hundreds of steps. At 1e-12 Adam is again what it is meant to be, a step of about `lr`
/// whatever the gradient's scale.
pub const ADAM_EPSILON: f64 = 1e-12;

/// The network's [`Adam`] over every variable of `vm`, in name order, with the names (the
/// checkpoint keys of its moments), with [`ADAM_EPSILON`].
pub fn adam_over(vm: &VarMap, lr: f64) -> Result<(Adam, Vec<String>)> {
    let data = locked_vars(vm)?;
    let mut names: Vec<String> = data.keys().cloned().collect();
    names.sort();
    let vars = names.iter().map(|n| data[n].clone()).collect();
    let mut adam = Adam::new(vars, lr);
    adam.eps = ADAM_EPSILON;
    Ok((adam, names))
}

/// The loss's units, measured once per run on its training windows (the first epoch's): the
/// prior's own errors. `Loss_p` is the mean squared position error over the missing
/// coordinates divided by [`LossScales::position`], `Loss_b` the mean squared bone-length error
/// over the bones with a missing end divided by [`LossScales::bone`]; so the prior alone
/// scores 1 in each (a network that halves the prior's squared error scores 0.5), the two
/// terms are of one size whatever the data's units, and `λ` weighs them as the paper means.
/// (The first version summed metres² and absolute metres: on a well-filled batch the bone
/// term was 300× the position term, and a fixed batch could not be fitted.)
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossScales {
    /// The prior's mean squared error over the missing coordinates, local units².
    pub position: f64,
    /// The prior's mean squared bone-length error over the bones with a missing end, local
    /// units².
    pub bone: f64,
}

/// Local coordinates of one window's frame `f` (channel-major rows of `c`), from normalised.
fn to_local(v: &[f32], norm: &Normalisation, c: usize) -> f64 {
    norm.decode(c, v[c] as f64)
}

/// Every missing entry of `windows`: its window, its coordinate and the prior's error there
/// (input minus ground truth), normalised units.
fn prior_errors(windows: &Windows) -> impl Iterator<Item = (usize, usize, f64)> + '_ {
    let c = windows.channels.max(1);
    let per_window = windows.window * c;
    windows
        .mask
        .iter()
        .enumerate()
        .filter(|(_, m)| **m == 0.0)
        .map(move |(i, _)| {
            let d = windows.x[i] as f64 - windows.target[i] as f64;
            (i / per_window.max(1), i % c, d)
        })
}

impl LossScales {
    /// The prior's errors over `windows` (what the network's input holds where entries are
    /// missing, against the ground truth). Floored so that a set the prior fills perfectly
    /// still gives finite losses.
    pub fn measure(windows: &Windows, layout: &Layout, norm: &Normalisation) -> LossScales {
        let c = windows.channels;
        // Position: the decoded difference is the normalised one times the coordinate's scale.
        let (mut sp, mut np) = (0.0f64, 0.0f64);
        for (_, k, d) in prior_errors(windows) {
            sp += (d * norm.scale[k]).powi(2);
            np += 1.0;
        }
        let (mut sb, mut nb) = (0.0f64, 0.0f64);
        let bones: Vec<(usize, usize)> = layout
            .parents
            .iter()
            .enumerate()
            .filter_map(|(j, p)| p.map(|p| (j, p)))
            .collect();
        let rows = windows.x.len() / c.max(1);
        for r in 0..rows {
            let x = &windows.x[r * c..(r + 1) * c];
            let m = &windows.mask[r * c..(r + 1) * c];
            let w = r / windows.window;
            for &(j, p) in &bones {
                if m[j * 3] != 0.0 && m[p * 3] != 0.0 {
                    continue;
                }
                let len = (0..3)
                    .map(|a| {
                        let d = to_local(x, norm, j * 3 + a) - to_local(x, norm, p * 3 + a);
                        d * d
                    })
                    .sum::<f64>()
                    .sqrt();
                let e = len - windows.bones[w * windows.points + j] as f64;
                sb += e * e;
                nb += 1.0;
            }
        }
        // A millimetre at the reference height, squared: the floor.
        let floor = 1e-6;
        LossScales {
            position: (sp / np.max(1.0)).max(floor),
            bone: (sb / nb.max(1.0)).max(floor),
        }
    }
}

/// The output scale of a fresh model over a residual prior (see
/// [`Normalisation::output_scale`]): the root mean square of the prior's error over all the
/// missing entries of `windows`, normalised units, the same for every coordinate (floored at
/// 1e-4). One value rather than one per coordinate: a coordinate the first windows rarely hide
/// got a scale of a thousandth, which capped the corrections the network could make there
/// when a later mask hid it over a long gap (measured on 4 windows under 8 masks: 200 steps
/// took the summed loss from 70.6 to 32.9 with per-coordinate scales, to 11.3 with one).
pub fn residual_output_scale(windows: &Windows) -> Vec<f64> {
    let (mut sum, mut count) = (0.0f64, 0.0f64);
    for (_, _, d) in prior_errors(windows) {
        sum += d * d;
        count += 1.0;
    }
    vec![(sum / count.max(1.0)).sqrt().max(1e-4); windows.channels]
}

/// Constants of the loss: the de-normalisation, the output scale, the bones and the units.
pub struct LossSpace {
    scale: Tensor,
    centre: Tensor,
    /// `(1, 1, C)`: what the network's output for a missing entry is multiplied by.
    gain: Tensor,
    children: Tensor,
    parents: Tensor,
    child_list: Vec<usize>,
    parent_list: Vec<usize>,
    points: usize,
    residual: bool,
    /// [`Normalisation::stacked_scale`].
    stacked_scale: f64,
    pub scales: LossScales,
}

impl LossSpace {
    pub fn new(
        layout: &Layout,
        norm: &Normalisation,
        scales: LossScales,
        device: &Device,
    ) -> Result<LossSpace> {
        let c = layout.points() * 3;
        let f = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
        let (child_list, parent_list): (Vec<usize>, Vec<usize>) = layout
            .parents
            .iter()
            .enumerate()
            .filter_map(|(j, p)| p.map(|p| (j, p)))
            .unzip();
        let idx = |v: &[usize]| v.iter().map(|i| *i as u32).collect::<Vec<u32>>();
        let gain: Vec<f32> = (0..c).map(|k| norm.output_gain(k) as f32).collect();
        Ok(LossSpace {
            scale: Tensor::from_vec(f(&norm.scale), (1, 1, c), device)?,
            centre: Tensor::from_vec(f(&norm.centre), (1, 1, c), device)?,
            gain: Tensor::from_vec(gain, (1, 1, c), device)?,
            children: Tensor::new(idx(&child_list), device)?,
            parents: Tensor::new(idx(&parent_list), device)?,
            child_list,
            parent_list,
            points: layout.points(),
            residual: norm.prior.residual(),
            stacked_scale: norm.stacked_scale,
            scales,
        })
    }
}

/// A batch on the device, with what the loss needs.
pub struct BatchTensors {
    /// `(B, T, C)` the positions (the prior where missing).
    pub x: Tensor,
    /// What the network takes: `x`, then the stacked fills when the model has them.
    pub input: Tensor,
    /// `(B, T, stacked, C)` each stacked fill minus `x`, normalised units (0 where observed).
    stacked: Option<Tensor>,
    pub mask: Tensor,
    target: Tensor,
    /// `(B, 1, bones)` clip bone lengths.
    bones: Tensor,
    /// `(B, T, bones)` 1 where a bone has a missing end.
    bone_weight: Tensor,
    /// `(B, 1, 1)` metres per local unit.
    metres: Tensor,
    missing: f64,
    weighted_bones: f64,
}

impl BatchTensors {
    pub fn new(b: &Batch, space: &LossSpace, device: &Device) -> Result<BatchTensors> {
        let (n, t, c) = (b.len(), b.window, b.channels);
        let nb = space.child_list.len();
        let missing = b.mask.iter().filter(|m| **m == 0.0).count() as f64;
        let mut bone_weight = vec![0f32; n * t * nb];
        for (row, w) in bone_weight.chunks_exact_mut(nb).enumerate() {
            let m = &b.mask[row * c..(row + 1) * c];
            for (k, (cj, pj)) in space.child_list.iter().zip(&space.parent_list).enumerate() {
                if m[cj * 3] == 0.0 || m[pj * 3] == 0.0 {
                    w[k] = 1.0;
                }
            }
        }
        let weighted_bones = bone_weight.iter().map(|w| *w as f64).sum();
        let bones: Vec<f32> = (0..n)
            .flat_map(|i| {
                space
                    .child_list
                    .iter()
                    .map(move |j| b.bones[i * space.points + j])
            })
            .collect();
        let x = Tensor::from_slice(&b.x, (n, t, c), device)?;
        let (input, stacked) = if b.stacked > 0 {
            let e = Tensor::from_slice(&b.extra, (n, t, b.stacked * c), device)?;
            let d = e
                .reshape((n, t, b.stacked, c))?
                .affine(1.0 / space.stacked_scale, 0.0)?;
            (Tensor::cat(&[&x, &e], 2)?, Some(d))
        } else {
            (x.clone(), None)
        };
        Ok(BatchTensors {
            x,
            input,
            stacked,
            mask: Tensor::from_slice(&b.mask, (n, t, c), device)?,
            target: Tensor::from_slice(&b.target, (n, t, c), device)?,
            bones: Tensor::from_vec(bones, (n, 1, nb), device)?,
            bone_weight: Tensor::from_vec(bone_weight, (n, t, nb), device)?,
            metres: Tensor::from_slice(&b.metres_per_unit, (n, 1, 1), device)?,
            missing,
            weighted_bones,
        })
    }
}

/// The network's output as positions: observed entries as they are, missing ones the
/// output (times the output scale, plus the prior with a residual prior). Normalised units.
///
/// With stacked fills the output's first `C` channels are the correction and the rest one
/// weight per fill and channel: a missing entry becomes `prior + gain·correction +
/// Σ_k w_k·(fill_k − prior)`, so the network can move it toward whichever fill it trusts.
pub fn filled(out: &Tensor, batch: &BatchTensors, space: &LossSpace) -> Result<Tensor> {
    let c = space.points * 3;
    let main = out.narrow(2, 0, c)?;
    if !space.residual {
        return Ok(main);
    }
    let miss = batch.mask.affine(-1.0, 1.0)?;
    // out = mask·x + miss·pred, so out·(mask + miss·gain) = mask·x + miss·gain·pred.
    let g = batch
        .mask
        .broadcast_add(&miss.broadcast_mul(&space.gain)?)?;
    let mut q = ((main * g)? + (&miss * &batch.x)?)?;
    if let Some(d) = &batch.stacked {
        let (n, t, k, _) = d.dims4()?;
        let w = out.narrow(2, c, k * c)?.reshape((n, t, k, c))?;
        q = (q + ((w * d)?.sum(2)? * &miss)?)?;
    }
    Ok(q)
}

/// The network output that leaves the prior as it is: zero corrections (and mixing
/// weights) with a residual prior, the input itself (which holds the prior) otherwise.
pub fn prior_output(batch: &BatchTensors, space: &LossSpace) -> Result<Tensor> {
    Ok(if space.residual {
        let keep = (&batch.x * &batch.mask)?;
        match &batch.stacked {
            Some(d) => {
                let (n, t, k, c) = d.dims4()?;
                Tensor::cat(
                    &[
                        &keep,
                        &Tensor::zeros((n, t, k * c), keep.dtype(), keep.device())?,
                    ],
                    2,
                )?
            }
            None => keep,
        }
    } else {
        batch.x.clone()
    })
}

/// The loss of one batch's output (see [`LossScales`]): `(total, Loss_p, Loss_b)` as scalar
/// tensors, plus the sum of squared errors in metres² over the missing coordinates.
pub fn loss(
    out: &Tensor,
    batch: &BatchTensors,
    space: &LossSpace,
    lambda: f64,
) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
    let (n, t, c) = batch.x.dims3()?;
    let local = |v: &Tensor| -> Result<Tensor> {
        Ok(v.broadcast_mul(&space.scale)?
            .broadcast_add(&space.centre)?)
    };
    let miss = batch.mask.affine(-1.0, 1.0)?;
    let q = local(&filled(out, batch, space)?)?;
    let qt = local(&batch.target)?;
    let diff = ((&q - &qt)? * miss)?;
    let loss_p = (diff.sqr()?.sum_all()? / (batch.missing.max(1.0) * space.scales.position))?;
    let sq_m = diff.broadcast_mul(&batch.metres)?.sqr()?.sum_all()?;
    let q4 = q.reshape((n, t, c / 3, 3))?;
    let d = (q4.index_select(&space.children, 2)? - q4.index_select(&space.parents, 2)?)?;
    let len = (d.sqr()?.sum(3)? + 1e-12)?.sqrt()?;
    let err = len.broadcast_sub(&batch.bones)?.sqr()?;
    let loss_b = ((err * &batch.bone_weight)?.sum_all()?
        / (batch.weighted_bones.max(1.0) * space.scales.bone))?;
    let total = ((&loss_p * lambda)? + (&loss_b * (1.0 - lambda))?)?;
    Ok((total, loss_p, loss_b, sq_m))
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// Validation over fixed windows, no dropout: `(loss, Loss_p, Loss_b, RMSE mm, correction RMS
/// mm)`, each the mean over every missing entry / weighted bone of the set. The correction is
/// how far the network moves the missing entries from its prior.
pub fn validate(
    mab: &Mab,
    windows: &Windows,
    space: &LossSpace,
    lambda: f64,
    batch: usize,
) -> Result<(f64, f64, f64, f64, f64)> {
    let device = Device::Cpu;
    let (mut sp, mut sb, mut sm, mut np, mut nb) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut sc = 0.0;
    let idx: Vec<usize> = (0..windows.len()).collect();
    for chunk in idx.chunks(batch.max(1)) {
        let b = windows.gather(chunk);
        let bt = BatchTensors::new(&b, space, &device)?;
        let out = mab.forward(&bt.input, &bt.mask, None)?;
        let (_, lp, lb, sq) = loss(&out, &bt, space, lambda)?;
        sp += scalar(&lp)? * bt.missing.max(1.0);
        sb += scalar(&lb)? * bt.weighted_bones.max(1.0);
        sm += scalar(&sq)?;
        let moved = (filled(&out, &bt, space)? - filled(&prior_output(&bt, space)?, &bt, space)?)?
            .broadcast_mul(&space.scale)?
            .broadcast_mul(&bt.metres)?;
        sc += scalar(&moved.sqr()?.sum_all()?)?;
        np += bt.missing;
        nb += bt.weighted_bones;
    }
    let lp = sp / np.max(1.0);
    let lb = sb / nb.max(1.0);
    Ok((
        lambda * lp + (1.0 - lambda) * lb,
        lp,
        lb,
        (sm / np.max(1.0)).sqrt() * 1000.0,
        (sc / np.max(1.0)).sqrt() * 1000.0,
    ))
}

/// Checkpoint metadata (JSON, inside the safetensors header).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub version: u32,
    /// Epochs completed.
    pub epoch: usize,
    pub adam_t: usize,
    pub seed: u64,
    pub lr: f64,
    pub lambda: f64,
    pub batch: usize,
    pub config: Config,
    pub normalisation: serde_json::Value,
    pub history: Vec<EpochRecord>,
    pub best_epoch: Option<usize>,
    pub best_val_loss: Option<f64>,
    /// The dropout generator's state after the last epoch (the next epoch reseeds from
    /// `(seed, epoch)`; kept for the record).
    pub dropout_state: [u64; 4],
    pub train_clips: Vec<String>,
    pub validation_clips: Vec<String>,
    /// The loss's units (measured anew on every start; kept for the record).
    #[serde(default)]
    pub loss_scales: Option<LossScales>,
    /// The family the training masks were drawn from ([`data::MaskFamily::name`]; absent in
    /// checkpoints written before it was recorded). A resume must draw from the same one.
    #[serde(default)]
    pub masks: Option<String>,
    /// Whether the training clips' mirror images were trained on too (absent: no).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub mirror: bool,
    /// The speeds the training clips were also played at (absent: none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub speeds: Vec<f64>,
}

const CHECKPOINT: &str = "last.safetensors";
const BEST: &str = "best.safetensors";
const LOG: &str = "train_log.csv";
const META_KEY: &str = "mab_checkpoint";

/// The path of the checkpoint a resume reads.
pub fn checkpoint_path(dir: &Path) -> PathBuf {
    dir.join(CHECKPOINT)
}

fn var_tensors(vm: &VarMap) -> Result<Vec<(String, Tensor)>> {
    let data = locked_vars(vm)?;
    let mut v = Vec::with_capacity(data.len());
    for (k, var) in data.iter() {
        v.push((k.clone(), var.as_tensor().copy()?));
    }
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// Writes `tensors` with `meta` to `path` atomically (a temporary file, then a rename).
fn write_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    meta: Option<String>,
) -> Result<()> {
    let info = meta.map(|m| HashMap::from([(META_KEY.to_string(), m)]));
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), info)
        .map_err(|e| Error::Invalid(format!("serialising {}: {e}", path.display())))?;
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, &bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))?;
    Ok(())
}

/// Rounds the training state to what a checkpoint stores: weights to f16, Adam's moments to
/// bf16 (the second moment reaches 1e-18, below f16's range). The run that wrote the
/// checkpoint goes on from the rounded state, so a resumed run is the same as one that never
/// stopped; the checkpoint stays at 2 bytes a value (about 21 MB for the paper's network).
fn round_state(vm: &VarMap, adam: &mut Adam) -> Result<()> {
    {
        let data = locked_vars(vm)?;
        for var in data.values() {
            let t = var.as_tensor().to_dtype(DType::F16)?.to_dtype(DType::F32)?;
            var.set(&t)?;
        }
    }
    let round = |v: &mut Vec<f32>| {
        for x in v.iter_mut() {
            *x = half::bf16::from_f32(*x).to_f32();
        }
    };
    adam.m.iter_mut().for_each(round);
    adam.v.iter_mut().for_each(round);
    Ok(())
}

fn save_checkpoint(
    dir: &Path,
    vm: &VarMap,
    adam: &Adam,
    names: &[String],
    meta: &CheckpointMeta,
) -> Result<()> {
    let mut tensors = Vec::new();
    for (k, t) in var_tensors(vm)? {
        tensors.push((format!("model/{k}"), t.to_dtype(DType::F16)?));
    }
    for (i, n) in names.iter().enumerate() {
        let shape = adam.vars()[i].shape().clone();
        let dev = &Device::Cpu;
        tensors.push((
            format!("adam_m/{n}"),
            Tensor::from_slice(&adam.m[i], &shape, dev)?.to_dtype(DType::BF16)?,
        ));
        tensors.push((
            format!("adam_v/{n}"),
            Tensor::from_slice(&adam.v[i], &shape, dev)?.to_dtype(DType::BF16)?,
        ));
    }
    let meta = serde_json::to_string(meta).map_err(|e| Error::Invalid(e.to_string()))?;
    write_safetensors(&dir.join(CHECKPOINT), &tensors, Some(meta))
}

/// Reads a checkpoint: its metadata and tensors by name.
pub fn read_checkpoint(path: &Path) -> Result<(CheckpointMeta, HashMap<String, Tensor>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |m: String| Error::Invalid(format!("checkpoint {}: {m}", path.display()));
    let (_, header) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
    let text = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| bad("no training metadata".into()))?;
    let meta: CheckpointMeta = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| bad(e.to_string()))?;
    Ok((meta, tensors))
}

fn set_vars(vm: &VarMap, tensors: &HashMap<String, Tensor>, prefix: &str) -> Result<()> {
    let data = locked_vars(vm)?;
    for (name, var) in data.iter() {
        let t = tensors
            .get(&format!("{prefix}{name}"))
            .ok_or_else(|| Error::Invalid(format!("checkpoint lacks {prefix}{name}")))?;
        same_dims(name, "the checkpoint", t.dims(), var.dims())?;
        var.set(&t.to_dtype(DType::F32)?)?;
    }
    Ok(())
}

/// The training log: one row per epoch (the checkpoint's history), with the per-layer
/// gradient norms and update/weight ratios as `grad_norm:LAYER` and `update_ratio:LAYER`
/// columns. Loss columns are in the run's units ([`LossScales`]: the prior scores 1).
pub fn log_csv(history: &[EpochRecord]) -> String {
    let layers: Vec<&str> = history
        .iter()
        .find(|r| !r.layers.is_empty())
        .map(|r| r.layers.iter().map(|l| l.layer.as_str()).collect())
        .unwrap_or_default();
    let mut text = String::from(
        "epoch,steps,total_steps,train_loss,train_loss_p,train_loss_b,val_loss,val_loss_p,val_loss_b,val_rmse_mm,val_prior_rmse_mm,seconds,train_prior_loss,val_correction_rms_mm",
    );
    for l in &layers {
        text.push_str(&format!(",grad_norm:{l}"));
    }
    for l in &layers {
        text.push_str(&format!(",update_ratio:{l}"));
    }
    text.push('\n');
    for r in history {
        text.push_str(&format!(
            "{},{},{},{:.8e},{:.8e},{:.8e},{:.8e},{:.8e},{:.8e},{:.4},{:.4},{:.2},{:.8e},{:.4}",
            r.epoch,
            r.steps,
            r.total_steps,
            r.train_loss,
            r.train_loss_p,
            r.train_loss_b,
            r.val_loss,
            r.val_loss_p,
            r.val_loss_b,
            r.val_rmse_mm,
            r.val_prior_rmse_mm,
            r.seconds,
            r.train_prior_loss,
            r.val_correction_rms_mm
        ));
        for l in &layers {
            let v = r.layers.iter().find(|x| x.layer == *l).map(|x| x.grad_norm);
            text.push_str(&v.map_or(",".to_string(), |v| format!(",{v:.4e}")));
        }
        for l in &layers {
            let v = r
                .layers
                .iter()
                .find(|x| x.layer == *l)
                .map(|x| x.update_ratio);
            text.push_str(&v.map_or(",".to_string(), |v| format!(",{v:.4e}")));
        }
        text.push('\n');
    }
    text
}

fn write_log(dir: &Path, history: &[EpochRecord]) -> Result<()> {
    let path = dir.join(LOG);
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    f.write_all(log_csv(history).as_bytes())
        .map_err(|e| Error::io(&tmp, e))?;
    drop(f);
    std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))
}

/// Where a run of [`train_loop`] starts from: a checkpoint, a model, or seeded weights.
pub struct Start {
    cfg: Config,
    norm: Normalisation,
    vm: VarMap,
    mab: Mab,
    adam: Option<(usize, HashMap<String, Tensor>)>,
    meta: Option<CheckpointMeta>,
    init_record: String,
    /// The model's output scale is to be measured on the first windows: a seeded model, or
    /// one switched to another prior ([`TrainOptions::switch_prior`]).
    new_output_scale: bool,
}

impl Start {
    /// A start with no optimiser moments and no checkpoint: a seeded network or one from a
    /// model (everything but a resume).
    fn new(
        cfg: Config,
        norm: Normalisation,
        (vm, mab): (VarMap, Mab),
        init_record: String,
        new_output_scale: bool,
    ) -> Start {
        Start {
            cfg,
            norm,
            vm,
            mab,
            adam: None,
            meta: None,
            init_record,
            new_output_scale,
        }
    }

    /// A fine-tuning run from a model: `file`'s configuration, `weights` copied (the source
    /// is never written). With `new_set` (another joint set than the one the statistics were
    /// measured on), the normalisation is measured on the set's training clips, keeping
    /// `file`'s prior (the kept layers were trained on its inputs), and the output scale on
    /// the first windows; otherwise `file`'s normalisation is kept as it is.
    pub fn from_weights(
        file: &ModelFile,
        weights: &VarMap,
        seed: u64,
        new_set: Option<&TrainingSet>,
        record: &str,
    ) -> Result<Start> {
        let (vm, mab) = copy_network(&file.config, weights, seed)?;
        let stored = Normalisation::from_json(&file.normalisation)?;
        let norm = match new_set {
            Some(set) => {
                let clips: Vec<&mab_motion::Positions> =
                    set.train.iter().map(|c| &c.positions).collect();
                let mut fresh = Normalisation::from_training(set.layout, set.joints, &clips)?;
                fresh.prior = stored.prior;
                fresh
            }
            None => stored,
        };
        Ok(Start::new(
            file.config.clone(),
            norm,
            (vm, mab),
            record.to_string(),
            new_set.is_some(),
        ))
    }
}

/// A network of `cfg` holding a copy of `weights` (variables of `cfg`'s network that
/// `weights` lacks keep their seeded values): the copy never shares storage with the source.
pub fn copy_network(cfg: &Config, weights: &VarMap, seed: u64) -> Result<(VarMap, Mab)> {
    let tensors = var_tensors(weights)?;
    let (vm, mab) = init_varmap(cfg, seed)?;
    {
        let data = locked_vars(&vm)?;
        for (name, t) in &tensors {
            if let Some(var) = data.get(name) {
                var.set(t)?;
            }
        }
    }
    Ok((vm, mab))
}

fn model_start(
    opts: &TrainOptions,
    layout: &Layout,
    joints: &[String],
    train: &[ClipData],
) -> Result<Start> {
    let ckpt = checkpoint_path(&opts.checkpoint_dir);
    if opts.resume && ckpt.exists() {
        let (meta, tensors) = read_checkpoint(&ckpt)?;
        if meta.seed != opts.seed {
            return Err(Error::Invalid(format!(
                "the checkpoint in {} was trained with seed {}, not {}; resume with its seed",
                opts.checkpoint_dir.display(),
                meta.seed,
                opts.seed
            )));
        }
        if let Some(m) = meta.masks.as_deref().filter(|m| *m != opts.masks.name()) {
            return Err(Error::Invalid(format!(
                "the checkpoint in {} drew its masks from {m:?}, not {:?}; resume with --masks {m}",
                opts.checkpoint_dir.display(),
                opts.masks.name()
            )));
        }
        if meta.mirror != opts.mirror {
            return Err(Error::Invalid(format!(
                "the checkpoint in {} was trained {} the mirrored clips; resume {} --mirror",
                opts.checkpoint_dir.display(),
                if meta.mirror { "with" } else { "without" },
                if meta.mirror { "with" } else { "without" },
            )));
        }
        if meta.speeds != opts.speeds {
            return Err(Error::Invalid(format!(
                "the checkpoint in {} was trained with the clips also at speeds {:?}; resume \
                 with the same --speeds",
                opts.checkpoint_dir.display(),
                meta.speeds
            )));
        }
        let cfg = meta.config.clone();
        let norm = Normalisation::from_json(&meta.normalisation)?;
        let (vm, mab) = init_varmap(&cfg, opts.seed)?;
        set_vars(&vm, &tensors, "model/")?;
        return Ok(Start {
            cfg,
            norm,
            vm,
            mab,
            adam: Some((meta.adam_t, tensors)),
            init_record: "resumed".into(),
            new_output_scale: false,
            meta: Some(meta),
        });
    }
    match &opts.init {
        Some(init) => {
            let (file, mab, vm) = load_init(init)?;
            let mut norm = Normalisation::from_json(&file.normalisation)?;
            let mut record = match init {
                Init::Default => "the embedded default model".to_string(),
                Init::File(p) => p.display().to_string(),
            };
            if opts.project_fills && !norm.project_fills {
                norm.project_fills = true;
                record = format!("{record}, fills projected onto the bone lengths");
            }
            let switched = opts.switch_prior && norm.prior != opts.prior;
            if switched {
                record = format!("{record}, prior {:?} -> {:?}", norm.prior, opts.prior);
                norm.prior = opts.prior;
                norm.output_scale.clear();
                if opts.prior.residual() {
                    shrink_output_layer(&vm, &file.config)?;
                }
            }
            Ok(Start::new(
                file.config.clone(),
                norm,
                (vm, mab),
                record,
                switched,
            ))
        }
        None => {
            let clips: Vec<&mab_motion::Positions> = train.iter().map(|c| &c.positions).collect();
            let mut norm = Normalisation::from_training(layout, joints, &clips)?;
            norm.prior = opts.prior;
            if !opts.stacked.is_empty() && !opts.prior.residual() {
                return Err(Error::Invalid(format!(
                    "stacked fills mix into a correction over the prior; the prior {:?} is \
                     not one the network corrects (use blend or linear-residual)",
                    opts.prior
                )));
            }
            norm.stacked = opts.stacked.iter().map(|m| m.name().to_string()).collect();
            norm.project_fills = opts.project_fills;
            let cfg = Config {
                stacked: opts.stacked.len(),
                ..opts.config.clone()
            };
            let (vm, mab) = fresh_network(&cfg, opts.seed, opts.prior)?;
            Ok(Start::new(
                cfg,
                norm,
                (vm, mab),
                format!("seeded ({})", opts.seed),
                true,
            ))
        }
    }
}

/// What a run trains and validates on: clips at the network's frame rate, their joints and
/// the preprocessing's layout. `mab train` reads CMU's clips from the data folder; the C
/// ABI's fine-tuning hands its caller's clips.
#[derive(Clone, Copy)]
pub struct TrainingSet<'a> {
    pub layout: &'a Layout,
    pub joints: &'a [String],
    pub train: &'a [ClipData],
    pub validation: &'a [ClipData],
}

/// A finished (or cancelled) run of [`train_loop`]: the network with the weights to ship
/// (the best validation epoch's; the last epoch's without validation clips), what it was
/// trained with, and the report.
pub struct Trained {
    pub config: Config,
    pub normalisation: Normalisation,
    pub vars: VarMap,
    pub mab: Mab,
    pub loss_scales: LossScales,
    pub report: TrainReport,
}

fn check_options(opts: &TrainOptions) -> Result<()> {
    if opts.batch == 0 {
        return Err(Error::Invalid("batch must be at least 1".into()));
    }
    if !(0.0..=1.0).contains(&opts.lambda) {
        return Err(Error::Invalid(format!(
            "lambda {} is not in [0, 1]",
            opts.lambda
        )));
    }
    Ok(())
}

/// Trains a model on CMU's clips (see the module docs) and writes the model file.
/// `progress` is called after every step and after each epoch's validation; returning
/// `false` cancels (the last checkpoint stays, no model file is written).
pub fn train(
    opts: &TrainOptions,
    progress: &mut dyn FnMut(Progress) -> bool,
) -> Result<TrainReport> {
    let started = Instant::now();
    check_options(opts)?;
    std::fs::create_dir_all(&opts.checkpoint_dir)
        .map_err(|e| Error::io(&opts.checkpoint_dir, e))?;
    let layout = Layout::cmu();
    let joints: Vec<String> = mab_motion::masks::CMU_JOINTS
        .iter()
        .map(|s| s.to_string())
        .collect();
    // The frame rate comes from the configuration being trained; with --init or --resume it is
    // the stored one, which needs the file first, so read the rate from there.
    let fps = start_fps(opts)?;
    let val_names: Vec<&str> = opts.validation.iter().map(String::as_str).collect();
    let mut dataset = data::load_dataset(&opts.data, fps, &val_names, opts.clips.as_deref())?;
    if opts.mirror {
        let mirrored: Vec<_> = dataset.train.iter().map(data::mirrored).collect();
        dataset.train.extend(mirrored);
    }
    let played: Vec<_> = opts
        .speeds
        .iter()
        .flat_map(|s| dataset.train.iter().map(move |c| data::at_speed(c, *s)))
        .collect();
    dataset.train.extend(played);
    let start = model_start(opts, &layout, &joints, &dataset.train)?;
    let init_record = start.init_record.clone();
    let set = TrainingSet {
        layout: &layout,
        joints: &joints,
        train: &dataset.train,
        validation: &dataset.validation,
    };
    let trained = train_loop(
        opts,
        &set,
        start,
        Some(&opts.checkpoint_dir),
        started,
        progress,
    )?;
    let mut report = trained.report;
    if report.cancelled {
        return Ok(report);
    }
    // The model file: the best validation epoch's weights, with the training record.
    let history = &report.history;
    let record = serde_json::json!({
        "data": opts.data.display().to_string(),
        "init": init_record,
        "epochs": history.len(),
        "batch": opts.batch,
        "lr": opts.lr,
        "warmup": opts.warmup,
        "lambda": opts.lambda,
        "seed": opts.seed,
        "best_epoch": report.best_epoch,
        "history": history,
        "train_clips": dataset.train.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        "validation_clips": dataset.validation.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        "loss": "lambda * Loss_p + (1 - lambda) * Loss_b; Loss_p: mean squared error over missing coordinates, Loss_b: mean squared bone-length error over bones with a missing end; both in the height-scaled facing frame, each divided by the prior's own value on the first epoch's training windows (loss_scales)",
        "loss_scales": trained.loss_scales,
        "optimizer": format!("Adam (beta 0.9, 0.999, eps {ADAM_EPSILON:e}, no weight decay)"),
    });
    let mut file = ModelFile::new(trained.config, joints.clone(), layout.parents.clone());
    file.normalisation = trained.normalisation.to_json();
    file.training = record;
    if opts.f16 {
        modelfile::save_f16(&opts.out, &file, &trained.vars)?;
    } else {
        modelfile::save(&opts.out, &file, &trained.vars)?;
    }
    report.out = Some(opts.out.clone());
    report.wall_seconds = started.elapsed().as_secs_f64();
    Ok(report)
}

/// The training loop, the one `mab train` ([`train`]) and the C ABI's fine-tuning run: from
/// `start` over `set`, under `opts`' epochs, batch, learning rate, λ, seed, step cap, warm-up,
/// gradient clipping, mask variants and family, and time limit (`opts`' data, clip lists,
/// mirror, speeds, output file and initialisation are [`train`]'s, not read here).
///
/// With `checkpoints`, every epoch rounds the state to the checkpoint's precision and writes
/// the checkpoint, the best epoch's weights and the log there (what a resume continues
/// from); without, nothing is written and the weights stay f32. `progress` is called after
/// every step (`validation_loss: None`) and after each epoch's validation; returning `false`
/// cancels: the report says `cancelled` and the weights are where the run stopped.
pub fn train_loop(
    opts: &TrainOptions,
    set: &TrainingSet,
    start: Start,
    checkpoints: Option<&Path>,
    started: Instant,
    progress: &mut dyn FnMut(Progress) -> bool,
) -> Result<Trained> {
    check_options(opts)?;
    let layout = set.layout;
    let Start {
        cfg,
        norm,
        vm,
        mab,
        adam: adam_state,
        meta,
        init_record: _,
        new_output_scale,
    } = start;
    if cfg.points != layout.points() {
        return Err(Error::Config(format!(
            "the training clips have {} points; the model has {}",
            layout.points(),
            cfg.points
        )));
    }
    let device = Device::Cpu;
    let mut cache = opts
        .mask_variants
        .map_or_else(data::MaskCache::default, data::MaskCache::cycling)
        .with_family(opts.masks);
    // The loss's units (and a fresh model's output scale) from the first epoch's windows,
    // the same on every start of the run.
    let mut norm = norm;
    let cut = |cache: &mut data::MaskCache, norm: &Normalisation, epoch: usize| {
        data::epoch_windows(set.train, cache, layout, norm, cfg.window, opts.seed, epoch)
    };
    let first = cut(&mut cache, &norm, 0)?;
    let scales = calibrate(&first, layout, &mut norm, new_output_scale);
    // Epoch 0 trains on these windows (a resumed run starts later and drops them).
    let mut first = Some(first);
    let space = LossSpace::new(layout, &norm, scales, &device)?;
    let (mut adam, adam_names) = adam_over(&vm, opts.lr)?;
    adam.max_grad_norm = opts.max_grad_norm;
    let mut history = Vec::new();
    let mut best: Option<(usize, f64)> = None;
    // Without a checkpoint folder, the best epoch's weights when they are not the last's.
    let mut best_weights: Option<Vec<(String, Tensor)>> = None;
    let mut first_epoch = 0;
    if let (Some((t, tensors)), Some(meta)) = (adam_state, &meta) {
        adam.step = t as u64;
        for (i, n) in adam_names.iter().enumerate() {
            let want = adam.m[i].len();
            let get = |p: &str| -> Result<Vec<f32>> {
                let t = tensors
                    .get(&format!("{p}/{n}"))
                    .ok_or_else(|| Error::Invalid(format!("checkpoint lacks {p}/{n}")))?;
                let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                if v.len() != want {
                    return Err(Error::Shape(format!(
                        "checkpoint {p}/{n} has {} values, the network {want}",
                        v.len()
                    )));
                }
                Ok(v)
            };
            adam.m[i] = get("adam_m")?;
            adam.v[i] = get("adam_v")?;
        }
        history = meta.history.clone();
        best = meta.best_epoch.zip(meta.best_val_loss);
        first_epoch = meta.epoch;
    }
    let val = data::validation_windows_of(set.validation, layout, &norm, cfg.window, opts.masks)?;
    let val_prior_rmse = if val.is_empty() {
        f64::NAN
    } else {
        prior_rmse_mm(&val, &norm)
    };
    let initial_val_loss = if val.is_empty() {
        f64::NAN
    } else {
        validate(&mab, &val, &space, opts.lambda, opts.batch)?.0
    };
    let mut report = TrainReport {
        history: Vec::new(),
        best_epoch: None,
        cancelled: false,
        out: None,
        wall_seconds: 0.0,
        mean_step_seconds: 0.0,
        train_clips: set.train.len(),
        validation_clips: set.validation.len(),
        validation_windows: val.len(),
        initial_val_loss,
    };
    let (mut step_time, mut step_count) = (0.0, 0usize);
    let mut dropout = DropoutRng::new(stream_seed(opts.seed, 2, first_epoch as u64));
    'epochs: for epoch in first_epoch..opts.epochs {
        if opts
            .max_seconds
            .is_some_and(|m| started.elapsed().as_secs_f64() >= m)
        {
            break;
        }
        let epoch_start = Instant::now();
        let windows = match first.take().filter(|_| epoch == 0) {
            Some(w) => w,
            None => cut(&mut cache, &norm, epoch)?,
        };
        if windows.is_empty() {
            return Err(Error::NothingObserved(format!(
                "no training windows of {} frames could be cut from the clips",
                cfg.window
            )));
        }
        let mut rng = Rng::new(stream_seed(opts.seed, 3, epoch as u64));
        let order = data::shuffled(windows.len(), &mut rng);
        let mut steps = order.len().div_ceil(opts.batch);
        if let Some(cap) = opts.max_steps_per_epoch {
            steps = steps.min(cap.max(1));
        }
        dropout = DropoutRng::new(stream_seed(opts.seed, 2, epoch as u64));
        let (mut sum_l, mut sum_p, mut sum_b, mut sum_prior) = (0.0, 0.0, 0.0, 0.0);
        let mut layer_sums: Vec<LayerNorms> = Vec::new();
        for (s, chunk) in order.chunks(opts.batch).take(steps).enumerate() {
            let t0 = Instant::now();
            let b = windows.gather(chunk);
            adam.lr = warmed_lr(opts.lr, opts.warmup, adam.step);
            let step = train_step(&mab, &mut adam, &space, &b, opts.lambda, Some(&mut dropout))?;
            let l = step.total;
            for (k, n) in step_layer_norms(&adam, &adam_names).into_iter().enumerate() {
                match layer_sums.get_mut(k) {
                    Some(acc) => {
                        acc.grad_norm += n.grad_norm;
                        acc.update_ratio += n.update_ratio;
                    }
                    None => layer_sums.push(n),
                }
            }
            if !l.is_finite() {
                return Err(Error::Invalid(format!(
                    "the training loss became {l} at epoch {}, step {}; try a lower learning rate",
                    epoch + 1,
                    s + 1
                )));
            }
            sum_l += l;
            sum_p += step.position;
            sum_b += step.bone;
            sum_prior += step.prior;
            let dt = t0.elapsed().as_secs_f64();
            step_time += dt;
            step_count += 1;
            let go_on = progress(Progress {
                epoch,
                epochs: opts.epochs,
                step: s + 1,
                steps,
                loss: l,
                validation_loss: None,
                validation_rmse_mm: None,
                step_seconds: dt,
                elapsed_seconds: started.elapsed().as_secs_f64(),
            });
            if !go_on {
                report.cancelled = true;
                break 'epochs;
            }
        }
        if checkpoints.is_some() {
            // The checkpoint's precision first, so that the figures below are those of the
            // weights the checkpoint and the model file hold.
            round_state(&vm, &mut adam)?;
        }
        let (vl, vp, vb, rmse, moved) = if val.is_empty() {
            (f64::NAN, f64::NAN, f64::NAN, f64::NAN, f64::NAN)
        } else {
            validate(&mab, &val, &space, opts.lambda, opts.batch)?
        };
        let n = steps as f64;
        let record = EpochRecord {
            epoch: epoch + 1,
            steps,
            train_loss: sum_l / n,
            train_loss_p: sum_p / n,
            train_loss_b: sum_b / n,
            train_prior_loss: sum_prior / n,
            val_loss: vl,
            val_loss_p: vp,
            val_loss_b: vb,
            val_rmse_mm: rmse,
            seconds: epoch_start.elapsed().as_secs_f64(),
            total_steps: adam.step as usize,
            val_prior_rmse_mm: val_prior_rmse,
            val_correction_rms_mm: moved,
            layers: layer_sums
                .into_iter()
                .map(|l| LayerNorms {
                    grad_norm: l.grad_norm / n,
                    update_ratio: l.update_ratio / n,
                    layer: l.layer,
                })
                .collect(),
        };
        history.push(record);
        // The weights to ship are the best validation epoch's (the last one without
        // validation clips).
        if best.is_none_or(|(_, b)| vl < b || vl.is_nan()) {
            best = Some((epoch + 1, vl));
            match checkpoints {
                Some(dir) => {
                    let half: Vec<(String, Tensor)> = var_tensors(&vm)?
                        .into_iter()
                        .map(|(k, t)| Ok((k, t.to_dtype(DType::F16)?)))
                        .collect::<Result<_>>()?;
                    write_safetensors(&dir.join(BEST), &half, None)?;
                }
                None if !val.is_empty() => best_weights = Some(var_tensors(&vm)?),
                None => {}
            }
        }
        if let Some(dir) = checkpoints {
            let meta = CheckpointMeta {
                version: 1,
                epoch: epoch + 1,
                adam_t: adam.step as usize,
                seed: opts.seed,
                lr: opts.lr,
                lambda: opts.lambda,
                batch: opts.batch,
                config: cfg.clone(),
                normalisation: norm.to_json(),
                history: history.clone(),
                best_epoch: best.map(|b| b.0),
                best_val_loss: best.map(|b| b.1),
                dropout_state: dropout.state(),
                train_clips: set.train.iter().map(|c| c.name.clone()).collect(),
                validation_clips: set.validation.iter().map(|c| c.name.clone()).collect(),
                loss_scales: Some(scales),
                masks: Some(opts.masks.name().to_string()),
                mirror: opts.mirror,
                speeds: opts.speeds.clone(),
            };
            save_checkpoint(dir, &vm, &adam, &adam_names, &meta)?;
            write_log(dir, &history)?;
        }
        let go_on = progress(Progress {
            epoch,
            epochs: opts.epochs,
            step: steps,
            steps,
            loss: sum_l / n,
            validation_loss: Some(vl),
            validation_rmse_mm: Some((rmse, val_prior_rmse)),
            step_seconds: 0.0,
            elapsed_seconds: started.elapsed().as_secs_f64(),
        });
        if !go_on {
            report.cancelled = true;
            break;
        }
    }
    let _ = dropout;
    if !report.cancelled {
        // The best validation epoch's weights.
        let stored = match checkpoints {
            Some(dir) => {
                let best_path = dir.join(BEST);
                match best_path.exists() {
                    true => Some(candle_core::safetensors::load(&best_path, &Device::Cpu)?),
                    false => None,
                }
            }
            None => best_weights.map(|w| w.into_iter().collect()),
        };
        if let Some(tensors) = stored {
            set_vars(&vm, &tensors, "")?;
        }
    }
    report.history = history;
    report.best_epoch = best.map(|b| b.0);
    report.wall_seconds = started.elapsed().as_secs_f64();
    report.mean_step_seconds = step_time / step_count.max(1) as f64;
    Ok(Trained {
        config: cfg,
        normalisation: norm,
        vars: vm,
        mab,
        loss_scales: scales,
        report,
    })
}

/// How much of its seeded initial scale the decoder's last layer keeps in a fresh network over
/// a residual prior. Zero (the first attempt) makes the network start as exactly the prior, but
/// then every gradient above the last layer is multiplied by that layer's weights, so nothing
/// upstream learns until the last layer has grown out of its batch noise: on the full CMU
/// training set 300 steps moved the validation RMSE over the blend prior by under 0.01 mm, and
/// two runs with very different Adam ε gave the same losses to five digits. A small scale keeps
/// the start within millimetres of the prior (the seeded layer alone adds centimetres) while
/// gradients reach every layer from the first step.
pub const RESIDUAL_OUTPUT_SCALE: f64 = 0.05;

/// Scales the decoder's last layer by [`RESIDUAL_OUTPUT_SCALE`] and zeroes its bias, so that a
/// fresh network over a residual prior starts close to the prior (see the constant).
fn shrink_output_layer(vm: &VarMap, cfg: &Config) -> Result<()> {
    let [_, last] = io_layer_prefixes(cfg);
    let data = locked_vars(vm)?;
    for (name, var) in data.iter() {
        if name.starts_with(&last) {
            let scaled = if name.ends_with("bias") {
                var.zeros_like()?
            } else {
                (var.as_tensor() * RESIDUAL_OUTPUT_SCALE)?
            };
            var.set(&scaled)?;
        }
    }
    Ok(())
}

/// A network as `mab train` starts it: seeded weights ([`init_varmap`]) and, over a residual
/// prior, the last layer scaled down ([`RESIDUAL_OUTPUT_SCALE`]).
pub fn fresh_network(cfg: &Config, seed: u64, prior: Prior) -> Result<(VarMap, Mab)> {
    let (vm, mab) = init_varmap(cfg, seed)?;
    if prior.residual() {
        shrink_output_layer(&vm, cfg)?;
    }
    Ok((vm, mab))
}

/// The model a fine-tuning run starts from.
fn load_init(init: &Init) -> Result<(ModelFile, Mab, VarMap)> {
    match init {
        Init::File(path) => modelfile::load(path),
        Init::Default => match crate::default_model_bytes() {
            Some(bytes) => modelfile::load_bytes(bytes),
            None => Err(Error::Invalid(
                "no default model is embedded in this build; pass a model file".into(),
            )),
        },
    }
}

/// The frame rate of the network that will be trained.
fn start_fps(opts: &TrainOptions) -> Result<f64> {
    let ckpt = checkpoint_path(&opts.checkpoint_dir);
    if opts.resume && ckpt.exists() {
        return Ok(read_checkpoint(&ckpt)?.0.config.fps as f64);
    }
    if let Some(init) = &opts.init {
        return Ok(load_init(init)?.0.config.fps as f64);
    }
    Ok(opts.config.fps as f64)
}

#[cfg(test)]
mod tests {
    use super::warmed_lr;

    #[test]
    fn the_ramp_is_linear_then_flat() {
        assert_eq!(warmed_lr(1e-3, 0, 0), 1e-3);
        assert!((warmed_lr(1e-3, 4, 0) - 2.5e-4).abs() < 1e-18);
        assert!((warmed_lr(1e-3, 4, 1) - 5e-4).abs() < 1e-18);
        assert_eq!(warmed_lr(1e-3, 4, 3), 1e-3);
        assert_eq!(warmed_lr(1e-3, 4, 100), 1e-3);
    }
}
