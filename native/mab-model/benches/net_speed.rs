//! Speed of the shipped configuration on this machine: inference over 16 windows × 64 frames
//! and one training step (forward, MSE loss, backward, Adam update) at batch 96 × 64.
//! `cargo bench -p mab-model --bench net_speed` (set RAYON_NUM_THREADS to pin the thread count).
//! `-- shapes [ROWS]` instead times each matmul shape of one forward pass (CPU time per call).
//! Times are the median of several runs; on a shared machine they are noisy.

use std::time::Instant;

use mab_model::config::Config;
use mab_model::network::{init_varmap, Adam, DropoutRng};

mod common;
use common::{batch, cpu_nanos, cpu_seconds, forward_flop, matmul_ceiling, median, mse, random};

/// CPU-time GFLOP/s of the matmul shapes one forward pass over `n` rows runs, each with the
/// weight as a transposed view (what the network does) and pre-transposed.
fn shapes(n: usize, reps: usize) {
    let mut rng = DropoutRng::new(5);
    let windows = n / 64;
    let cases: Vec<(&str, usize, usize, usize, usize)> = vec![
        ("enc0", 1, n, 186, 256),
        ("enc1", 1, n, 256, 512),
        ("enc2/out/dec0", 1, n, 512, 512),
        ("qkv", 1, n, 512, 1536),
        ("w_ih (one dir)", 1, n, 512, 1024),
        ("w_ih (both)", 1, n, 512, 2048),
        ("dec1", 1, n, 512, 256),
        ("dec2", 1, n, 256, 93),
        ("scores", windows * 4, 64, 128, 64),
        ("mix", windows * 4, 64, 64, 128),
        ("recurrent step", 2, windows, 256, 1024),
        ("recurrent, transposed", 2, 1024, 256, windows),
    ];
    for (name, b, m, k, nn) in cases {
        let a = random(&mut rng, &[b, m, k]);
        let w = random(&mut rng, &[b, nn, k]);
        let wt = w.transpose(1, 2).unwrap().contiguous().unwrap();
        let wv = w.transpose(1, 2).unwrap();
        let flop = 2.0 * (b * m * k * nn) as f64;
        for (label, rhs) in [("w.t()", &wv), ("(k,n)", &wt)] {
            let _ = a.matmul(rhs).unwrap();
            let c0 = cpu_nanos();
            let t0 = Instant::now();
            for _ in 0..reps {
                std::hint::black_box(a.matmul(rhs).unwrap());
            }
            let cpu = (cpu_nanos() - c0) as f64 * 1e-9 / reps as f64;
            let wall = t0.elapsed().as_secs_f64() / reps as f64;
            println!(
                "{name:16} {b:3}x({m:5}x{k:4} @ {k:4}x{nn:5}) {label:6}: {:7.3} CPU-ms {:6.1} GFLOP/CPU-s  wall {:7.3} ms",
                1e3 * cpu,
                flop / cpu / 1e9,
                1e3 * wall
            );
        }
    }
}

