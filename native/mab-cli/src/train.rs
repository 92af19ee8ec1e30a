//! `mab train`: trains (or fine-tunes) the MAB network on CMU clips, with a progress bar,
//! per-epoch checkpoints and resume. The work is `mab_core::train::train` (mab-model's
//! training loop, the one the C ABI's fine-tuning runs too).

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use mab_core::train::{self, Init, TrainOptions};
use std::io::IsTerminal;
use std::path::PathBuf;

#[derive(Args)]
pub struct TrainArgs {
    /// The data folder holding cmu/subjects (default: ../shared/data beside the repository).
    #[arg(long)]
    data: Option<PathBuf>,
    #[arg(long, default_value_t = 100)]
    epochs: usize,
    #[arg(long, default_value_t = 96)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Weight of the position loss against the bone-length loss (paper eq. 4).
    #[arg(long, default_value_t = 0.95)]
    lambda: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The model file written at the end (the best validation epoch).
    #[arg(long)]
    out: PathBuf,
    /// Start from a model file, or `default` for the embedded model (fine-tuning).
    #[arg(long)]
    init: Option<String>,
    /// Continue from a checkpoint: its folder or its `last.safetensors` (without a value: the
    /// checkpoint folder). Weights, Adam's state, the step count, the data order and the log
    /// go on as if the run had never stopped.
    #[arg(long, num_args = 0..=1, default_missing_value = "", value_name = "CHECKPOINT")]
    resume: Option<PathBuf>,
    /// Where checkpoints go (default: OUT's name + ".checkpoints" beside it).
    #[arg(long)]
    checkpoints: Option<PathBuf>,
    /// At most this many steps per epoch (default: one pass over the epoch's windows).
    #[arg(long)]
    steps_per_epoch: Option<usize>,
    /// What a fresh network sees in a missing entry: zero, linear, linear-residual or blend
    /// (the classical blend fill, which the network corrects); default blend. With --init, a
    /// prior other than the model's switches it (e.g. a direct model to a correction over
    /// blend: its last layer is scaled down and its output scale measured anew).
    #[arg(long)]
    prior: Option<String>,
    /// Start no epoch after this many minutes; the best epoch so far is written.
    #[arg(long)]
    max_minutes: Option<f64>,
    /// Train on these clips only (comma-separated CMU names, e.g. 16_11,16_12).
    #[arg(long, value_delimiter = ',')]
    clips: Option<Vec<String>>,
    /// Validation clips (comma-separated; default: the 16 built-in ones).
    #[arg(long, value_delimiter = ',')]
    validation: Option<Vec<String>>,
    /// Dropout on the BiLSTM's output for a fresh network (the paper's 0.4).
    #[arg(long, default_value_t = 0.4)]
    dropout: f32,
    /// Mask variants the epochs cycle through (epoch e uses variant e mod N; default: 8 with
    /// the blend prior, a new mask every epoch with the others).
    #[arg(long)]
    mask_variants: Option<u64>,
    /// Clip each step's gradients to this global L2 norm.
    #[arg(long)]
    max_grad_norm: Option<f64>,
    /// Classical fills a fresh network also sees, as extra input channels beside its prior
    /// (comma-separated: linear, spline, pca, blend), so it can pick between them per joint.
    #[arg(long, value_delimiter = ',')]
    stack: Option<Vec<String>>,
    /// Project the prior's and the stacked fills onto each take's observed bone lengths before
    /// the network sees them (a model from --init that does not is switched to it).
    #[arg(long)]
    project_fills: bool,
    /// Ramp the learning rate up over the optimiser's first N steps (for --init runs, whose
    /// Adam moments start empty).
    #[arg(long, default_value_t = 0)]
    warmup: usize,
    /// Also train on each training clip's mirror image (left and right swapped). Pass it
    /// again when resuming.
    #[arg(long)]
    mirror: bool,
    /// Also train on each training clip (and mirror image) played at these speeds, e.g.
    /// 0.8,1.25 (resampled in time at the same frame rate). Pass the same again when resuming.
    #[arg(long, value_delimiter = ',')]
    speeds: Vec<f64>,
    /// Benchmark settings the training and validation masks draw from: `mixed` (protocols A,
    /// B and C), `ab` (the paper's A and B only) or `b` (B's long gaps only). Pass the same
    /// value when resuming.
    #[arg(long, default_value = "mixed")]
    masks: String,
    /// Store the model file's weights as f16 (half the size).
    #[arg(long)]
    f16: bool,
}

