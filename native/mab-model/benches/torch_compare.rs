//! The candle half of bench/speed (which runs the PyTorch half, bench/speed/mab_torch.py, on the
//! same shapes and prints the ratios). Prints `RESULT <key> <value>` lines for that script:
//!
//! - `matmul_gflops`: a 2048³ f32 product, best of 5 (the ceiling of this run).
//! - `fill_ms`: a 1,000-frame clip cut as src/infer.rs cuts it (window 64, hop 48, windows
//!   batched up to 64 per call, so 21 windows in one call), network forward, then the
//!   raised-cosine cross-fade of the overlaps back into 1,000 frames. The clip's
//!   preprocessing (height, facing frames, normalisation) is left out on both sides: it is not
//!   the network.
//! - `fill_nooverlap_ms`: the same with hop 64 (16 windows, one call), the shape
//!   CANDLE_NOTES.md quotes a PyTorch figure for.
//! - `train_ms`: one step at batch 96 × 64: forward with dropout, plain MSE, backward, Adam.
//! - `train_gflops`: the step's matmul FLOP (3 × forward) over its median time.
//! - `<key>_cpu`: CPU milliseconds (all threads) per call, the mean over the timed calls.
//!
//! Medians over repetitions; `cargo bench -p mab-model --bench torch_compare -- [reps]`, with
//! RAYON_NUM_THREADS set to the thread count the PyTorch side uses. `-- profile [reps]` prints
//! per-op tables of the fill and the training step instead (bench/speed/profile.sh).

use std::time::Instant;

use candle_core::Tensor;
use mab_model::config::Config;
use mab_model::infer::{fade, window_starts};
use mab_model::network::{init_varmap, Adam, DropoutRng, Mab};

mod common;
use common::{
    batch, cpu_nanos, cpu_seconds, forward_flop, matmul_ceiling, median, mse, observed, tensor,
    uniform,
};

const FRAMES: usize = 1000;
const MAX_BATCH: usize = 64;

/// The fills' clip: `FRAMES` frames of uniform values, 70% observed (zero where missing).
fn clip(rng: &mut DropoutRng, c: usize) -> (Vec<f32>, Vec<f32>) {
    let m = observed(rng, FRAMES * c);
    let x = uniform(rng, FRAMES * c)
        .iter()
        .zip(&m)
        .map(|(v, o)| v * o)
        .collect();
    (x, m)
}

/// One training step: forward with dropout, plain MSE against `target`, backward, Adam.
fn train_step(mab: &Mab, opt: &mut Adam, drop: &mut DropoutRng, [x, mask, target]: [&Tensor; 3]) {
    let y = mab.forward(x, mask, Some(drop)).unwrap();
    let loss = mse(&y, target);
    let grads = loss.backward().unwrap();
    opt.step(&grads).unwrap();
}

/// Seconds per call of `calls` calls of `f` with the per-op profile collecting.
fn profiled(calls: usize, mut f: impl FnMut()) -> f64 {
    mab_model::profile::enable(true);
    let t0 = Instant::now();
    for _ in 0..calls {
        f();
    }
    let per = t0.elapsed().as_secs_f64() / calls as f64;
    mab_model::profile::enable(false);
    per
}

/// Cuts the clip into windows, runs them through the network in batches and blends them
/// back: the part of `infer::fill_with` that is the network's.
fn fill(net: &Mab, x: &[f32], m: &[f32], c: usize, window: usize, hop: usize) -> Vec<f32> {
    let starts = window_starts(FRAMES, window, hop);
    let weights: Vec<f32> = (0..window)
        .map(|k| fade(k, window, window - hop) as f32)
        .collect();
    let mut out = vec![0f32; FRAMES * c];
    let mut total = vec![0f32; FRAMES];
    for batch in starts.chunks(MAX_BATCH) {
        let n = batch.len();
        let mut bx = Vec::with_capacity(n * window * c);
        let mut bm = Vec::with_capacity(n * window * c);
        for &s in batch {
            bx.extend_from_slice(&x[s * c..(s + window) * c]);
            bm.extend_from_slice(&m[s * c..(s + window) * c]);
        }
        let xt = tensor(bx, &[n, window, c]);
        let mt = tensor(bm, &[n, window, c]);
        // As the fill does: the frames the windows share go through the per-frame layers once.
        let frames: Vec<usize> = batch.iter().flat_map(|&s| s..s + window).collect();
        let y = if hop == window {
            net.forward(&xt, &mt, None)
        } else {
            net.forward_frames(&xt, &mt, &frames)
        };
        let y = y.unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (b, &s) in batch.iter().enumerate() {
            for (k, &w) in weights.iter().enumerate() {
                total[s + k] += w;
                let src = &y[(b * window + k) * c..(b * window + k + 1) * c];
                for (o, v) in out[(s + k) * c..(s + k + 1) * c].iter_mut().zip(src) {
                    *o += w * v;
                }
            }
        }
    }
    for (f, t) in total.iter().enumerate() {
        for o in &mut out[f * c..(f + 1) * c] {
            *o /= t;
        }
    }
    out
}

