//! Short training runs on real CMU clips with a small network: the validation loss falls,
//! an interrupted run resumes to the same result, cancelling keeps the checkpoint, and
//! fine-tuning starts from a model file's weights.

use std::path::PathBuf;

use mab_model::config::Config;
use mab_model::infer::{fill, LoadedModel};
use mab_model::train::{read_checkpoint, train, Init, TrainOptions};
use mab_motion::cmu;

mod common;

fn tiny_config() -> Config {
    Config {
        window: 32,
        ..common::widths(&[64, 64], 2, 32, 32, &[64])
    }
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mab-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn options(dir: &std::path::Path, epochs: usize) -> TrainOptions {
    let mut o = TrainOptions::new(
        cmu::data_dir(),
        dir.join("model.safetensors"),
        dir.join("ckpt"),
    );
    o.config = tiny_config();
    o.epochs = epochs;
    o.batch = 16;
    o.lr = 2e-3;
    o.seed = 42;
    o.clips = Some(
        [
            "02_04", "09_01", "16_01", "05_02", "16_30", "127_02", "49_02", "14_05",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
    );
    o.validation = vec!["02_05".into(), "16_11".into()];
    o.max_steps_per_epoch = Some(12);
    o
}

#[test]
fn validation_loss_falls_and_the_model_file_works() {
    let dir = scratch("falls");
    let mut opts = options(&dir, 4);
    opts.max_steps_per_epoch = Some(40);
    // The paper's zeroed input, where an untrained network is far from the answer.
    opts.prior = mab_model::preprocess::Prior::Zero;
    let mut calls = 0;
    let report = train(&opts, &mut |_| {
        calls += 1;
        true
    })
    .unwrap();
    assert_eq!(report.history.len(), 4);
    let steps: usize = report.history.iter().map(|r| r.steps).sum();
    assert!(steps >= 4 * 4, "{steps} steps");
    assert_eq!(calls, steps + 4);
    let first = report.initial_val_loss;
    let last = report.history.last().unwrap().val_loss;
    eprintln!(
        "validation loss {first} -> {:?}",
        report
            .history
            .iter()
            .map(|r| r.val_loss)
            .collect::<Vec<_>>()
    );
    let best = report
        .history
        .iter()
        .map(|r| r.val_loss)
        .fold(f64::INFINITY, f64::min);
    assert!(best < 0.7 * first, "validation loss {first} -> best {best}");
    assert!(last < 0.8 * first, "validation loss {first} -> {last}");
    assert!(report
        .history
        .iter()
        .all(|r| r.val_rmse_mm.is_finite() && r.val_rmse_mm > 0.0));
    let log = std::fs::read_to_string(dir.join("ckpt/train_log.csv")).unwrap();
    assert_eq!(log.lines().count(), 5);
    // The model file holds the best epoch and fills a clip.
    let model = LoadedModel::load(report.out.as_ref().unwrap()).unwrap();
    let x = mab_model::data::load_clip(&cmu::data_dir(), "16_11", 120.0).unwrap();
    let x = x.slice_frames(0, 100);
    let mask = mab_motion::masks::protocol_b(100, 31, 40, 1);
    let y = fill(&model, &x, &mask, 120.0).unwrap();
    assert!(y.data.iter().all(|v| v.is_finite()));

    // Fine-tuning from the model file starts where the best epoch was: the same validation
    // loss, bit for bit (weights and normalisation survive the file).
    let mut tune = options(&dir, 1);
    tune.checkpoint_dir = dir.join("tune");
    tune.out = dir.join("tuned.safetensors");
    tune.init = Some(Init::File(report.out.clone().unwrap()));
    tune.max_steps_per_epoch = Some(2);
    let tuned = train(&tune, &mut |_| true).unwrap();
    let best_epoch = report.best_epoch.unwrap();
    assert_eq!(
        tuned.initial_val_loss.to_bits(),
        report.history[best_epoch - 1].val_loss.to_bits()
    );
    assert!(tune.out.exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn resume_continues_exactly_and_cancel_keeps_the_checkpoint() {
    let whole = scratch("whole");
    let a = train(&options(&whole, 2), &mut |_| true).unwrap();

    let parts = scratch("parts");
    // First run: cancelled in the middle of epoch 2, after epoch 1's checkpoint.
    let mut steps = 0;
    let cut = train(&options(&parts, 2), &mut |p| {
        steps += 1;
        !(p.epoch == 1 && p.step == 2)
    })
    .unwrap();
    assert!(cut.cancelled);
    assert!(cut.out.is_none());
    assert_eq!(cut.history.len(), 1);
    let (meta, _) = read_checkpoint(&parts.join("ckpt/last.safetensors")).unwrap();
    assert_eq!(meta.epoch, 1);

    let mut opts = options(&parts, 2);
    opts.resume = true;
    let b = train(&opts, &mut |_| true).unwrap();
    assert_eq!(b.history.len(), 2);
    let (_, ta) = read_checkpoint(&whole.join("ckpt/last.safetensors")).unwrap();
    let (_, tb) = read_checkpoint(&parts.join("ckpt/last.safetensors")).unwrap();
    assert_eq!(ta.len(), tb.len());
    let values = |t: &candle_core::Tensor| -> Vec<f32> {
        t.to_dtype(candle_core::DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    for (k, t) in &ta {
        let (x, y) = (values(t), values(&tb[k]));
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "{k} differs"
        );
    }
    // The log too: every figure of every epoch but the wall time, within 1e-9 (the issue's
    // bound is 1e-6; sums of the loss over a batch may differ in their last bit).
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * x.abs().max(y.abs()) || x == y;
    for (ra, rb) in a.history.iter().zip(&b.history) {
        assert_eq!(
            (ra.epoch, ra.steps, ra.total_steps),
            (rb.epoch, rb.steps, rb.total_steps)
        );
        for (x, y) in [
            (ra.train_loss, rb.train_loss),
            (ra.train_loss_p, rb.train_loss_p),
            (ra.train_loss_b, rb.train_loss_b),
            (ra.val_loss, rb.val_loss),
            (ra.val_loss_p, rb.val_loss_p),
            (ra.val_loss_b, rb.val_loss_b),
            (ra.val_rmse_mm, rb.val_rmse_mm),
            (ra.val_prior_rmse_mm, rb.val_prior_rmse_mm),
            (ra.val_correction_rms_mm, rb.val_correction_rms_mm),
            (ra.train_prior_loss, rb.train_prior_loss),
        ] {
            assert!(close(x, y), "epoch {}: {x} vs {y}", ra.epoch);
        }
        assert_eq!(ra.layers.len(), rb.layers.len());
        for (la, lb) in ra.layers.iter().zip(&rb.layers) {
            assert_eq!(la.layer, lb.layer);
            assert!(close(la.grad_norm, lb.grad_norm), "{}", la.layer);
            assert!(close(la.update_ratio, lb.update_ratio), "{}", la.layer);
        }
    }
    let log = |d: &std::path::Path| -> Vec<String> {
        std::fs::read_to_string(d.join("ckpt/train_log.csv"))
            .unwrap()
            .lines()
            .map(|l| {
                let cols: Vec<&str> = l.split(',').collect();
                // Drop the wall-time column ("seconds").
                [&cols[..11], &cols[12..]].concat().join(",")
            })
            .collect()
    };
    let (la, lb) = (log(&whole), log(&parts));
    assert_eq!(la.len(), lb.len());
    assert_eq!(la[0], lb[0], "the header");
    // A resume with another seed is refused.
    let mut other = options(&parts, 3);
    other.resume = true;
    other.seed = 1;
    assert!(train(&other, &mut |_| true).is_err());
    // So is one drawing its masks from another family.
    let mut other = options(&parts, 3);
    other.resume = true;
    other.masks = mab_model::data::MaskFamily::PaperOnly;
    let e = train(&other, &mut |_| true).unwrap_err().to_string();
    assert!(e.contains("--masks mixed"), "{e}");
    // And one adding the mirrored clips that the run did not train on.
    let mut other = options(&parts, 3);
    other.resume = true;
    other.mirror = true;
    let e = train(&other, &mut |_| true).unwrap_err().to_string();
    assert!(e.contains("without the mirrored clips"), "{e}");
    std::fs::remove_dir_all(&whole).ok();
    std::fs::remove_dir_all(&parts).ok();
}

#[test]
fn init_can_switch_a_direct_model_to_a_residual_prior() {
    use mab_model::preprocess::{Normalisation, Prior};
    let dir = scratch("switch");
    // A model that predicts positions from the linear fill, a few steps in: far from the
    // linear fill's own accuracy.
    let mut direct = options(&dir, 1);
    direct.prior = Prior::Linear;
    direct.max_steps_per_epoch = Some(4);
    let d = train(&direct, &mut |_| true).unwrap();
    // Switched to a correction over the same fill: it starts near the fill's accuracy.
    let mut tune = options(&dir, 1);
    tune.checkpoint_dir = dir.join("tune");
    tune.out = dir.join("switched.safetensors");
    tune.init = Some(Init::File(d.out.clone().unwrap()));
    tune.prior = Prior::LinearResidual;
    tune.switch_prior = true;
    tune.max_steps_per_epoch = Some(2);
    let t = train(&tune, &mut |_| true).unwrap();
    let (file, _, _) = mab_model::modelfile::load(t.out.as_ref().unwrap()).unwrap();
    let norm = Normalisation::from_json(&file.normalisation).unwrap();
    assert_eq!(norm.prior, Prior::LinearResidual);
    assert_eq!(norm.output_scale.len(), 93);
    let direct_val = d.history[0].val_loss;
    assert!(
        t.initial_val_loss < 0.5 * direct_val,
        "switched model starts at {} (the direct one ended at {direct_val})",
        t.initial_val_loss
    );
    // Without the switch the file's prior is kept.
    let mut keep = tune.clone();
    keep.switch_prior = false;
    keep.checkpoint_dir = dir.join("keep");
    keep.out = dir.join("kept.safetensors");
    let k = train(&keep, &mut |_| true).unwrap();
    let (file, _, _) = mab_model::modelfile::load(k.out.as_ref().unwrap()).unwrap();
    let norm = Normalisation::from_json(&file.normalisation).unwrap();
    assert_eq!(norm.prior, Prior::Linear);
    std::fs::remove_dir_all(&dir).ok();
}
