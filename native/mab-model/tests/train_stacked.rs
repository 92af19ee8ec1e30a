//! A network with stacked fills (issue 11, item 5): the training path's fill (`train::filled`)
//! and inference's (`infer::fill_with`) agree on a real CMU clip, and the mixing weights
//! learn: on a fixed batch the training loss falls well below the prior's.

use candle_core::Device;
use mab_model::config::Config;
use mab_model::data::{self, ClipData};
use mab_model::infer::{fill_with, InferOptions, LoadedModel};
use mab_model::modelfile::{self, ModelFile};
use mab_model::network::init_varmap;
use mab_model::preprocess::{
    clip_transform, decode_point, Layout, Normalisation, Prior, PriorFills,
};
use mab_model::train::{adam_over, filled, train_step, BatchTensors, LossScales, LossSpace};
use mab_motion::masks::{self, Rng, CMU_PARENTS};
use mab_motion::Mask;

mod common;
use common::{clip, cmu_names, tiny_config};

const WINDOW: usize = 32;

/// [`tiny_config`] without dropout, stacking two fills.
fn config() -> Config {
    Config {
        window: WINDOW,
        dropout: 0.0,
        stacked: 2,
        ..tiny_config()
    }
}

/// Clip 16_11's first 128 frames, and a blend-prior normalisation stacking spline and pca.
fn setup() -> (ClipData, Normalisation, Layout) {
    let positions = clip("16_11").slice_frames(0, 4 * WINDOW);
    let layout = Layout::cmu();
    let mut norm = Normalisation::from_training(&layout, &cmu_names(), &[&positions]).unwrap();
    norm.prior = Prior::Blend;
    norm.stacked = vec!["spline".into(), "pca".into()];
    norm.output_scale = vec![0.04; 93];
    let clip = ClipData {
        name: "16_11".into(),
        positions,
    };
    (clip, norm, layout)
}

/// The mask `data::validation_windows` draws for the clip.
fn validation_mask(clip: &ClipData) -> Mask {
    let mut rng = Rng::new(masks::mask_seed(&clip.name, "validation", "mixed"));
    data::mixed_mask(clip.positions.frames, 31, &mut rng)
}

#[test]
fn training_and_inference_fill_alike() {
    let (clip, norm, layout) = setup();
    let cfg = config();
    let (vm, mab) = init_varmap(&cfg, 3).unwrap();
    let windows =
        data::validation_windows(std::slice::from_ref(&clip), &layout, &norm, WINDOW).unwrap();
    assert_eq!(windows.len(), 4, "every window holds a gap");
    assert_eq!(windows.stacked, 2);
    let scales = LossScales::measure(&windows, &layout, &norm);
    let space = LossSpace::new(&layout, &norm, scales, &Device::Cpu).unwrap();
    let bt = BatchTensors::new(&windows.gather(&[0, 1, 2, 3]), &space, &Device::Cpu).unwrap();
    let out = mab.forward(&bt.input, &bt.mask, None).unwrap();
    assert_eq!(out.dims(), [4, WINDOW, 3 * 93]);
    let q: Vec<f32> = filled(&out, &bt, &space)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();

    let mut file = ModelFile::new(cfg.clone(), cmu_names(), CMU_PARENTS.to_vec());
    file.normalisation = norm.to_json();
    let model = LoadedModel::from_parts(file.clone(), mab).unwrap();
    let mask = validation_mask(&clip);
    // The network's own fill: the training path knows nothing of the bone-length projection.
    let opts = InferOptions {
        hop: Some(WINDOW),
        keep_bone_lengths: false,
        prior_beyond_window: false,
        ..InferOptions::default()
    };
    let (y, _) = fill_with(&model, &clip.positions, &mask, 120.0, &opts).unwrap();
    // The model file keeps the stacked fills and the wider first and last layers.
    let path = std::env::temp_dir().join(format!("mab-stacked-{}.safetensors", std::process::id()));
    modelfile::save(&path, &file, &vm).unwrap();
    let again = LoadedModel::load(&path).unwrap();
    std::fs::remove_file(&path).ok();
    assert_eq!(again.normalisation.stacked, ["spline", "pca"]);
    let (y2, _) = fill_with(&again, &clip.positions, &mask, 120.0, &opts).unwrap();
    assert_eq!(y, y2, "the saved model fills as the one in memory");

    let tf = clip_transform(&layout, &norm, &clip.positions, &mask).unwrap();
    let (mut worst, mut moved) = (0.0f64, 0.0f64);
    for f in 0..clip.positions.frames {
        for j in 0..31 {
            if mask.observed(f, j) {
                continue;
            }
            let i = (f * 31 + j) * 3;
            let n = [q[i] as f64, q[i + 1] as f64, q[i + 2] as f64];
            let p = decode_point(&norm, &tf, f, j, n);
            for (a, pa) in p.iter().enumerate() {
                worst = worst.max((pa - y.data[i + a]).abs());
                moved = moved.max((y.data[i + a] - clip.positions.data[i + a]).abs());
            }
        }
    }
    assert!(moved > 1e-3, "nothing was filled ({moved} m)");
    assert!(
        worst < 1e-4,
        "training and inference fills differ by {worst} m"
    );
}

