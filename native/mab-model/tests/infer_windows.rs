//! Windowed inference on real CMU clips with a small seeded network: any length, observed
//! entries bit-exact, bounded batches, resampling, and the errors bad input gives.

use mab_model::infer::{fill, fill_with, window_starts, InferOptions, LoadedModel};
use mab_model::modelfile::{self, ModelFile};
use mab_model::network::init_varmap;
use mab_model::preprocess::Normalisation;
use mab_motion::masks::protocol_b;
use mab_motion::{Mask, Positions};

mod common;
use common::{clip, seeded_model, tiny_config};

/// A seeded, untrained network of [`tiny_config`] with normalisation statistics from a real
/// clip, its model file and variables.
fn model() -> (LoadedModel, ModelFile, candle_nn::VarMap) {
    seeded_model(tiny_config())
}

fn assert_observed_exact(input: &Positions, mask: &Mask, output: &Positions) {
    assert_eq!((input.frames, input.points), (output.frames, output.points));
    for f in 0..input.frames {
        for j in 0..input.points {
            let (a, b) = (input.xyz(f, j), output.xyz(f, j));
            if mask.observed(f, j) {
                for k in 0..3 {
                    assert_eq!(a[k].to_bits(), b[k].to_bits(), "frame {f} point {j}");
                }
            } else {
                assert!(
                    b.iter().all(|v| v.is_finite()),
                    "frame {f} point {j} not filled"
                );
            }
        }
    }
}

#[test]
fn one_frame_and_a_clip_off_the_hop() {
    let (model, _, _) = model();
    let x = clip("16_11");
    // One frame, three joints missing.
    let one = x.slice_frames(100, 101);
    let mut m1 = Mask::all_observed(1, 31);
    for j in [5, 21, 28] {
        m1.set(0, j, false);
    }
    let y1 = fill(&model, &one, &m1, 120.0).unwrap();
    assert_observed_exact(&one, &m1, &y1);

    // 1,000 frames: neither a multiple of the hop (24) nor of the window (32).
    let long = x.slice_frames(0, 1000.min(x.frames));
    let frames = long.frames;
    assert_ne!(frames % 24, 0);
    let mask = protocol_b(frames, 31, 80, 3);
    let (y, stats) = fill_with(&model, &long, &mask, 120.0, &InferOptions::default()).unwrap();
    assert_observed_exact(&long, &mask, &y);
    assert_eq!(stats.windows, window_starts(frames, 32, 24).len());
    let starts = window_starts(frames, 32, 24);
    assert_eq!(*starts.last().unwrap(), frames - 32);

    // Values under the mask never matter.
    let mut garbage = long.clone();
    for f in 0..frames {
        for j in 0..31 {
            if !mask.observed(f, j) {
                let i = (f * 31 + j) * 3;
                garbage.data[i] = f64::NAN;
                garbage.data[i + 2] = 1e30;
            }
        }
    }
    let y2 = fill(&model, &garbage, &mask, 120.0).unwrap();
    for f in 0..frames {
        for j in 0..31 {
            if !mask.observed(f, j) {
                assert_eq!(y.xyz(f, j), y2.xyz(f, j));
            }
        }
    }
}

#[test]
fn missing_root_and_shoulders_are_filled() {
    let (model, _, _) = model();
    let x = clip("16_11").slice_frames(0, 200);
    let mut mask = Mask::all_observed(200, 31);
    for f in 50..90 {
        for j in [0, 17, 24, 3] {
            mask.set(f, j, false);
        }
    }
    let (y, stats) = fill_with(&model, &x, &mask, 120.0, &InferOptions::default()).unwrap();
    assert_observed_exact(&x, &mask, &y);
    assert_eq!(stats.root_filled, 40);
    assert_eq!(stats.heading_filled, 40);
}

#[test]
fn another_frame_rate_is_resampled() {
    let (model, _, _) = model();
    let x = clip("16_11").slice_frames(0, 301);
    let mask = protocol_b(301, 31, 40, 9);
    for fps in [60.0, 240.0, 100.0] {
        let (y, stats) = fill_with(&model, &x, &mask, fps, &InferOptions::default()).unwrap();
        assert_observed_exact(&x, &mask, &y);
        let expect = ((300.0 / fps) * 120.0 + 1e-9).floor() as usize + 1;
        assert_eq!(stats.model_frames, expect, "{fps} fps");
    }
}

