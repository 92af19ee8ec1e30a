//! Training: `mab train` on CMU's clips ([`train`], mab-model's loop with its checkpoints and
//! model file) and fine-tuning a loaded model on a caller's clips ([`FineTune`], what the C
//! ABI's `mab_trainer_*` adapt). Both run the one loop, [`mab_model::train::train_loop`].
//!
//! A fine-tuning run works on a copy of the model's weights, so the source model is never
//! changed (a cancelled run leaves nothing behind). Training needs ground truth for every
//! entry (it masks windows itself, as in training from scratch), so each clip is cut into its
//! runs of fully valid frames and runs shorter than a window are dropped. With another joint
//! set than the model's, the encoder's first and the decoder's last layer are made anew for
//! that set (seeded), every other layer is kept, and the normalisation statistics are
//! computed from the clips with the layout the caller names.

pub use mab_model::train::{train, Init, Progress, TrainOptions, TrainReport};

use crate::{Error, Result};
use candle_nn::VarMap;
use mab_model::data::{self, ClipData};
use mab_model::modelfile::ModelFile;
use mab_model::network::{self, Mab};
use mab_model::preprocess::Layout;
use mab_model::train::{copy_network, train_loop, Start, TrainingSet};
use mab_motion::{Mask, Positions};
use std::path::PathBuf;
use std::time::Instant;

/// A fine-tuning run's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct FineTuneOptions {
    /// Passes over the clips.
    pub epochs: usize,
    /// Windows per step.
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// λ of `λ·Loss_p + (1 − λ)·Loss_b`.
    pub lambda: f64,
    /// Seeds the masks, the window order, dropout and any new layers.
    pub seed: u64,
    /// At most this many steps per epoch (`None`: one pass over the epoch's windows).
    pub max_steps_per_epoch: Option<usize>,
    /// How many training masks each clip cycles through (`None`: the loop's default).
    pub mask_variants: Option<u64>,
}

/// The joints of the preprocessing's layout for a new joint set: the root, the shoulders
/// (the facing frame's x axis runs from left to right), the top of the height chain and the
/// bottoms of its legs.
#[derive(Clone, Debug, PartialEq)]
pub struct LayoutNames {
    pub root: String,
    pub left_shoulder: String,
    pub right_shoulder: String,
    pub head: String,
    pub feet: [String; 2],
}

/// Counts of a fine-tuning run's data.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FineTuneInfo {
    pub clips: usize,
    /// Frames given, before cutting out invalid frames and short runs.
    pub frames_given: usize,
    /// Frames in runs of fully valid frames at least a window long: what training uses.
    pub frames_used: usize,
    pub joints: usize,
    /// The joint set differs from the model's (first and last layers made anew).
    pub new_joint_set: bool,
}

/// A fine-tuning run being prepared: the starting weights (a copy), the joints and the clips.
pub struct FineTune {
    /// The model being tuned: the source's, or for a new joint set its configuration, joints
    /// and parents (with the source's normalisation until a run measures the new set's).
    file: ModelFile,
    vars: VarMap,
    layout: Layout,
    new_set: bool,
    opts: FineTuneOptions,
    clips: Vec<ClipData>,
    frames_given: usize,
}

impl FineTune {
    /// Whether a run on clips of `joints` with `parents` needs [`LayoutNames`]: when they are
    /// not the model's own set. An empty set is an error.
    pub fn needs_layout(
        model: &ModelFile,
        joints: &[String],
        parents: &[Option<usize>],
    ) -> Result<bool> {
        if joints.is_empty() {
            return Err(Error::Shape("a joint set needs at least one joint".into()));
        }
        Ok(joints != model.joints || parents != model.parents)
    }

    /// A run that starts from `model` (its `vars` copied, `layout` its preprocessing's layout)
    /// on clips of `joints` with `parents`. Another set than the model's needs `names`.
    pub fn new(
        model: &ModelFile,
        vars: &VarMap,
        layout: &Layout,
        joints: Vec<String>,
        parents: Vec<Option<usize>>,
        names: Option<&LayoutNames>,
        opts: FineTuneOptions,
    ) -> Result<FineTune> {
        let same = !FineTune::needs_layout(model, &joints, &parents)?;
        let layout = match (same, names) {
            (true, _) => layout.clone(),
            (false, Some(n)) => Layout::from_names(
                &joints,
                &parents,
                &n.root,
                [&n.left_shoulder, &n.right_shoulder],
                &n.head,
                &n.feet,
            )
            .map_err(|e| Error::UnknownJoint(e.to_string()))?,
            (false, None) => {
                return Err(Error::Invalid(
                    "a joint set other than the model's needs the layout's joint names".into(),
                ))
            }
        };
        let (copy, _) = copy_network(&model.config, vars, opts.seed)?;
        let (vars, file) = if same {
            (copy, model.clone())
        } else {
            let (cfg, vm, _) =
                network::reinit_io_layers(&copy, &model.config, joints.len(), opts.seed)?;
            let mut file = ModelFile::new(cfg, joints, parents);
            file.training = model.training.clone();
            // The source's statistics until a run computes the new set's: the run keeps their
            // prior, on whose inputs the kept layers were trained.
            file.normalisation = model.normalisation.clone();
            (vm, file)
        };
        Ok(FineTune {
            file,
            vars,
            layout,
            new_set: !same,
            opts,
            clips: Vec::new(),
            frames_given: 0,
        })
    }

