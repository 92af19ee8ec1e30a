//! The dropout spread of `fill_with_spread` on a real CMU clip with a small seeded network:
//! the fill is `fill_with`'s, the spread is deterministic, zero where observed, positive in
//! the gap and moved by the seed.

use mab_model::config::Config;
use mab_model::infer::{fill_with, fill_with_spread, InferOptions, LoadedModel};
use mab_model::preprocess::Prior;
use mab_motion::fill::{fill, FillOptions, Method};
use mab_motion::masks::CMU_PARENTS;
use mab_motion::{Mask, Positions};

mod common;
use common::{clip, seeded_model, tiny_config};

fn model(dropout: f32) -> LoadedModel {
    seeded_model(Config {
        dropout,
        ..tiny_config()
    })
    .0
}

#[test]
fn dropout_spread_is_seeded_and_only_in_gaps() {
    let m = model(0.4);
    let x = clip("16_11").slice_frames(0, 200);
    let mut mask = Mask::all_observed(x.frames, 31);
    // The left forearm and hand (19, 20) for 60 frames.
    for f in 70..130 {
        for j in [19, 20] {
            mask.set(f, j, false);
        }
    }
    let opts = InferOptions::default();
    let (plain, _) = fill_with(&m, &x, &mask, 120.0, &opts).unwrap();
    let (filled, spread) = fill_with_spread(&m, &x, &mask, 120.0, &opts, 4, 99).unwrap();
    assert_eq!(spread.len(), x.frames * 31);
    let bits = |p: &Positions| p.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&filled), bits(&plain), "the spread changed the fill");
    for f in 0..x.frames {
        for j in 0..31 {
            let s = spread[f * 31 + j];
            if mask.observed(f, j) {
                assert_eq!(s, 0.0, "frame {f} point {j}");
            } else {
                assert!(s.is_finite() && s > 0.0, "frame {f} point {j}: {s}");
            }
        }
    }
    let (_, again) = fill_with_spread(&m, &x, &mask, 120.0, &opts, 4, 99).unwrap();
    assert_eq!(
        spread.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        again.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    let (_, other) = fill_with_spread(&m, &x, &mask, 120.0, &opts, 4, 100).unwrap();
    assert_ne!(spread, other, "the seed did not change the dropout masks");
    // A different rate goes through resampling with the same dropout.
    let (_, resampled) = fill_with_spread(&m, &x, &mask, 100.0, &opts, 3, 99).unwrap();
    assert!((70..130).all(|f| resampled[f * 31 + 19] > 0.0));
}

#[test]
fn too_few_passes_and_no_dropout_are_errors() {
    let x = clip("16_11").slice_frames(0, 64);
    let mut mask = Mask::all_observed(x.frames, 31);
    mask.set(10, 5, false);
    let opts = InferOptions::default();
    let e = fill_with_spread(&model(0.4), &x, &mask, 120.0, &opts, 1, 0).unwrap_err();
    assert!(e.to_string().contains("at least 2"), "{e}");
    let e = fill_with_spread(&model(0.0), &x, &mask, 120.0, &opts, 8, 0).unwrap_err();
    assert!(e.to_string().contains("no dropout"), "{e}");
}

#[test]
fn past_the_reach_the_fill_is_the_prior_and_the_spread_still_the_networks() {
    let mut m = model(0.4);
    m.normalisation.prior = Prior::Blend;
    let x = clip("16_11").slice_frames(0, 240);
    let mut mask = Mask::all_observed(x.frames, 31);
    // The left forearm and hand for 100 frames: frames 102 to 137 are over one window (32)
    // from the nearest observation.
    for f in 70..170 {
        for j in [19, 20] {
            mask.set(f, j, false);
        }
    }
    let opts = |reach: bool| InferOptions {
        keep_bone_lengths: false,
        prior_beyond_window: reach,
        ..InferOptions::default()
    };
    let (kept, _) = fill_with(&m, &x, &mask, 120.0, &opts(true)).unwrap();
    let (net, _) = fill_with(&m, &x, &mask, 120.0, &opts(false)).unwrap();
    let opt = FillOptions {
        max_gap: 0,
        parents: Some(CMU_PARENTS.to_vec()),
    };
    let blend = fill(Method::Blend, &x, &mask, &opt).unwrap().positions;
    let far = mask.frames_to_observed();
    for f in 70..170 {
        for j in [19, 20] {
            let (k, n, b) = (kept.xyz(f, j), net.xyz(f, j), blend.xyz(f, j));
            if far[f * 31 + j] > 32 {
                assert_eq!(k, b, "frame {f} point {j}: past the reach, the prior");
            } else {
                assert_eq!(k, n, "frame {f} point {j}: within the reach, the network");
            }
        }
    }
    assert_ne!(kept, net);
    let (filled, spread) = fill_with_spread(&m, &x, &mask, 120.0, &opts(true), 3, 5).unwrap();
    assert_eq!(filled, kept);
    assert!((103..137).all(|f| spread[f * 31 + 19] > 0.0));
}