#[test]
fn the_blend_prior_made_from_the_stacked_fills_is_blend() {
    let (clip, norm, layout) = setup();
    let mask = validation_mask(&clip);
    let fills = PriorFills::of(&norm, &layout, &clip.positions, &mask).unwrap();
    let opts = mab_motion::fill::FillOptions {
        max_gap: 0,
        parents: Some(CMU_PARENTS.to_vec()),
    };
    let fill = |m| {
        mab_motion::fill::fill(m, &clip.positions, &mask, &opts)
            .unwrap()
            .positions
    };
    use mab_motion::fill::Method;
    assert_eq!(fills.prior, Some(fill(Method::Blend)));
    assert_eq!(fills.stacked, [fill(Method::Spline), fill(Method::Pca)]);
}

#[test]
fn projected_fills_are_the_fills_kept_on_the_bone_lengths() {
    let (clip, mut norm, layout) = setup();
    let mask = validation_mask(&clip);
    let plain = PriorFills::of(&norm, &layout, &clip.positions, &mask).unwrap();
    norm.project_fills = true;
    let kept = PriorFills::of(&norm, &layout, &clip.positions, &mask).unwrap();
    let mut expect = plain.prior.clone().unwrap();
    mab_motion::fill::bones::keep_observed_lengths(&mut expect, &mask, &CMU_PARENTS).unwrap();
    assert_eq!(kept.prior, Some(expect));
    assert_ne!(kept.prior, plain.prior);
    for (k, p) in kept.stacked.iter().zip(&plain.stacked) {
        let mut e = p.clone();
        mab_motion::fill::bones::keep_observed_lengths(&mut e, &mask, &CMU_PARENTS).unwrap();
        assert_eq!(k, &e);
    }
    // The flag travels with the model file's normalisation; models without it read as off.
    let json = norm.to_json();
    assert_eq!(json["project_fills"], true);
    norm.project_fills = false;
    assert!(norm.to_json().get("project_fills").is_none());
    assert!(Normalisation::from_json(&json).unwrap().project_fills);
}

#[test]
fn a_stacked_network_fits_a_fixed_batch() {
    let (clip, mut norm, layout) = setup();
    norm.output_scale.clear();
    let windows =
        data::validation_windows(std::slice::from_ref(&clip), &layout, &norm, WINDOW).unwrap();
    let scales = mab_model::train::calibrate(&windows, &layout, &mut norm, true);
    let space = LossSpace::new(&layout, &norm, scales, &Device::Cpu).unwrap();
    let (vm, mab) = mab_model::train::fresh_network(&config(), 5, Prior::Blend).unwrap();
    let (mut adam, _) = adam_over(&vm, 3e-3).unwrap();
    let batch = windows.gather(&[0, 1, 2, 3]);
    let first = train_step(&mab, &mut adam, &space, &batch, 0.95, None).unwrap();
    let mut last = first;
    for _ in 0..150 {
        last = train_step(&mab, &mut adam, &space, &batch, 0.95, None).unwrap();
    }
    assert!(
        last.total < 0.2 * first.prior,
        "loss {} after 150 steps, the prior's {}",
        last.total,
        first.prior
    );
}
