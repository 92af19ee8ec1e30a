//! What the mab-model suites (and the parity example) share: network sizes, CMU's joint names
//! and clips, a seeded model with real normalisation statistics, a VarMap's variables and
//! gradients, settings from the environment. Each suite uses part of it.
#![allow(dead_code)]

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use mab_model::config::Config;
use mab_model::data::{load_clip, ClipData};
use mab_model::error::Result;
use mab_model::infer::LoadedModel;
use mab_model::modelfile::ModelFile;
use mab_model::network::{init_varmap, DropoutRng};
use mab_model::preprocess::{Layout, Normalisation, Prior};
use mab_motion::masks::{CMU_JOINTS, CMU_PARENTS};
use mab_motion::{cmu, Positions};

/// A network of these widths, the rest of the configuration default: the encoder's layers,
/// `heads` attention heads of `head_dim` each, the LSTM's width, the decoder's layers.
pub fn widths(
    encoder: &[usize],
    heads: usize,
    head_dim: usize,
    lstm: usize,
    decoder: &[usize],
) -> Config {
    Config {
        encoder_hidden: encoder.to_vec(),
        attention_heads: heads,
        head_dim,
        lstm_hidden: lstm,
        decoder_hidden: decoder.to_vec(),
        ..Config::default()
    }
}

/// `widths` (from [`widths`]) over `points` points and windows of `window` frames.
pub fn sized(points: usize, window: usize, widths: Config) -> Config {
    Config {
        points,
        window,
        ..widths
    }
}

/// The small network of the inference and stacked-fill suites, over windows of 32 frames.
pub fn tiny_config() -> Config {
    Config {
        window: 32,
        ..widths(&[48, 32], 2, 16, 16, &[32])
    }
}

/// The narrow network of the training probes and of the parity harness (the default window).
pub fn narrow_config() -> Config {
    widths(&[128, 128], 2, 64, 64, &[128])
}

/// CMU's 31 joint names.
pub fn cmu_names() -> Vec<String> {
    CMU_JOINTS.iter().map(|s| s.to_string()).collect()
}

/// CMU clip `name` (e.g. `02_04`) at 120 fps from the shared data.
pub fn clip(name: &str) -> Positions {
    load_clip(&cmu::data_dir(), name, 120.0).expect("the shared CMU data")
}

/// CMU clip `name` as a training set of one clip, with the normalisation of that clip under
/// `prior`.
pub fn one_clip_set(name: &str, prior: Prior) -> Result<(Vec<ClipData>, Layout, Normalisation)> {
    let positions = load_clip(&cmu::data_dir(), name, 120.0)?;
    let layout = Layout::cmu();
    let mut norm = Normalisation::from_training(&layout, &cmu_names(), &[&positions])?;
    norm.prior = prior;
    let clips = vec![ClipData {
        name: name.into(),
        positions,
    }];
    Ok((clips, layout, norm))
}

/// A seeded (7), untrained network of `cfg` over CMU's joints with the normalisation
/// statistics of clip 02_04: the loaded model, its model file and its variables.
pub fn seeded_model(cfg: Config) -> (LoadedModel, ModelFile, candle_nn::VarMap) {
    let norm = Normalisation::from_training(&Layout::cmu(), &cmu_names(), &[&clip("02_04")]);
    let (vm, mab) = init_varmap(&cfg, 7).unwrap();
    let mut file = ModelFile::new(cfg, cmu_names(), CMU_PARENTS.to_vec());
    file.normalisation = norm.unwrap().to_json();
    let loaded = LoadedModel::from_parts(file.clone(), mab).unwrap();
    (loaded, file, vm)
}

/// The variables of `vm`, sorted by name.
pub fn sorted_variables(vm: &candle_nn::VarMap) -> Vec<(String, Tensor)> {
    let mut vars: Vec<(String, Tensor)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// The shape of each variable of `vm`, by name.
pub fn variable_shapes(vm: &candle_nn::VarMap) -> BTreeMap<String, Vec<usize>> {
    sorted_variables(vm)
        .into_iter()
        .map(|(k, v)| (k, v.dims().to_vec()))
        .collect()
}

/// A tensor of `shape` with entries uniform in ±`scale`, drawn from `rng`.
pub fn random(rng: &mut DropoutRng, shape: &[usize], scale: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| (2.0 * rng.next_f32() - 1.0) * scale)
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// The largest absolute entry of `t`.
pub fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// A random batch of 2 windows for `cfg`: a mask that observes each entry with probability
/// `observed`, positions uniform in ±1 where observed and 0 elsewhere, and their shape
/// `(2, window, channels)`.
pub fn random_batch(
    cfg: &Config,
    seed: u64,
    observed: f32,
) -> (Vec<f32>, Vec<f32>, (usize, usize, usize)) {
    let mut rng = DropoutRng::new(seed);
    let n = 2 * cfg.window * cfg.channels();
    let m: Vec<f32> = (0..n)
        .map(|_| (rng.next_f32() < observed) as u8 as f32)
        .collect();
    let x: Vec<f32> = (0..n)
        .map(|i| m[i] * (2.0 * rng.next_f32() - 1.0))
        .collect();
    (x, m, (2, cfg.window, cfg.channels()))
}

/// The gradients of `sum(out * probe)`: a fixed random probe makes every output element count.
pub fn gradients(out: &Tensor, probe: &Tensor) -> GradStore {
    (out * probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap()
}

/// The fast path's output is the reference path's to 1e-5, and not trivially small (on zeros
/// the comparison would pass).
pub fn assert_outputs_agree(fast: &Tensor, reference: &Tensor, case: &str) {
    let diff = max_abs(&(fast - reference).unwrap());
    assert!(diff < 1e-5, "{case}: outputs differ by {diff}");
    let size = max_abs(reference);
    assert!(size > 0.05, "{case}: the reference output is ~0 ({size})");
}

/// The gradient of `var` (named `name`) in the fast path's `fast` and the reference path's
/// `reference`, checked present and of the variable's shape.
pub fn gradient_pair<'a>(
    fast: &'a GradStore,
    reference: &'a GradStore,
    name: &str,
    var: &Tensor,
) -> (&'a Tensor, &'a Tensor) {
    let a = fast
        .get(var)
        .unwrap_or_else(|| panic!("no fast gradient for {name}"));
    let r = reference
        .get(var)
        .unwrap_or_else(|| panic!("no reference gradient for {name}"));
    assert_eq!(a.dims(), var.dims(), "{name}");
    (a, r)
}

/// The environment variable `name` parsed, or `default`.
pub fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}
