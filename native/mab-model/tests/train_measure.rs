//! Measurements and the long training run, kept out of the default test run (`#[ignore]`):
//!
//! ```text
//! cargo test --profile test-release -p mab-model --test train_measure -- --ignored --nocapture measure
//! MAB_TRAIN_DIR=/work/ckpt MAB_TRAIN_EPOCHS=40 \
//!   cargo test --profile test-release -p mab-model --test train_measure -- --ignored --nocapture full_run
//! ```
//!
//! `full_run` trains the default network on every non-test CMU clip with the paper's settings
//! (batch 96, lr 1e-3, λ 0.95), checkpointing to `$MAB_TRAIN_DIR` and resuming from it when
//! restarted; the model file goes to `$MAB_TRAIN_DIR/model.safetensors`.

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{Device, Tensor};
use mab_model::config::Config;
use mab_model::data::{epoch_windows, load_clip, load_dataset, VALIDATION_CLIPS};
use mab_model::infer::{fill_with, InferOptions, LoadedModel};
use mab_model::modelfile::ModelFile;
use mab_model::network::{init_varmap, Adam, DropoutRng};
use mab_model::preprocess::{Layout, Normalisation};
use mab_model::train::{loss, train, BatchTensors, LossSpace, TrainOptions};
use mab_motion::cmu;
use mab_motion::masks::{protocol_b, CMU_JOINTS, CMU_PARENTS};

fn names() -> Vec<String> {
    CMU_JOINTS.iter().map(|s| s.to_string()).collect()
}

#[test]
#[ignore]
fn measure_step_and_inference() {
    let cfg = Config::default();
    let layout = Layout::cmu();
    let data = cmu::data_dir();
    let t0 = Instant::now();
    let only: Vec<String> = [
        "02_04", "16_01", "16_30", "05_02", "127_02", "49_02", "14_05", "09_01",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let ds = load_dataset(&data, 120.0, &[], Some(&only)).unwrap();
    let clips: Vec<_> = ds.train.iter().map(|c| &c.positions).collect();
    let norm = Normalisation::from_training(&layout, &names(), &clips).unwrap();
    let windows = epoch_windows(
        &ds.train,
        &mut Default::default(),
        &layout,
        &norm,
        cfg.window,
        1,
        0,
    )
    .unwrap();
    eprintln!(
        "data: {} windows in {:.2} s",
        windows.len(),
        t0.elapsed().as_secs_f64()
    );
    let (vm, mab) = init_varmap(&cfg, 1).unwrap();
    let scales = mab_model::train::LossScales::measure(&windows, &layout, &norm);
    let space = LossSpace::new(&layout, &norm, scales, &Device::Cpu).unwrap();
    let vars = {
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        names.iter().map(|n| data[*n].clone()).collect()
    };
    let mut adam = Adam::new(vars, 1e-3);
    let mut rng = DropoutRng::new(3);
    let idx: Vec<usize> = (0..96).map(|i| i % windows.len()).collect();
    let b = windows.gather(&idx);
    let mut times = Vec::new();
    for _ in 0..6 {
        let t = Instant::now();
        let bt = BatchTensors::new(&b, &space, &Device::Cpu).unwrap();
        let out = mab.forward(&bt.x, &bt.mask, Some(&mut rng)).unwrap();
        let (total, _, _, _) = loss(&out, &bt, &space, 0.95).unwrap();
        let grads = total.backward().unwrap();
        adam.step(&grads).unwrap();
        let _ = total.to_scalar::<f32>().unwrap();
        times.push(t.elapsed().as_secs_f64());
    }
    eprintln!("training step, batch 96 x 64, default config: {times:.3?} s");
    let bt = BatchTensors::new(&b, &space, &Device::Cpu).unwrap();
    let t = Instant::now();
    let out = mab.forward(&bt.x, &bt.mask, Some(&mut rng)).unwrap();
    let t_fwd = t.elapsed().as_secs_f64();
    let (total, _, _, _) = loss(&out, &bt, &space, 0.95).unwrap();
    let t_loss = t.elapsed().as_secs_f64() - t_fwd;
    let grads = total.backward().unwrap();
    let t_bwd = t.elapsed().as_secs_f64() - t_fwd - t_loss;
    adam.step(&grads).unwrap();
    let t_adam = t.elapsed().as_secs_f64() - t_fwd - t_loss - t_bwd;
    let plain = out.sqr().unwrap().sum_all().unwrap();
    let t2 = Instant::now();
    let _ = plain.backward().unwrap();
    eprintln!(
        "forward {t_fwd:.3} s, loss {t_loss:.3} s, backward {t_bwd:.3} s, adam {t_adam:.3} s; backward of a plain sum {:.3} s",
        t2.elapsed().as_secs_f64()
    );
    let mut file = ModelFile::new(cfg.clone(), names(), CMU_PARENTS.to_vec());
    file.normalisation = norm.to_json();
    let model = LoadedModel::from_parts(file, mab).unwrap();
    let x = load_clip(&data, "02_05", 120.0)
        .unwrap()
        .slice_frames(0, 1000);
    let mask = protocol_b(1000, 31, 80, 1);
    for (hop, batch) in [(48, 64), (64, 64)] {
        let opts = InferOptions {
            hop: Some(hop),
            max_batch: batch,
            ..InferOptions::default()
        };
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            let t = Instant::now();
            let (_, stats) = fill_with(&model, &x, &mask, 120.0, &opts).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            assert!(stats.windows > 0);
        }
        eprintln!(
            "fill 1000 frames, window 64 hop {hop}: best of 5 {:.1} ms",
            best * 1e3
        );
    }
    // The network alone on 16 windows of 64 frames (the 1,000-frame clip without overlap).
    let xs = Tensor::zeros((16, 64, 93), candle_core::DType::F32, &Device::Cpu).unwrap();
    let ms = Tensor::ones((16, 64, 93), candle_core::DType::F32, &Device::Cpu).unwrap();
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        let _ = model.mab.forward(&xs, &ms, None).unwrap();
        best = best.min(t.elapsed().as_secs_f64());
    }
    eprintln!("network forward 16 x 64 frames: {:.1} ms", best * 1e3);
}

