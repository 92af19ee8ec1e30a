//! Speed of the shipped configuration on this machine: inference over 16 windows × 64 frames
//! and one training step (forward, MSE loss, backward, Adam update) at batch 96 × 64.
//! `cargo bench -p mab-model --bench net_speed` (set RAYON_NUM_THREADS to pin the thread count).
//! Times are the median of several runs; on a shared machine they are noisy.

use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use mab_model::config::Config;
use mab_model::network::{init_varmap, DropoutRng};

fn random(rng: &mut DropoutRng, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| 2.0 * rng.next_f32() - 1.0).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn mask(rng: &mut DropoutRng, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| if rng.next_f32() < 0.7 { 1.0 } else { 0.0 })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    let cfg = Config::default();
    let c = cfg.channels();
    let (vm, mab) = init_varmap(&cfg, 7).unwrap();
    let mut rng = DropoutRng::new(1);
    let only = std::env::args().nth(1).unwrap_or_default();

    if only.is_empty() || only == "infer" || only == "infer-ab" {
        let shape = [16, 64, c];
        let m = mask(&mut rng, &shape);
        let x = (random(&mut rng, &shape) * &m).unwrap();
        let net = mab.detached();
        let (mut fused, mut reference) = (Vec::new(), Vec::new());
        for i in 0..12 {
            let t0 = Instant::now();
            let y = net.forward(&x, &m, None).unwrap();
            let _ = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            if i >= 2 {
                fused.push(t0.elapsed().as_secs_f64());
            }
            if only == "infer-ab" {
                let t0 = Instant::now();
                let y = net.forward_reference(&x, &m, None).unwrap();
                let _ = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                if i >= 2 {
                    reference.push(t0.elapsed().as_secs_f64());
                }
            }
        }
        println!(
            "inference 16 x 64 frames: median {:.1} ms",
            1e3 * median(fused)
        );
        if !reference.is_empty() {
            println!(
                "inference 16 x 64 frames, candle-ops reference: median {:.1} ms",
                1e3 * median(reference)
            );
        }
    }

    if only.is_empty() || only == "train" {
        let shape = [96, 64, c];
        let m = mask(&mut rng, &shape);
        let target = random(&mut rng, &shape);
        let x = (&target * &m).unwrap();
        let mut opt = AdamW::new(
            vm.all_vars(),
            ParamsAdamW {
                lr: 1e-3,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let mut drop = DropoutRng::new(3);
        let mut times = Vec::new();
        let mut parts = (0.0, 0.0, 0.0);
        for i in 0..6 {
            let t0 = Instant::now();
            let y = mab.forward(&x, &m, Some(&mut drop)).unwrap();
            let loss = (&y - &target).unwrap().sqr().unwrap().mean_all().unwrap();
            let _ = loss.to_scalar::<f32>().unwrap();
            let t1 = Instant::now();
            let grads = loss.backward().unwrap();
            let t2 = Instant::now();
            opt.step(&grads).unwrap();
            let t3 = Instant::now();
            if i >= 1 {
                times.push((t3 - t0).as_secs_f64());
                parts.0 += (t1 - t0).as_secs_f64();
                parts.1 += (t2 - t1).as_secs_f64();
                parts.2 += (t3 - t2).as_secs_f64();
            }
        }
        let n = times.len() as f64;
        println!(
            "training step 96 x 64: median {:.0} ms (mean forward {:.0}, backward {:.0}, adam {:.0})",
            1e3 * median(times),
            1e3 * parts.0 / n,
            1e3 * parts.1 / n,
            1e3 * parts.2 / n
        );
    }
}
