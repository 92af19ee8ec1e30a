//! Hyper-parameter probes on validation clips with a small network (`#[ignore]`; run by hand:
//! `cargo test --profile test-release -p mab-model --test train_probe -- --ignored --nocapture`).

use mab_model::config::Config;
use mab_model::preprocess::Prior;
use mab_model::train::{train, TrainOptions};
use mab_motion::cmu;

mod common;
use common::{env_or, narrow_config};

fn run(prior: Prior, lr: f64, epochs: usize, steps: usize) -> (f64, Vec<f64>) {
    let dir =
        std::env::temp_dir().join(format!("mab-probe-{:?}-{lr}-{}", prior, std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut o = TrainOptions::new(cmu::data_dir(), dir.join("m.safetensors"), dir.join("ckpt"));
    o.config = narrow_config();
    o.epochs = epochs;
    o.lr = lr;
    o.prior = prior;
    o.max_steps_per_epoch = Some(steps);
    let r = train(&o, &mut |_| true).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    (
        r.initial_val_loss,
        r.history.iter().map(|h| h.val_rmse_mm).collect(),
    )
}

#[test]
#[ignore]
fn probe_learning_rate_with_linear_prior() {
    let epochs: usize = env_or("PROBE_EPOCHS", 6);
    for lr in [1e-3, 3e-4, 1e-4] {
        let (init, rmse) = run(Prior::LinearResidual, lr, epochs, 14);
        eprintln!(
            "linear prior, lr {lr}: initial val loss {init:.6}, val RMSE mm per epoch {rmse:.2?}"
        );
    }
}

#[test]
#[ignore]
fn probe_fit_one_clip() {
    let dir = std::env::temp_dir().join(format!("mab-probe-fit-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let priors: Vec<Prior> = match std::env::var("PROBE_PRIORS") {
        Ok(v) => v
            .split(',')
            .map(|p| match p {
                "zero" => Prior::Zero,
                "linear" => Prior::Linear,
                _ => Prior::LinearResidual,
            })
            .collect(),
        Err(_) => vec![Prior::LinearResidual, Prior::Linear, Prior::Zero],
    };
    for prior in priors {
        let mut o = TrainOptions::new(
            cmu::data_dir(),
            dir.join("m.safetensors"),
            dir.join(format!("{prior:?}")),
        );
        o.config = Config {
            dropout: env_or("PROBE_DROPOUT", 0.4),
            ..narrow_config()
        };
        o.epochs = env_or("PROBE_EPOCHS", 60);
        o.batch = 16;
        o.lr = env_or("PROBE_LR", 1e-3);
        o.prior = prior;
        o.clips = Some(vec!["16_11".into(), "16_12".into()]);
        o.validation = vec!["16_13".into()];
        let r = train(&o, &mut |_| true).unwrap();
        // A tenth of the epochs: the training loss and the validation RMSE.
        let (tr, va): (Vec<f64>, Vec<f64>) = r
            .history
            .iter()
            .step_by(o.epochs / 10)
            .map(|h| (h.train_loss, h.val_rmse_mm))
            .unzip();
        eprintln!(
            "{prior:?}: steps/epoch {} initial {:.6} train {tr:.6?} val mm {va:.2?}",
            r.history[0].steps, r.initial_val_loss
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