#[test]
#[ignore]
fn full_run() {
    let dir = PathBuf::from(std::env::var("MAB_TRAIN_DIR").unwrap_or_else(|_| "/work/ckpt".into()));
    let epochs: usize = std::env::var("MAB_TRAIN_EPOCHS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let mut opts = TrainOptions::new(cmu::data_dir(), dir.join("model.safetensors"), dir.clone());
    opts.epochs = epochs;
    opts.seed = std::env::var("MAB_TRAIN_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    opts.resume = true;
    opts.max_steps_per_epoch = std::env::var("MAB_TRAIN_STEPS")
        .ok()
        .and_then(|s| s.parse().ok());
    eprintln!(
        "training {} epochs into {}; validation clips {:?}",
        epochs,
        dir.display(),
        VALIDATION_CLIPS
    );
    let report = train(&opts, &mut |p| {
        if let Some(v) = p.validation_loss {
            eprintln!(
                "epoch {}/{}: train {:.6} val {:.6} ({:.0} s)",
                p.epoch + 1,
                p.epochs,
                p.loss,
                v,
                p.elapsed_seconds
            );
        } else if p.step % 10 == 0 {
            eprintln!("{}", p.step_line());
        }
        true
    })
    .unwrap();
    eprintln!(
        "done: {} epochs, best {:?}, initial val {:.6} ({:?}), {:.0} s, {:.3} s/step, {} train clips, {} validation clips ({} windows)",
        report.history.len(),
        report.best_epoch,
        report.initial_val_loss,
        opts.prior,
        report.wall_seconds,
        report.mean_step_seconds,
        report.train_clips,
        report.validation_clips,
        report.validation_windows
    );
}
