//! Deterministic-weights golden test: a small network with weights and input from closed
//! formulas, its output compared with numbers from an independent float64 NumPy implementation
//! (tests/golden/make_golden.py → net_forward.json, rounded to 1e-7). Tolerance 2e-5 absolute:
//! float32 against float64 on values of order 1.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use mab_model::config::Config;
use mab_model::network::{zeroed_varmap, Mab};

mod common;

struct Golden {
    cfg: Config,
    batch: usize,
    frames: usize,
    tensors: Vec<(String, Vec<usize>)>,
    output: Vec<f32>,
}

fn golden() -> Golden {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/net_forward.json");
    let text = std::fs::read_to_string(path).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    Golden {
        cfg: serde_json::from_value(v["config"].clone()).unwrap(),
        batch: v["batch"].as_u64().unwrap() as usize,
        frames: v["frames"].as_u64().unwrap() as usize,
        tensors: serde_json::from_value(v["tensors"].clone()).unwrap(),
        output: serde_json::from_value(v["output"].clone()).unwrap(),
    }
}

/// The weight formula of make_golden.py: tensor `k` in name order, element `j`.
fn weights(g: &Golden) -> HashMap<String, Tensor> {
    g.tensors
        .iter()
        .enumerate()
        .map(|(k, (name, shape))| {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|j| (0.4 * (0.37 * j as f64 + 0.91 * k as f64 + 0.2).sin()) as f32)
                .collect();
            (
                name.clone(),
                Tensor::from_vec(v, shape.as_slice(), &Device::Cpu).unwrap(),
            )
        })
        .collect()
}

fn input(g: &Golden) -> (Tensor, Tensor) {
    let c = g.cfg.channels();
    let (mut x, mut m) = (Vec::new(), Vec::new());
    for b in 0..g.batch {
        for t in 0..g.frames {
            for ch in 0..c {
                let obs = (b * 7 + t * 3 + ch) % 4 != 0;
                let v = 0.8 * (0.3 * t as f64 + 0.7 * ch as f64 + 1.1 * b as f64).sin();
                m.push(if obs { 1f32 } else { 0.0 });
                x.push(if obs { v as f32 } else { 0.0 });
            }
        }
    }
    let shape = (g.batch, g.frames, c);
    (
        Tensor::from_vec(x, shape, &Device::Cpu).unwrap(),
        Tensor::from_vec(m, shape, &Device::Cpu).unwrap(),
    )
}

fn network(g: &Golden) -> Mab {
    let vb = VarBuilder::from_tensors(weights(g), DType::F32, &Device::Cpu);
    Mab::new(&g.cfg, vb).unwrap()
}

fn compare(name: &str, y: &Tensor, g: &Golden) {
    let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(y.len(), g.output.len());
    let mut worst = 0f32;
    for (i, (a, b)) in y.iter().zip(&g.output).enumerate() {
        let d = (a - b).abs();
        assert!(d < 2e-5, "{name}: entry {i}: {a} vs golden {b}");
        worst = worst.max(d);
    }
    eprintln!("{name}: worst difference {worst:e}");
}

#[test]
fn weight_names_follow_the_module_tree() {
    let g = golden();
    let (vm, _) = zeroed_varmap(&g.cfg, &Device::Cpu).unwrap();
    let ours: Vec<(String, Vec<usize>)> = common::variable_shapes(&vm).into_iter().collect();
    assert_eq!(ours, g.tensors);
}

#[test]
fn forward_matches_independent_numbers() {
    let g = golden();
    let net = network(&g);
    let (x, m) = input(&g);
    compare("forward", &net.forward(&x, &m, None).unwrap(), &g);
    compare(
        "forward_reference",
        &net.forward_reference(&x, &m, None).unwrap(),
        &g,
    );
    compare(
        "forward (detached)",
        &net.detached().forward(&x, &m, None).unwrap(),
        &g,
    );
    compare("forward_checked", &net.forward_checked(&x, &m).unwrap(), &g);
    // The golden numbers are not a copy of the input: missing entries were filled.
    let xs = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let ms = m.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let filled = (0..xs.len())
        .filter(|&i| ms[i] == 0.0 && g.output[i].abs() > 1e-3)
        .count();
    assert!(
        filled > 5,
        "only {filled} missing entries got a non-zero fill"
    );
}

#[test]
fn observed_entries_are_copied_exactly() {
    let g = golden();
    let net = network(&g);
    let (x, m) = input(&g);
    let y = net.forward(&x, &m, None).unwrap();
    let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let xs = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let ms = m.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for i in 0..y.len() {
        if ms[i] == 1.0 {
            assert_eq!(y[i].to_bits(), xs[i].to_bits(), "entry {i}");
        }
    }
}
