//! The candle half of the PyTorch parity harness (bench/parity): one training step of the real
//! training code path on one fixed batch, dumped to a safetensors file for
//! `bench/parity/parity.py` to redo in PyTorch and compare.
//!
//! ```text
//! cargo run --release -p mab-model --example parity_dump -- /tmp/mab-parity.safetensors
//! ```
//!
//! For each configuration (`default`: `Config::default()`, the shipped 3.5M-parameter network;
//! `small`: a narrow one) with dropout 0, seed 1:
//! - the batch: CMU clip 01_01 at 120 fps, the normalisation of that clip with the linear
//!   residual prior, its validation windows 0..4 (`data::validation_windows`, `gather`); the
//!   loss's units and the output scale from `train::calibrate` over the clip's windows;
//! - `Mab::forward` (the fused op), `train::loss` (λ = 0.95), `.backward()`, and one step of
//!   the network's `Adam` (lr 1e-3, ε = `train::ADAM_EPSILON`) over every variable, as
//!   `train.rs` builds it;
//! - also `Mab::forward_reference` (the same network in candle ops, candle's autograd) and its
//!   gradients of the same loss, before the step, to tell the two Rust paths apart.
//!
//! Keys, each prefixed by `<config>/`: `param/<name>` (before the step), `grad/<name>`,
//! `after/<name>` (after the step), `ref_grad/<name>`; `x`, `mask`, `target` `(B, T, C)`,
//! `bones` `(B, points)` (the clip's bone length per point, 0 for the root), `metres`
//! `(B)` (metres per local unit), `scale`, `centre`, `gain` `(C)` (the normalisation and the
//! residual output scale, as f32 like the loss has them), `loss_scales` f64
//! `[position, bone]` (`LossScales`, what `Loss_p` and `Loss_b` are divided by), `parents` `(points)` i64 (−1 for the root), `out` and `ref_out`
//! `(B, T, C)`, `loss` and `ref_loss` `[total, Loss_p, Loss_b, squared error in metres²]`.
//! The header's metadata `parity` holds a JSON object: per configuration its `Config`,
//! λ, lr, ε, betas, whether the prior is residual, and the variable names.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use mab_model::config::Config;
use mab_model::data;
use mab_model::network::{init_varmap, Adam};
use mab_model::preprocess::Prior;
use mab_model::train::{calibrate, loss, BatchTensors, LossSpace, ADAM_EPSILON};

// The suites' shared set-up: the narrow network, a one-clip training set.
#[path = "../tests/common/mod.rs"]
mod common;

const SEED: u64 = 1;
const LAMBDA: f64 = 0.95;
const LR: f64 = 1e-3;
const BATCH: [usize; 4] = [0, 1, 2, 3];

type AnyResult<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn configs() -> Vec<(&'static str, Config)> {
    let default = Config {
        dropout: 0.0,
        ..Config::default()
    };
    let small = Config {
        dropout: 0.0,
        ..common::narrow_config()
    };
    vec![("default", default), ("small", small)]
}

