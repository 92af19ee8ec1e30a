//! What the confidence costs and whether it can be trusted, on the validation clips under
//! `mab bench`'s own A/B masks.
//!
//! ```text
//! cargo run --release -p mab-model --example confidence -- MODEL [DATA_DIR] [PASSES] [cost]
//! ```
//!
//! (`cost` stops after part 1.)
//!
//! 1. **Cost**: a 1,000-frame validation take (protocol A 30% and B 80), `fill_with` against
//!    `fill_with_spread` with PASSES (default 8) dropout passes, end to end (preparation,
//!    network, projection), median of 5 calls each, and the ratio.
//! 2. **Reliability**: every filled entry of every validation clip in the six A/B settings,
//!    binned by its spread (deciles); per bin the RMS spread, the measured RMS error of the
//!    fill, the share of entries whose error is within 2 cm, and the mean confidence
//!    `exp(−spread / S)` for the scale `S` fitted so that the confidence is that share (least
//!    squares over the bins), beside the mean confidence with the old, unchecked S = 20 mm.

#[path = "common/mod.rs"]
mod common;

/// The allocator the `mab` binary and libmab ship with, so the cost is theirs.
#[global_allocator]
static ALLOCATOR: mab_alloc::MiMalloc = mab_alloc::MiMalloc;

use std::time::Instant;

use mab_model::infer::{self, InferOptions, LoadedModel};
use mab_motion::masks::Setting;

/// The seed the ABI's confidence uses (mab-ffi's `CONFIDENCE_SEED`).
const SEED: u64 = 0x6d61_6263_6f6e_6669;
/// The error a confidence speaks of: the chance that the fill is within this of the truth.
const NEAR_M: f64 = 0.02;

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
    mab_alloc::tune();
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
        // The two alternate, call by call, so that a change in the machine's load falls on
        // both alike; each figure is the median of its calls.
        let (mut plain, mut spread) = (Vec::new(), Vec::new());
        let ms = |t0: Instant| t0.elapsed().as_secs_f64() * 1e3;
        for _ in 0..7 {
            let t0 = Instant::now();
            infer::fill_with(&model, &take, &mask, 120.0, &opts).expect("fill");
            plain.push(ms(t0));
            let t0 = Instant::now();
            infer::fill_with_spread(&model, &take, &mask, 120.0, &opts, passes, SEED)
                .expect("spread");
            spread.push(ms(t0));
        }
        let (plain, spread) = (median(plain), median(spread));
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
    if std::env::args().nth(4).as_deref() == Some("cost") {
        return;
    }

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
    let bins = 10;
    let parts: Vec<&[(f64, f64)]> = (0..bins)
        .map(|b| &pairs[b * pairs.len() / bins..(b + 1) * pairs.len() / bins])
        .collect();
    let within = |part: &[(f64, f64)]| {
        part.iter().filter(|p| p.1 <= NEAR_M).count() as f64 / part.len() as f64
    };
    let predicted = |part: &[(f64, f64)], scale: f64| {
        part.iter().map(|p| (-p.0 / scale).exp()).sum::<f64>() / part.len() as f64
    };
    // The scale whose confidence, averaged over each bin, best matches the bin's share of
    // entries within 2 cm (least squares over the bins, on a log grid from 0.1 mm to 100 mm).
    let shares: Vec<f64> = parts.iter().map(|p| within(p)).collect();
    let fitted = (0..=300)
        .map(|i| 1e-4 * 10f64.powf(i as f64 / 100.0))
        .map(|scale| {
            let loss: f64 = parts
                .iter()
                .zip(&shares)
                .map(|(p, share)| (predicted(p, scale) - share).powi(2))
                .sum();
            (loss, scale)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, scale)| scale)
        .expect("a grid");
    println!(
        "\n# reliability: {} filled entries, 16 validation clips, A 10/30/50% and B 40/80/120, \
         {passes} passes",
        pairs.len()
    );
    println!(
        "| spread bin (mm) | entries | RMS spread (mm) | RMS error (mm) | error ≤ 2 cm | \
         confidence, S = {:.1} mm | confidence, S = 20 mm |",
        1e3 * fitted
    );
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    for (part, share) in parts.iter().zip(&shares) {
        let n = part.len() as f64;
        let rms = |f: &dyn Fn(&(f64, f64)) -> f64| {
            (part.iter().map(|p| f(p).powi(2)).sum::<f64>() / n).sqrt()
        };
        println!(
            "| {:.2}–{:.2} | {} | {:.2} | {:.1} | {:.0}% | {:.0}% | {:.0}% |",
            1e3 * part[0].0,
            1e3 * part[part.len() - 1].0,
            part.len(),
            1e3 * rms(&|p| p.0),
            1e3 * rms(&|p| p.1),
            100.0 * share,
            100.0 * predicted(part, fitted),
            100.0 * predicted(part, 0.02),
        );
    }
    let worst = |scale: f64| {
        parts
            .iter()
            .zip(&shares)
            .map(|(p, share)| (predicted(p, scale) - share).abs())
            .fold(0.0, f64::max)
    };
    println!(
        "\nfitted S = {:.2} mm: the confidence exp(−spread / S) is the chance that the fill is \
         within 2 cm; worst bin off by {:.0} points (S = 20 mm: {:.0} points)",
        1e3 * fitted,
        100.0 * worst(fitted),
        100.0 * worst(0.02)
    );
}
