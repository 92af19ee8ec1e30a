//! Training probes (`#[ignore]`; run by hand with `--ignored --nocapture`, settings from the
//! environment): 4 one-window clips under the blend prior's 8 cycling mask variants
//! (`probe_cycle`: LR, CYCLES, VARIANTS, PRIOR, NOPOS, POSSCALE, CLIP, GLOBALSCALE), the
//! encoder's activation scale at initialisation (`probe_activation_scale`), and a small network
//! over the whole training set (`probe_small_network_full_data`: LR, PRIOR). Their figures are
//! in docs/MODEL_CARD.md.
use candle_core::Device;
use mab_model::config::Config;
use mab_model::data::{self, ClipData};
use mab_model::network::DropoutRng;
use mab_model::preprocess::{Layout, Normalisation, Prior};
use mab_model::train::{adam_over, calibrate, fresh_network, train_step, LossSpace};
use mab_motion::cmu;

mod common;
use common::{cmu_names, env_or, narrow_config, one_clip_set};

/// The prior named by `PRIOR` (zero, linear, linres, blend), or `default`.
fn env_prior(default: Prior) -> Prior {
    match std::env::var("PRIOR").as_deref() {
        Ok("zero") => Prior::Zero,
        Ok("linear") => Prior::Linear,
        Ok("linres") => Prior::LinearResidual,
        Ok("blend") => Prior::Blend,
        _ => default,
    }
}

#[test]
#[ignore]
fn probe_cycle() {
    let lr: f64 = env_or("LR", 1e-3);
    let cycles: usize = env_or("CYCLES", 38);
    let variants: usize = env_or("VARIANTS", 8);
    let mut cfg = Config {
        dropout: 0.0,
        ..Config::default()
    };
    if std::env::var("NOPOS").is_ok() {
        cfg.position = mab_model::config::PositionEncoding::None;
    }
    cfg.position_scale = env_or("POSSCALE", cfg.position_scale);
    let whole = data::load_clip(&cmu::data_dir(), "01_01", 120.0).unwrap();
    let clips: Vec<ClipData> = (0..4)
        .map(|k| {
            let mut p = mab_motion::Positions::zeros(cfg.window, whole.points);
            let n = cfg.window * whole.points * 3;
            p.data.copy_from_slice(&whole.data[k * n..(k + 1) * n]);
            ClipData {
                name: format!("c{k}"),
                positions: p,
            }
        })
        .collect();
    let layout = Layout::cmu();
    let mut norm = Normalisation::from_training(&layout, &cmu_names(), &[&whole]).unwrap();
    norm.prior = env_prior(Prior::Blend);
    let mut cache = Default::default();
    let ws: Vec<_> = (0..variants)
        .map(|e| data::epoch_windows(&clips, &mut cache, &layout, &norm, cfg.window, 3, e).unwrap())
        .collect();
    let scales = calibrate(&ws[0], &layout, &mut norm, true);
    if std::env::var("GLOBALSCALE").is_ok() {
        let ms =
            norm.output_scale.iter().map(|v| v * v).sum::<f64>() / norm.output_scale.len() as f64;
        let min = norm
            .output_scale
            .iter()
            .cloned()
            .fold(f64::INFINITY, f64::min);
        eprintln!("output scale: rms {:.4}, min {min:.2e}", ms.sqrt());
        norm.output_scale = vec![ms.sqrt(); norm.output_scale.len()];
    }
    let space = LossSpace::new(&layout, &norm, scales, &Device::Cpu).unwrap();
    let (vm, mab) = fresh_network(&cfg, 1, norm.prior).unwrap();
    let (mut adam, _) = adam_over(&vm, lr).unwrap();
    adam.max_grad_norm = std::env::var("CLIP").ok().and_then(|s| s.parse().ok());
    let mut dr = DropoutRng::new(1);
    for c in 0..cycles {
        let mut ls = Vec::new();
        for w in &ws {
            let idx: Vec<usize> = (0..w.len()).collect();
            let b = w.gather(&idx);
            ls.push(
                train_step(&mab, &mut adam, &space, &b, 0.95, Some(&mut dr))
                    .unwrap()
                    .total,
            );
        }
        if c % 4 == 0 || c + 1 == cycles {
            eprintln!(
                "lr {lr} clip {:?} cycle {c}: {:.3?} gnorm {:.3e}",
                adam.max_grad_norm, ls, adam.last_global_norm
            );
        }
    }
}

#[test]
#[ignore]
fn probe_activation_scale() {
    use candle_core::Tensor;
    let cfg = Config::default();
    let (clips, layout, norm) = one_clip_set("01_01", Prior::LinearResidual).unwrap();
    let w = data::validation_windows(&clips, &layout, &norm, cfg.window).unwrap();
    let b = w.gather(&[0, 1, 2, 3]);
    let (_vm, mab) = fresh_network(&cfg, 1, norm.prior).unwrap();
    let x = Tensor::from_slice(&b.x, (4 * 64, 93), &Device::Cpu).unwrap();
    let m = Tensor::from_slice(&b.mask, (4 * 64, 93), &Device::Cpu).unwrap();
    let mut h = Tensor::cat(&[&x, &m], 1).unwrap();
    let rms = |t: &Tensor| {
        t.sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            .sqrt()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    eprintln!("input rms {:.3}", rms(&h));
    for (i, l) in mab.encoder.iter().enumerate() {
        let z = l.forward(&h).unwrap();
        h = z.maximum(&(&z * 0.01).unwrap()).unwrap();
        eprintln!("encoder {i} rms {:.3}", rms(&h));
    }
    // How much of the encoder output varies with the input (across frames) vs its mean.
    let mean = h.mean_keepdim(0).unwrap();
    let dev = h.broadcast_sub(&mean).unwrap();
    eprintln!(
        "encoder output: mean-part rms {:.3}, varying-part rms {:.3}; positions rms {:.3}",
        rms(&mean),
        rms(&dev),
        (0.5f32).sqrt()
    );
}

/// A small network over the linear prior on the whole training set: does it beat linear
/// interpolation on the validation clips within a few hundred steps?
#[test]
#[ignore]
fn probe_small_network_full_data() {
    use mab_model::train::{train, TrainOptions};
    let lr: f64 = env_or("LR", 1e-3);
    let dir = std::env::temp_dir().join(format!("mab-probe-small-{}", std::process::id()));
    let mut o = TrainOptions::new(cmu::data_dir(), dir.join("m.safetensors"), dir.join("ckpt"));
    o.config = Config {
        dropout: 0.0,
        ..narrow_config()
    };
    o.prior = env_prior(Prior::LinearResidual);
    o.lr = lr;
    o.batch = 32;
    o.epochs = 12;
    o.max_steps_per_epoch = Some(25);
    let r = train(&o, &mut |_| true).unwrap();
    for h in &r.history {
        eprintln!(
            "step {} train {:.4} (prior {:.4}) val RMSE {:.3} mm (prior {:.3}) correction {:.3} mm",
            h.total_steps,
            h.train_loss,
            h.train_prior_loss,
            h.val_rmse_mm,
            h.val_prior_rmse_mm,
            h.val_correction_rms_mm
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
