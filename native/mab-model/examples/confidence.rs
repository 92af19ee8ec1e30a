//! What the confidence costs and whether it can be trusted, on the validation clips under
//! `mab bench`'s own A/B masks.
//!
//! ```text
//! cargo run --release -p mab-model --example confidence -- MODEL [DATA_DIR] [PASSES]
//! ```
//!
//! 1. **Cost**: a 1,000-frame validation take (protocol A 30% and B 80), `fill_with` against
//!    `fill_with_spread` with PASSES (default 8) dropout passes, end to end (preparation,
//!    network, projection), median of 5 calls each, and the ratio.
//! 2. **Reliability**: every filled entry of every validation clip in the six A/B settings,
//!    binned by its spread (deciles); per bin the RMS spread, the measured RMS error of the
//!    fill and their ratio, and the share of entries whose error is within 2 cm. Then the
//!    least-squares gain `k` in `error ≈ k · spread` over the bins, and the scale
//!    `S = 0.02 m / k` that makes `exp(−spread / S)` read as `exp(−expected error / 2 cm)`.

#[path = "common/mod.rs"]
mod common;

use std::time::Instant;

use mab_model::infer::{self, InferOptions, LoadedModel};
use mab_motion::masks::Setting;

/// The seed the ABI's confidence uses (mab-ffi's `CONFIDENCE_SEED`).
const SEED: u64 = 0x6d61_6263_6f6e_6669;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

fn main() {
    let model = LoadedModel::load(std::env::args().nth(1).expect("MODEL")).expect("model");
    let clips = common::validation_clips(2);
    let passes: usize = std::env::args()
        .nth(3)
        .map(|s| s.parse().expect("PASSES"))
        .unwrap_or(8);
    let opts = InferOptions::default();

    println!("# cost (load average {} at the start)", load());
    let (name, long) = clips
        .iter()
        .max_by_key(|(_, p)| p.frames)
        .expect("a validation clip");
    let take = long.slice_frames(0, long.frames.min(1000));
    for setting in [Setting::Random { rate: 0.3 }, Setting::LongGap { gap: 80 }] {
        let mask = setting.mask(name, take.frames, take.points).expect("mask");
        let time = |f: &dyn Fn()| -> f64 {
            let t: Vec<f64> = (0..5)
                .map(|_| {
                    let t0 = Instant::now();
                    f();
                    t0.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            median(t)
        };
        let plain = time(&|| {
            infer::fill_with(&model, &take, &mask, 120.0, &opts).expect("fill");
        });
        let spread = time(&|| {
            infer::fill_with_spread(&model, &take, &mask, 120.0, &opts, passes, SEED)
                .expect("spread");
        });
        println!(
            "{name} frames 0..{} {} {}: fill {plain:.1} ms, with confidence ({passes} passes) \
             {spread:.1} ms, ratio {:.2}",
            take.frames,
            setting.protocol().name(),
            setting.name(),
            spread / plain
        );
    }
    println!("load average at the end of the timings: {}", load());

    // (spread m, error m) of every filled entry.
    let mut pairs: Vec<(f64, f64)> = Vec::new();
    for setting in common::AB_SETTINGS {
        for (name, pos) in &clips {
            let mask = setting.mask(name, pos.frames, pos.points).expect("mask");
            let (filled, spread) =
                infer::fill_with_spread(&model, pos, &mask, 120.0, &opts, passes, SEED)
                    .expect("spread");
            for f in 0..pos.frames {
                for j in 0..pos.points {
                    if mask.observed(f, j) {
                        continue;
                    }
                    let err = filled.get(f, j).distance(pos.get(f, j));
                    pairs.push((spread[f * pos.points + j], err));
                }
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    println!(
        "\n# reliability: {} filled entries, 16 validation clips, A 10/30/50% and B 40/80/120",
        pairs.len()
    );
    println!("| spread bin (mm) | entries | RMS spread (mm) | RMS error (mm) | error / spread | error ≤ 2 cm |");
    println!("| --- | ---: | ---: | ---: | ---: | ---: |");
    let bins = 10;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for b in 0..bins {
        let part = &pairs[b * pairs.len() / bins..(b + 1) * pairs.len() / bins];
        let n = part.len() as f64;
        let rms = |f: &dyn Fn(&(f64, f64)) -> f64| {
            (part.iter().map(|p| f(p).powi(2)).sum::<f64>() / n).sqrt()
        };
        let (s, e) = (rms(&|p| p.0), rms(&|p| p.1));
        let near = part.iter().filter(|p| p.1 <= 0.02).count() as f64 / n;
        sxy += s * e * n;
        sxx += s * s * n;
        println!(
            "| {:.2}–{:.2} | {} | {:.2} | {:.2} | {:.1} | {:.0}% |",
            1e3 * part[0].0,
            1e3 * part[part.len() - 1].0,
            part.len(),
            1e3 * s,
            1e3 * e,
            e / s,
            100.0 * near
        );
    }
    let k = sxy / sxx;
    println!(
        "\nleast squares over the bins: error ≈ {k:.2} × spread; exp(−spread / S) reads as \
         exp(−error / 2 cm) with S = {:.2} mm",
        1e3 * 0.02 / k
    );
}