fn main() {
    mab_alloc::tune();
    // `cargo bench` passes `--bench`; the first number among the arguments is the repetitions.
    let reps = std::env::args()
        .skip(1)
        .find_map(|a| a.parse::<usize>().ok())
        .unwrap_or(10)
        .max(1);
    // `fill` among the arguments: the two fills only (for profiling the inference path).
    let fill_only = std::env::args().any(|a| a == "fill");
    // `profile`: per-op tables of the fill and the training step instead (bench/speed/profile.sh).
    if std::env::args().any(|a| a == "profile") {
        return profile(reps);
    }
    let cfg = Config::default();
    let c = cfg.channels();
    let w = cfg.window;
    let (vm, mab) = init_varmap(&cfg, 7).unwrap();
    let mut rng = DropoutRng::new(1);
    let threads = rayon::current_num_threads();
    println!("RESULT threads {threads}");
    if !fill_only {
        let ceiling = matmul_ceiling();
        println!("RESULT matmul_gflops {ceiling:.1}");
    }

    let (x, m) = clip(&mut rng, c);
    let net = mab.detached();
    for (key, hop) in [("fill_ms", w * 3 / 4), ("fill_nooverlap_ms", w)] {
        let mut times = Vec::new();
        let mut cpu = 0.0;
        let mut cpu_min = f64::MAX;
        for i in 0..reps + 2 {
            let c0 = cpu_seconds();
            let n0 = cpu_nanos();
            let t0 = Instant::now();
            let y = fill(&net, &x, &m, c, w, hop);
            std::hint::black_box(&y);
            if i >= 2 {
                times.push(t0.elapsed().as_secs_f64());
                cpu += cpu_seconds() - c0;
                cpu_min = cpu_min.min((cpu_nanos() - n0) as f64 * 1e-9);
            }
        }
        println!("RESULT {key} {:.3}", 1e3 * median(times));
        println!("RESULT {key}_cpu {:.3}", 1e3 * cpu / reps as f64);
        println!("RESULT {key}_cpu_min {:.3}", 1e3 * cpu_min);
    }
    if fill_only {
        return;
    }

    let (xin, mask, target) = batch(&mut rng, &[96, w, c]);
    let mut opt = Adam::new(vm.all_vars(), 1e-3);
    let mut drop = DropoutRng::new(3);
    let steps = (reps / 2).max(3);
    let mut times = Vec::new();
    let mut cpu = 0.0;
    for i in 0..steps + 1 {
        let c0 = cpu_seconds();
        let t0 = Instant::now();
        train_step(&mab, &mut opt, &mut drop, [&xin, &mask, &target]);
        if i >= 1 {
            times.push(t0.elapsed().as_secs_f64());
            cpu += cpu_seconds() - c0;
        }
    }
    let step = median(times);
    println!("RESULT train_ms {:.1}", 1e3 * step);
    println!("RESULT train_ms_cpu {:.1}", 1e3 * cpu / steps as f64);
    let flop = 3.0 * forward_flop(&cfg) * (96 * w) as f64;
    println!("RESULT train_gflops {:.1}", flop / step / 1e9);
}

/// Per-op wall time of the 21-window fill and of the training step (`mab_model::profile`),
/// `reps` calls each after two warm-up calls, as markdown tables: milliseconds per call, share
/// of the call, and for the sections with products their GFLOP/s against this run's matmul
/// ceiling.
fn profile(reps: usize) {
    let cfg = Config::default();
    let (c, w) = (cfg.channels(), cfg.window);
    let (vm, mab) = init_varmap(&cfg, 7).unwrap();
    let mut rng = DropoutRng::new(1);
    let ceiling = matmul_ceiling();
    println!(
        "{} threads; matmul ceiling {ceiling:.1} GFLOP/s (2048³ f32, best of 5)",
        rayon::current_num_threads()
    );
    let table = |what: &str, calls: usize, total: f64| {
        let entries = mab_model::profile::take();
        let timed: f64 = entries.iter().map(|e| e.seconds).sum();
        println!(
            "\n{what}: {:.1} ms per call, {:.0}% of it in the sections below",
            1e3 * total,
            100.0 * timed / calls as f64 / total
        );
        println!("| section | ms per call | share | GFLOP/s | of the ceiling |");
        println!("| --- | ---: | ---: | ---: | ---: |");
        for e in entries {
            let ms = 1e3 * e.seconds / calls as f64;
            let rate = if e.flop > 0.0 {
                let g = e.flop / e.seconds / 1e9;
                (format!("{g:.1}"), format!("{:.0}%", 100.0 * g / ceiling))
            } else {
                ("".into(), "".into())
            };
            println!(
                "| {} | {ms:.2} | {:.0}% | {} | {} |",
                e.name,
                100.0 * e.seconds / calls as f64 / total,
                rate.0,
                rate.1
            );
        }
    };
    let (x, m) = clip(&mut rng, c);
    let net = mab.detached();
    for _ in 0..2 {
        std::hint::black_box(fill(&net, &x, &m, c, w, w * 3 / 4));
    }
    let per = profiled(reps, || {
        std::hint::black_box(fill(&net, &x, &m, c, w, w * 3 / 4));
    });
    if rayon::current_num_threads() > 1 {
        println!(
            "\n(the fill runs its groups of windows on the threads side by side: its sections \
             are thread-ms, summed over the threads, and may add up to more than the call)"
        );
    }
    table(
        "fill of 1,000 frames, window 64 hop 48 (21 windows)",
        reps,
        per,
    );

    let (xin, mask, target) = batch(&mut rng, &[96, w, c]);
    let mut opt = Adam::new(vm.all_vars(), 1e-3);
    let mut drop = DropoutRng::new(3);
    let batch = [&xin, &mask, &target];
    train_step(&mab, &mut opt, &mut drop, batch);
    let steps = (reps / 2).max(3);
    let per = profiled(steps, || train_step(&mab, &mut opt, &mut drop, batch));
    table(
        "training step, batch 96 × 64 (forward with dropout, MSE, backward, Adam)",
        steps,
        per,
    );
}
