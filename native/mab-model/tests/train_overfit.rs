//! The overfit test of the training path (issue 11): one fixed batch of 4 real training
//! windows under a fixed mask, 300 steps of the step `mab train` and the C ABI's fine-tuning
//! run ([`train_step`]), on the paper's network over the blend prior. A training path that
//! works memorises 4 windows: the loss falls to 1% of its first value and the fill of the
//! masked entries is at least 5× closer to the truth than blend's. (Its twin through the C
//! ABI is tests/abi/tests/overfit.rs.)

use candle_core::Device;
use mab_model::config::Config;
use mab_model::data;
use mab_model::network::DropoutRng;
use mab_model::preprocess::Prior;
use mab_model::train::{
    adam_over, calibrate, fresh_network, loss, prior_output, train_step, BatchTensors, LossSpace,
};

mod common;
use common::one_clip_set;

#[test]
fn the_training_step_memorises_a_fixed_batch() {
    let (clips, layout, mut norm) = one_clip_set("01_01", Prior::Blend).unwrap();
    let cfg = Config {
        dropout: 0.0,
        ..Config::default()
    };
    // The clip's fixed validation mask (seeded by its name); the first 4 windows with a gap.
    let all = data::validation_windows(&clips, &layout, &norm, cfg.window).unwrap();
    let batch = all.gather(&[0, 1, 2, 3]);
    let mut windows = all.clone();
    windows.x = batch.x.clone();
    windows.mask = batch.mask.clone();
    windows.target = batch.target.clone();
    windows.bones = batch.bones.clone();
    windows.metres_per_unit = batch.metres_per_unit.clone();
    windows.clip = vec![0; 4];
    let scales = calibrate(&windows, &layout, &mut norm, true);
    let space = LossSpace::new(&layout, &norm, scales, &Device::Cpu).unwrap();
    let (vm, mab) = fresh_network(&cfg, 1, norm.prior).unwrap();
    let (mut adam, _) = adam_over(&vm, 1e-3).unwrap();
    let mut dropout = DropoutRng::new(1);
    let mut losses = Vec::new();
    for _ in 0..300 {
        let s = train_step(&mab, &mut adam, &space, &batch, 0.95, Some(&mut dropout)).unwrap();
        assert!(s.total.is_finite());
        losses.push(s.total);
    }
    // RMSE (mm) over the masked entries: the network's fill and blend's (the prior itself).
    let bt = BatchTensors::new(&batch, &space, &Device::Cpu).unwrap();
    let rmse = |out: &candle_core::Tensor| {
        let (_, _, _, sq) = loss(out, &bt, &space, 0.95).unwrap();
        let missing = batch.mask.iter().filter(|m| **m == 0.0).count() as f64;
        (sq.to_scalar::<f32>().unwrap() as f64 / missing).sqrt() * 1000.0
    };
    let net = rmse(&mab.forward(&bt.x, &bt.mask, None).unwrap());
    let blend = rmse(&prior_output(&bt, &space).unwrap());
    let (first, last) = (losses[0], *losses.last().unwrap());
    eprintln!(
        "loss {first:.4e} -> {last:.4e} ({:.2}% of the first); RMSE over the masked entries: \
         network {net:.3} mm, blend {blend:.3} mm ({:.1}x)",
        100.0 * last / first,
        blend / net
    );
    assert!(last <= 0.01 * first, "loss {first} -> {last}");
    assert!(net * 5.0 <= blend, "network {net} mm, blend {blend} mm");
}
