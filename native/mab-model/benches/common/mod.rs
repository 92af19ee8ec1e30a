//! What the benches share: random inputs, the matmul ceiling, the forward pass's FLOP count
//! and the CPU-time readers.
#![allow(dead_code)]

/// The benches run on the allocator the `mab` binary and libmab ship with (mimalloc; glibc's
/// malloc returns and refaults the network's large buffers on every call).
/// Each bench's `main` calls [`mab_alloc::tune`] first, as the binary and libmab do.
#[global_allocator]
static ALLOCATOR: mab_alloc::MiMalloc = mab_alloc::MiMalloc;

use std::time::Instant;

use candle_core::{Device, Tensor};
use mab_model::config::Config;
use mab_model::network::DropoutRng;

mod cpu_time;
pub use cpu_time::{cpu_nanos, cpu_seconds, median};

/// `n` values uniform in [-1, 1).
pub fn uniform(rng: &mut DropoutRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| 2.0 * rng.next_f32() - 1.0).collect()
}

/// `n` mask values, 1 (observed) with probability 0.7, else 0.
pub fn observed(rng: &mut DropoutRng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| if rng.next_f32() < 0.7 { 1.0 } else { 0.0 })
        .collect()
}

/// A CPU tensor of `shape` holding `v`.
pub fn tensor(v: Vec<f32>, shape: &[usize]) -> Tensor {
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// A tensor of `shape` with values uniform in [-1, 1).
pub fn random(rng: &mut DropoutRng, shape: &[usize]) -> Tensor {
    tensor(uniform(rng, shape.iter().product()), shape)
}

/// A mask tensor of `shape`, 70% observed.
pub fn mask(rng: &mut DropoutRng, shape: &[usize]) -> Tensor {
    tensor(observed(rng, shape.iter().product()), shape)
}

/// A batch of `shape` (windows, frames, channels): input, mask (70% observed) and target,
/// the input being the target where observed and 0 elsewhere.
pub fn batch(rng: &mut DropoutRng, shape: &[usize]) -> (Tensor, Tensor, Tensor) {
    let m = mask(rng, shape);
    let target = random(rng, shape);
    ((&target * &m).unwrap(), m, target)
}

/// The plain MSE of `y` against `target`.
pub fn mse(y: &Tensor, target: &Tensor) -> Tensor {
    (y - target).unwrap().sqr().unwrap().mean_all().unwrap()
}

/// GFLOP/s of a 2048³ f32 product, best of 5: the ceiling of this run to hold the network
/// against.
pub fn matmul_ceiling() -> f64 {
    let mut rng = DropoutRng::new(9);
    let n = 2048;
    let a = random(&mut rng, &[n, n]);
    let b = random(&mut rng, &[n, n]);
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t0 = Instant::now();
        let c = a.matmul(&b).unwrap();
        let _ = c.sum_all().unwrap().to_scalar::<f32>().unwrap();
        best = best.min(t0.elapsed().as_secs_f64());
    }
    2.0 * (n * n * n) as f64 / best / 1e9
}

/// Matmul FLOP (multiply-adds × 2) per frame of the forward pass, the count the PyTorch side
/// of bench/speed uses too.
pub fn forward_flop(cfg: &Config) -> f64 {
    let mut macs = 0usize;
    let mut w = cfg.input_dim();
    for &h in &cfg.encoder_hidden {
        macs += w * h;
        w = h;
    }
    let d = cfg.model_dim();
    macs += 4 * d * d + 2 * cfg.window * d;
    let h = cfg.lstm_hidden;
    macs += 2 * (4 * h * d + 4 * h * h);
    w = 2 * h;
    for &o in cfg.decoder_hidden.iter().chain([cfg.output_dim()].iter()) {
        macs += w * o;
        w = o;
    }
    2.0 * macs as f64
}