    /// The joints clips are given in.
    pub fn joints(&self) -> usize {
        self.file.joints.len()
    }

    /// Adds a clip of `positions` at `fps` (resampled to the model's rate), `valid` marking
    /// its entries of real ground truth: only runs of frames valid in every joint and at least
    /// a window long are used.
    pub fn add_clip(&mut self, positions: &Positions, valid: &Mask, fps: f64) -> Result<()> {
        let (frames, joints) = (positions.frames, self.joints());
        if positions.points != joints || valid.frames != frames || valid.points != joints {
            return Err(Error::Shape(format!(
                "a clip of {} x {} positions and a {} x {} mask for {joints} joints",
                positions.frames, positions.points, valid.frames, valid.points
            )));
        }
        let window = self.file.config.window;
        let model_fps = self.file.config.fps as f64;
        let index = self.clips.len();
        let whole = |f: usize| (0..joints).all(|j| valid.observed(f, j));
        let mut f = 0;
        while f < frames {
            if !whole(f) {
                f += 1;
                continue;
            }
            let start = f;
            while f < frames && whole(f) {
                f += 1;
            }
            let run = data::resample(&positions.slice_frames(start, f), fps, model_fps);
            if run.frames >= window {
                self.clips.push(ClipData {
                    name: format!("clip{index}:{start}-{}", f - 1),
                    positions: run,
                });
            }
        }
        self.frames_given += frames;
        Ok(())
    }

    pub fn info(&self) -> FineTuneInfo {
        FineTuneInfo {
            clips: self.clips.len(),
            frames_given: self.frames_given,
            frames_used: self.clips.iter().map(|c| c.positions.frames).sum(),
            joints: self.joints(),
            new_joint_set: self.new_set,
        }
    }

    /// Runs the fine-tuning: the tuned model, or [`Error::Cancelled`] when `progress`
    /// (called after every step with the 0-based epoch, the 1-based step and its loss)
    /// returns `false`. Every run starts over from the starting weights.
    pub fn run(
        &self,
        progress: &mut dyn FnMut(usize, usize, f64) -> bool,
    ) -> Result<(ModelFile, Mab, VarMap)> {
        let cfg = &self.file.config;
        if self.clips.is_empty() {
            return Err(Error::NothingObserved(format!(
                "no clip has a run of fully valid frames at least a window ({} frames at {} fps) long",
                cfg.window, cfg.fps
            )));
        }
        let started = Instant::now();
        let o = &self.opts;
        let set = TrainingSet {
            layout: &self.layout,
            joints: &self.file.joints,
            train: &self.clips,
            validation: &[],
        };
        let start = Start::from_weights(
            &self.file,
            &self.vars,
            o.seed,
            self.new_set.then_some(&set),
            "fine-tuned through the C ABI",
        )?;
        let mut topts = TrainOptions::new(PathBuf::new(), PathBuf::new(), PathBuf::new());
        topts.epochs = o.epochs;
        topts.batch = o.batch;
        topts.lr = o.lr;
        topts.lambda = o.lambda;
        topts.seed = o.seed;
        topts.max_steps_per_epoch = o.max_steps_per_epoch;
        topts.mask_variants = o.mask_variants;
        topts.validation.clear();
        let mut at = (0, 0);
        let trained = train_loop(&topts, &set, start, None, started, &mut |p| {
            if p.validation_loss.is_some() {
                return true;
            }
            at = (p.epoch + 1, p.step);
            progress(p.epoch, p.step, p.loss)
        })?;
        if trained.report.cancelled {
            return Err(Error::Cancelled(format!(
                "cancelled by the progress callback at epoch {}, step {}",
                at.0, at.1
            )));
        }
        let history: Vec<serde_json::Value> = trained
            .report
            .history
            .iter()
            .map(|r| serde_json::json!({"epoch": r.epoch, "steps": r.steps, "train_loss": r.train_loss}))
            .collect();
        let mut file = self.file.clone();
        file.config = trained.config;
        file.normalisation = trained.normalisation.to_json();
        file.training = serde_json::json!({
            "init": "fine-tuned through the C ABI",
            "previous": self.file.training,
            "new_joint_set": self.new_set,
            "clips": self.clips.len(),
            "frames": self.clips.iter().map(|c| c.positions.frames).sum::<usize>(),
            "epochs": o.epochs,
            "batch": o.batch,
            "lr": o.lr,
            "lambda": o.lambda,
            "seed": o.seed,
            "history": history,
            "loss_scales": trained.loss_scales,
            "wall_seconds": started.elapsed().as_secs_f64(),
        });
        Ok((file, trained.mab, trained.vars))
    }
}
