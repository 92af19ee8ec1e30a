//! The overfit test of the training path through the C ABI's fine-tuning
//! (`mab_trainer_new`, `mab_trainer_add_clip`, `mab_trainer_run`): the twin of
//! native/mab-model/tests/train_overfit.rs. The paper's network, fresh as `mab train` makes it
//! over the blend prior (dropout 0), fine-tunes on 4 clips of one window each cut from CMU
//! 01_01, batch 4, one fixed mask per clip (`mask_variants` 1): every epoch is the same batch.
//! After 300 steps the loss must be at most 1% of the first, and since the loss is in units
//! of the prior's own error on that batch (`LossScales`: the prior alone scores 1), a final
//! total ≤ 0.038 means `Loss_p` ≤ 0.04: an RMSE over the masked entries at most a fifth of
//! blend's.

#[macro_use]
mod common;
use common::*;
use std::ffi::{c_char, c_void};
use std::ptr::null_mut;

use mab_model::config::Config;
use mab_model::data::{self, ClipData};
use mab_model::preprocess::{Layout, Normalisation, Prior};
use mab_model::train::{fresh_network, residual_output_scale};

const CLIP: &str = "01_01";

/// The model file: a fresh network and 01_01's statistics with the blend prior, its output
/// scale measured on the first epoch's windows of the 4 clips, as `mab train` would.
fn model_bytes(clips: &[ClipData], cfg: &Config) -> Vec<u8> {
    let layout = Layout::cmu();
    let joints: Vec<String> = mab_motion::masks::CMU_JOINTS
        .iter()
        .map(|s| s.to_string())
        .collect();
    let whole = data::load_clip(&data(), CLIP, 120.0).unwrap();
    let mut norm = Normalisation::from_training(&layout, &joints, &[&whole]).unwrap();
    norm.prior = Prior::Blend;
    let first = data::epoch_windows(
        clips,
        &mut data::MaskCache::cycling(1),
        &layout,
        &norm,
        cfg.window,
        SEED,
        0,
    )
    .unwrap();
    assert_eq!(first.len(), 4, "every clip's window has a gap");
    norm.output_scale = residual_output_scale(&first);
    let (vm, _) = fresh_network(cfg, 1, norm.prior).unwrap();
    let mut file = mab_model::modelfile::ModelFile::new(
        cfg.clone(),
        joints,
        mab_motion::masks::CMU_PARENTS.to_vec(),
    );
    file.normalisation = norm.to_json();
    mab_model::modelfile::to_bytes(&file, &vm).unwrap()
}

const SEED: u64 = 3;

unsafe extern "C" fn record(user: *mut c_void, _epoch: usize, _step: usize, loss: f64) -> bool {
    let losses = unsafe { &mut *(user as *mut Vec<f64>) };
    losses.push(loss);
    true
}

#[test]
fn fine_tuning_through_the_abi_memorises_a_fixed_batch() {
    let cfg = Config {
        dropout: 0.0,
        ..Config::default()
    };
    let whole = data::load_clip(&data(), CLIP, 120.0).unwrap();
    // The first 4 windows of the take, one clip each.
    let n = cfg.window * whole.points * 3;
    let clips: Vec<ClipData> = whole
        .data
        .chunks_exact(n)
        .take(4)
        .enumerate()
        .map(|(k, w)| ClipData {
            name: format!("{CLIP}:{k}"),
            positions: mab_motion::Positions::from_vec(cfg.window, whole.points, w.to_vec())
                .unwrap(),
        })
        .collect();
    let bytes = model_bytes(&clips, &cfg);
    let mut e = Err::new();
    let load = f!(mab_model_load_bytes: fn(*const u8, usize, *mut H, *mut c_char, usize) -> Status);
    let mut model: H = null_mut();
    assert_eq!(
        unsafe { load(bytes.as_ptr(), bytes.len(), &mut model, e.p(), e.len()) },
        OK,
        "{}",
        e.text()
    );
    let epochs = 300;
    let opts = TrainOptions {
        epochs,
        batch: 4,
        learning_rate: 1e-3,
        lambda: 0.95,
        seed: SEED,
        max_steps_per_epoch: 0,
        mask_variants: 1,
    };
    let mut trainer: H = null_mut();
    let mut losses: Vec<f64> = Vec::new();
    let mut trained: H = null_mut();
    unsafe {
        assert_ok(TrainerCall::new(model, &opts, &mut trainer).run(&mut e), &e);
        for c in &clips {
            let p: Vec<f32> = c.positions.data.iter().map(|v| *v as f32).collect();
            let valid = vec![1u8; cfg.window * c.positions.points];
            assert_ok(
                AddClipCall::new(trainer, &p, &valid, cfg.window).run(&mut e),
                &e,
            );
        }
        let user = &mut losses as *mut Vec<f64> as *mut c_void;
        let s = RunCall::new(trainer, Some(record), user, &mut trained).run(&mut e);
        assert_ok(s, &e);
    }
    assert_eq!(losses.len(), epochs, "one step per epoch");
    let (first, last) = (losses[0], losses[epochs - 1]);
    eprintln!(
        "ABI fine-tuning: loss {first:.4e} -> {last:.4e} ({:.2}% of the first)",
        100.0 * last / first
    );
    assert!(last <= 0.01 * first, "loss {first} -> {last}");
    assert!(
        last <= 0.038,
        "final loss {last}: the fill is not 5x better than blend"
    );
    let free = f!(mab_model_free: fn(H));
    unsafe {
        free(trained);
        f!(mab_trainer_free: fn(H))(trainer);
        free(model);
    }
}