#[test]
fn long_clip_runs_in_bounded_batches() {
    let (model, _, _) = model();
    let base = clip("16_11");
    // 200,000 frames made of the clip played back and forth (continuous motion).
    let frames = 200_000;
    let mut data = Vec::with_capacity(frames * 31 * 3);
    let period = 2 * (base.frames - 1);
    for f in 0..frames {
        let k = f % period;
        let src = if k < base.frames { k } else { period - k };
        data.extend_from_slice(base.frame(src));
    }
    let long = Positions::from_vec(frames, 31, data).unwrap();
    let mask = protocol_b(frames, 31, 120, 11);
    let opts = InferOptions {
        hop: Some(24),
        max_batch: 48,
        ..InferOptions::default()
    };
    let (y, stats) = fill_with(&model, &long, &mask, 120.0, &opts).unwrap();
    let windows = window_starts(frames, 32, 24).len();
    assert_eq!(stats.windows, windows);
    assert!(stats.largest_batch <= 48);
    assert_eq!(stats.batches, (windows - stats.skipped).div_ceil(48));
    assert_observed_exact(&long, &mask, &y);
}

#[test]
fn windows_without_gaps_are_skipped_and_change_nothing() {
    let (model, _, _) = model();
    let x = clip("16_11");
    let frames = x.frames;
    assert!(frames > 500);
    // Two gaps, in frames 100..130 and 400..420: most windows hold none.
    let mut mask = Mask::all_observed(frames, 31);
    for f in (100..130).chain(400..420) {
        for j in [19, 20, 21] {
            mask.set(f, j, false);
        }
    }
    let (y, stats) = fill_with(&model, &x, &mask, 120.0, &InferOptions::default()).unwrap();
    let every = InferOptions {
        every_window: true,
        ..InferOptions::default()
    };
    let (z, all) = fill_with(&model, &x, &mask, 120.0, &every).unwrap();
    assert_eq!(all.skipped, 0);
    assert_eq!(stats.windows, all.windows);
    // Windows start every 24 frames and are 32 long: the ones touching a gap.
    let touching = window_starts(frames, 32, 24)
        .into_iter()
        .filter(|s| (*s..s + 32).any(|f| (100..130).contains(&f) || (400..420).contains(&f)))
        .count();
    assert_eq!(stats.windows - stats.skipped, touching);
    assert!(y
        .data
        .iter()
        .zip(&z.data)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    assert_observed_exact(&x, &mask, &y);
}

#[test]
fn save_load_fill_is_bit_identical() {
    let (model, file, vm) = model();
    let dir = std::env::temp_dir().join(format!("mab-infer-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tiny.safetensors");
    modelfile::save(&path, &file, &vm).unwrap();
    let again = LoadedModel::load(&path).unwrap();
    let x = clip("16_11").slice_frames(0, 150);
    let mask = protocol_b(150, 31, 40, 5);
    let a = fill(&model, &x, &mask, 120.0).unwrap();
    let b = fill(&again, &x, &mask, 120.0).unwrap();
    assert!(a
        .data
        .iter()
        .zip(&b.data)
        .all(|(p, q)| p.to_bits() == q.to_bits()));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let (model, _, _) = model();
    let x = clip("16_11").slice_frames(0, 40);
    let mask = Mask::all_observed(40, 31);
    let mut nan = x.clone();
    nan.data[(12 * 31 + 7) * 3 + 1] = f64::NAN;
    let e = fill(&model, &nan, &mask, 120.0).unwrap_err().to_string();
    assert!(e.contains("frame 12") && e.contains("point 7"), "{e}");

    let wrong = Positions::zeros(40, 30);
    let e = fill(&model, &wrong, &Mask::all_observed(40, 30), 120.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("31"), "{e}");

    let none = Mask::from_vec(40, 31, vec![false; 40 * 31]).unwrap();
    assert!(fill(&model, &x, &none, 120.0).is_err());
    assert!(fill(&model, &x, &mask, 0.0).is_err());
    assert!(fill(&model, &x, &Mask::all_observed(39, 31), 120.0).is_err());
    // No frames: nothing to do.
    let empty = Positions::zeros(0, 31);
    assert_eq!(
        fill(&model, &empty, &Mask::all_observed(0, 31), 120.0)
            .unwrap()
            .frames,
        0
    );
}

#[test]
fn every_prior_fills_and_keeps_observed_entries() {
    use mab_model::preprocess::Prior;
    let (_, mut file, vm) = model();
    let x = clip("16_11").slice_frames(0, 130);
    let mask = protocol_b(130, 31, 40, 21);
    let mut outputs = Vec::new();
    for prior in [Prior::Zero, Prior::Linear, Prior::LinearResidual] {
        let mut norm = Normalisation::from_json(&file.normalisation).unwrap();
        norm.prior = prior;
        file.normalisation = norm.to_json();
        let (_, mab) = init_varmap(&tiny_config(), 7).unwrap();
        let _ = &vm;
        let model = LoadedModel::from_parts(file.clone(), mab).unwrap();
        let y = fill(&model, &x, &mask, 120.0).unwrap();
        assert_observed_exact(&x, &mask, &y);
        outputs.push(y);
    }
    // The prior changes what the network sees, so the fills differ.
    assert_ne!(outputs[0], outputs[1]);
    assert_ne!(outputs[1], outputs[2]);
}