fn main() -> AnyResult<()> {
    let out_path: PathBuf = std::env::args_os()
        .nth(1)
        .map(PathBuf::from)
        .ok_or("usage: parity_dump OUT.safetensors")?;
    let device = Device::Cpu;
    let (clips, layout, mut norm) = common::one_clip_set("01_01", Prior::LinearResidual)?;
    // The loss's units and a fresh model's output scale, measured as train.rs does (there on
    // the first epoch's training windows; here on this clip's validation windows, as
    // tests/train_overfit.rs does).
    let window = Config::default().window;
    let windows = data::validation_windows(&clips, &layout, &norm, window)?;
    let scales = calibrate(&windows, &layout, &mut norm, true);
    let space = LossSpace::new(&layout, &norm, scales, &device)?;
    let c = layout.points() * 3;
    let gain: Vec<f32> = (0..c).map(|k| norm.output_gain(k) as f32).collect();

    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    let mut meta = serde_json::Map::new();
    for (tag, cfg) in configs() {
        let key = |k: &str| format!("{tag}/{k}");
        if cfg.window != window {
            return Err(format!("{tag}: window {} (the batch has {window})", cfg.window).into());
        }
        if windows.len() < BATCH.len() {
            return Err(format!("01_01 gives only {} windows", windows.len()).into());
        }
        let b = windows.gather(&BATCH);
        let bt = BatchTensors::new(&b, &space, &device)?;
        let (n, t, c) = (b.len(), b.window, b.channels);

        // The loss's inputs, independent of LossSpace's private fields.
        tensors.push((key("x"), bt.x.clone()));
        tensors.push((key("mask"), bt.mask.clone()));
        tensors.push((
            key("target"),
            Tensor::from_slice(&b.target, (n, t, c), &device)?,
        ));
        tensors.push((
            key("bones"),
            Tensor::from_slice(&b.bones, (n, b.points), &device)?,
        ));
        tensors.push((
            key("metres"),
            Tensor::from_slice(&b.metres_per_unit, n, &device)?,
        ));
        let f32s = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
        tensors.push((
            key("scale"),
            Tensor::from_vec(f32s(&norm.scale), c, &device)?,
        ));
        tensors.push((
            key("centre"),
            Tensor::from_vec(f32s(&norm.centre), c, &device)?,
        ));
        tensors.push((key("gain"), Tensor::from_vec(gain.clone(), c, &device)?));
        tensors.push((
            key("loss_scales"),
            Tensor::new(&[space.scales.position, space.scales.bone], &device)?,
        ));
        let parents: Vec<i64> = layout
            .parents
            .iter()
            .map(|p| p.map_or(-1, |p| p as i64))
            .collect();
        tensors.push((key("parents"), Tensor::new(parents, &device)?));

        let (vm, mab) = init_varmap(&cfg, SEED)?;
        // The variables in name order, as train.rs's `adam_over` takes them.
        let (names, vars) = {
            let data = vm.data().lock().map_err(|_| "variable map lock poisoned")?;
            let mut names: Vec<String> = data.keys().cloned().collect();
            names.sort();
            let vars: Vec<_> = names.iter().map(|n| data[n].clone()).collect();
            (names, vars)
        };
        for (name, var) in names.iter().zip(&vars) {
            // A copy: the step overwrites the variable's storage.
            tensors.push((key(&format!("param/{name}")), var.as_tensor().copy()?));
        }

        // The loss of an output, and its gradient of each variable stored as `<grads>/<name>`.
        let backward = |out: &Tensor, grads: &str, tensors: &mut Vec<(String, Tensor)>| {
            let (total, lp, lb, sq) = loss(out, &bt, &space, LAMBDA)?;
            let store = total.backward()?;
            for (name, var) in names.iter().zip(&vars) {
                let g = store
                    .get(var.as_tensor())
                    .ok_or_else(|| format!("{tag}: no {grads} for {name}"))?;
                tensors.push((key(&format!("{grads}/{name}")), g.copy()?));
            }
            AnyResult::Ok((scalars(&[&total, &lp, &lb, &sq])?, store))
        };

        // The reference path first (before the step), for triage.
        let ref_out = mab.forward_reference(&bt.x, &bt.mask, None)?;
        let (ref_loss, ref_grads) = backward(&ref_out, "ref_grad", &mut tensors)?;
        tensors.push((key("ref_out"), ref_out.detach()));
        tensors.push((key("ref_loss"), ref_loss));
        drop(ref_grads);

        // The training path: train.rs's step.
        let mut adam = Adam::new(vars.clone(), LR);
        adam.eps = ADAM_EPSILON;
        let out = mab.forward(&bt.x, &bt.mask, None)?;
        let (losses, grads) = backward(&out, "grad", &mut tensors)?;
        adam.step(&grads)?;
        for (name, var) in names.iter().zip(&vars) {
            tensors.push((key(&format!("after/{name}")), var.as_tensor().copy()?));
        }
        tensors.push((key("out"), out.detach()));
        eprintln!(
            "{tag}: {} parameters in {} tensors; loss {:?} (total, Loss_p, Loss_b, sq m²)",
            vars.iter().map(|v| v.elem_count()).sum::<usize>(),
            vars.len(),
            losses.to_vec1::<f32>()?
        );
        tensors.push((key("loss"), losses));

        meta.insert(
            tag.to_string(),
            serde_json::json!({
                "config": cfg,
                "seed": SEED,
                "lambda": LAMBDA,
                "lr": LR,
                "eps": ADAM_EPSILON,
                "beta1": adam.beta1,
                "beta2": adam.beta2,
                "residual": norm.prior.residual(),
                "prior": format!("{:?}", norm.prior),
                "clip": "01_01",
                "windows": BATCH,
                "names": names,
            }),
        );
    }
    let info = HashMap::from([(
        "parity".to_string(),
        serde_json::Value::Object(meta).to_string(),
    )]);
    safetensors::serialize_to_file(
        tensors.iter().map(|(k, t)| (k.as_str(), t)),
        Some(info),
        &out_path,
    )?;
    eprintln!("wrote {} tensors to {}", tensors.len(), out_path.display());
    Ok(())
}

/// Scalar tensors as one f32 vector.
fn scalars(ts: &[&Tensor]) -> AnyResult<Tensor> {
    let v = ts
        .iter()
        .map(|t| t.to_dtype(DType::F32)?.to_scalar::<f32>())
        .collect::<candle_core::Result<Vec<f32>>>()?;
    Ok(Tensor::new(v, &Device::Cpu)?)
}