fn main() {
    mab_alloc::tune();
    if std::env::args().any(|a| a == "shapes") {
        let n = std::env::args()
            .filter_map(|a| a.parse::<usize>().ok())
            .next()
            .unwrap_or(1344);
        shapes(n, 40);
        return;
    }
    let cfg = Config::default();
    let c = cfg.channels();
    let (vm, mab) = init_varmap(&cfg, 7).unwrap();
    let mut rng = DropoutRng::new(1);
    let only = std::env::args().nth(1).unwrap_or_default();
    let ceiling = matmul_ceiling();
    println!("matmul ceiling (2048^3, best of 5): {ceiling:.0} GFLOP/s");

    if only.is_empty() || only == "infer" || only == "infer-ab" {
        let (x, m, _) = batch(&mut rng, &[16, 64, c]);
        let net = mab.detached();
        let (mut fused, mut reference) = (Vec::new(), Vec::new());
        let mut cpu = 0.0;
        for i in 0..12 {
            let c0 = cpu_seconds();
            let t0 = Instant::now();
            let y = net.forward(&x, &m, None).unwrap();
            let _ = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            if i >= 2 {
                fused.push(t0.elapsed().as_secs_f64());
                cpu += cpu_seconds() - c0;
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
        let t = median(fused);
        let flop = forward_flop(&cfg) * 1024.0;
        println!(
            "inference 16 x 64 frames: median {:.1} ms; {:.0} CPU-ms per call; {:.0} GFLOP/s = \
             {:.0}% of the ceiling",
            1e3 * t,
            1e3 * cpu / 10.0,
            flop / t / 1e9,
            100.0 * flop / t / 1e9 / ceiling
        );
        if !reference.is_empty() {
            println!(
                "inference 16 x 64 frames, candle-ops reference: median {:.1} ms",
                1e3 * median(reference)
            );
        }
    }

    if only == "train-ab" {
        // Fused op against the candle-ops reference (custom BiLSTM op + candle autograd),
        // alternating so both see the same load.
        let (x, m, target) = batch(&mut rng, &[96, 64, c]);
        let mut drop = DropoutRng::new(3);
        let (mut fused, mut reference) = (Vec::new(), Vec::new());
        let (mut cf, mut cr) = (0.0, 0.0);
        for i in 0..5 {
            for which in 0..2 {
                let c0 = cpu_seconds();
                let t0 = Instant::now();
                let y = if which == 0 {
                    mab.forward(&x, &m, Some(&mut drop)).unwrap()
                } else {
                    mab.forward_reference(&x, &m, Some(&mut drop)).unwrap()
                };
                let loss = mse(&y, &target);
                let _ = loss.backward().unwrap();
                if i >= 1 {
                    let (t, c) = (t0.elapsed().as_secs_f64(), cpu_seconds() - c0);
                    if which == 0 {
                        fused.push(t);
                        cf += c;
                    } else {
                        reference.push(t);
                        cr += c;
                    }
                }
            }
        }
        let n = fused.len() as f64;
        println!(
            "forward+backward 96 x 64: fused {:.0} ms ({:.2} CPU-s), candle-ops reference {:.0} ms \
             ({:.2} CPU-s)",
            1e3 * median(fused),
            cf / n,
            1e3 * median(reference),
            cr / n
        );
    }

    if only.is_empty() || only == "train" {
        let (x, m, target) = batch(&mut rng, &[96, 64, c]);
        let mut opt = Adam::new(vm.all_vars(), 1e-3);
        let mut drop = DropoutRng::new(3);
        let mut times = Vec::new();
        let mut parts = (0.0, 0.0, 0.0);
        let mut cpu = 0.0;
        for i in 0..6 {
            let c0 = cpu_seconds();
            let t0 = Instant::now();
            let y = mab.forward(&x, &m, Some(&mut drop)).unwrap();
            let loss = mse(&y, &target);
            let _ = loss.to_scalar::<f32>().unwrap();
            let t1 = Instant::now();
            let grads = loss.backward().unwrap();
            let t2 = Instant::now();
            opt.step(&grads).unwrap();
            let t3 = Instant::now();
            if i >= 1 {
                cpu += cpu_seconds() - c0;
                times.push((t3 - t0).as_secs_f64());
                parts.0 += (t1 - t0).as_secs_f64();
                parts.1 += (t2 - t1).as_secs_f64();
                parts.2 += (t3 - t2).as_secs_f64();
            }
        }
        let n = times.len() as f64;
        let step = median(times);
        // About 130 GFLOP per step for the shipped configuration (3 × the forward's 7 MFLOP
        // per frame × 6144 frames, plus the recurrent weight gradient).
        let flop = 3.0 * forward_flop(&cfg) * 6144.0;
        println!(
            "training step 96 x 64: median {:.0} ms (mean forward {:.0}, backward {:.0}, adam {:.0}); \
             {:.2} CPU-s per step; {:.0} GFLOP/s = {:.0}% of the ceiling",
            1e3 * step,
            1e3 * parts.0 / n,
            1e3 * parts.1 / n,
            1e3 * parts.2 / n,
            cpu / n,
            flop / step / 1e9,
            100.0 * flop / step / 1e9 / ceiling
        );
    }
}