pub fn run(args: &TrainArgs) -> Result<(), String> {
    let data = args.data.clone().unwrap_or_else(mab_motion::cmu::data_dir);
    let resume_dir = args
        .resume
        .as_ref()
        .filter(|p| !p.as_os_str().is_empty())
        .map(|p| {
            if p.is_file() {
                p.parent().map(PathBuf::from).unwrap_or_default()
            } else {
                p.clone()
            }
        });
    if let (Some(r), Some(c)) = (&resume_dir, &args.checkpoints) {
        if r != c {
            return Err(format!(
                "--resume {} and --checkpoints {} name different folders",
                r.display(),
                c.display()
            ));
        }
    }
    let checkpoints = resume_dir
        .or_else(|| args.checkpoints.clone())
        .unwrap_or_else(|| {
            let mut name = args.out.file_name().unwrap_or_default().to_os_string();
            name.push(".checkpoints");
            args.out.with_file_name(name)
        });
    let mut opts = TrainOptions::new(data, args.out.clone(), checkpoints);
    opts.epochs = args.epochs;
    opts.batch = args.batch;
    opts.lr = args.lr;
    opts.lambda = args.lambda;
    opts.seed = args.seed;
    opts.resume = args.resume.is_some();
    opts.max_steps_per_epoch = args.steps_per_epoch;
    opts.max_seconds = args.max_minutes.map(|m| m * 60.0);
    opts.f16 = args.f16;
    opts.max_grad_norm = args.max_grad_norm;
    opts.mask_variants = args.mask_variants;
    opts.project_fills = args.project_fills;
    opts.mirror = args.mirror;
    if let Some(s) = args.speeds.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
        return Err(format!("--speeds: {s} is not a positive speed"));
    }
    opts.speeds = args.speeds.clone();
    opts.warmup = args.warmup;
    opts.masks = mab_model::data::MaskFamily::parse(&args.masks)
        .ok_or_else(|| format!("unknown --masks {:?} (mixed, ab or b)", args.masks))?;
    opts.stacked = args
        .stack
        .iter()
        .flatten()
        .map(|m| {
            m.parse::<mab_motion::fill::Method>()
                .map_err(|e| e.to_string())
        })
        .collect::<Result<_, _>>()?;
    opts.clips = args.clips.clone();
    opts.config.dropout = args.dropout;
    if let Some(v) = &args.validation {
        opts.validation = v.clone();
    }
    let prior = args.prior.as_deref().unwrap_or("blend");
    opts.prior = serde_json::from_value(serde_json::Value::String(prior.replace('-', "_")))
        .map_err(|_| format!("unknown prior {prior:?} (zero, linear, linear-residual or blend)"))?;
    opts.switch_prior = args.prior.is_some() && args.init.is_some();
    opts.init = args.init.as_deref().map(|s| match s {
        "default" => Init::Default,
        path => Init::File(PathBuf::from(path)),
    });

    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} epoch {prefix} [{bar:30}] {pos}/{len} steps {msg}",
        )
        .map_err(|e| e.to_string())?
        .progress_chars("=> "),
    );
    // Without a terminal the bar is hidden: log every tenth step as a line instead.
    let lines = !std::io::stderr().is_terminal();
    let report = train::train(&opts, &mut |p| {
        if lines && p.validation_loss.is_none() && (p.step == 1 || p.step % 10 == 0) {
            eprintln!(
                "epoch {} step {}/{} loss {:.6} ({:.2} s/step)",
                p.epoch + 1,
                p.step,
                p.steps,
                p.loss,
                p.step_seconds
            );
        }
        bar.set_prefix(format!("{}/{}", p.epoch + 1, p.epochs));
        bar.set_length(p.steps as u64);
        bar.set_position(p.step as u64);
        bar.set_message(format!("loss {:.5} ({:.2} s/step)", p.loss, p.step_seconds));
        if let Some(v) = p.validation_loss {
            let (rmse, prior) = p.validation_rmse_mm.unwrap_or((f64::NAN, f64::NAN));
            let line = format!(
                "epoch {}/{}: train loss {:.4}, validation loss {v:.4} (the prior scores 1 on the training windows); validation RMSE {rmse:.3} mm, prior {prior:.3} mm",
                p.epoch + 1,
                p.epochs,
                p.loss
            );
            if lines {
                eprintln!("{line}");
            } else {
                bar.println(line);
            }
        }
        true
    })
    .map_err(|e| e.to_string())?;
    bar.finish_and_clear();
    println!(
        "trained {} epochs in {:.0} s ({:.2} s/step) on {} clips, validated on {}; best epoch {}; model: {}",
        report.history.len(),
        report.wall_seconds,
        report.mean_step_seconds,
        report.train_clips,
        report.validation_clips,
        report
            .best_epoch
            .map(|e| e.to_string())
            .unwrap_or_else(|| "-".into()),
        report
            .out
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "none written".into())
    );
    Ok(())
}
