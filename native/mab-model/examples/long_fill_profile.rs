//! Where a long fill's time goes: the embedded default model fills 10,000 frames of real CMU
//! motion (the validation clips end to end) under the Blender benchmark's mask shape
//! (`scripts/bench_addon.py`: in every 120-frame segment 3 joints hidden for 40 frames), with
//! 10 joints missing in every frame as on a cgspeed rig, and prints the preparation, the
//! network's sections (`mab_model::profile`) and the rest (the preparation is timed again
//! on its own, so "rest" is the total less the two).
//!
//! ```text
//! RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=2 cargo run --release -p mab-model \
//!     --example long_fill_profile [-- FRAMES [REPS [DATA_DIR]]]
//! ```

#[path = "common/mod.rs"]
mod common;

use std::time::Instant;

use mab_model::infer::{self, InferOptions, LoadedModel};
use mab_model::preprocess;
use mab_motion::{Mask, Positions};

/// The CMU joints a cgspeed rig has no bone for (they sit on their parents at rest).
const NEVER: [usize; 10] = [5, 10, 14, 15, 16, 21, 22, 23, 28, 30];

fn main() {
    let frames: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10_000);
    let reps: usize = std::env::args()
        .nth(2)
        .and_then(|a| a.parse().ok())
        .unwrap_or(3);
    let bytes = mab_model::default_model_bytes().expect("a build with the default model");
    let model = LoadedModel::from_bytes(bytes).expect("default model");
    let clips = common::validation_clips(3);
    let points = clips[0].1.points;
    let mut data = Vec::with_capacity(frames * points * 3);
    'fill: loop {
        for (_, p) in &clips {
            for f in 0..p.frames {
                if data.len() == frames * points * 3 {
                    break 'fill;
                }
                data.extend_from_slice(p.frame(f));
            }
        }
    }
    let positions = Positions::from_vec(frames, points, data).unwrap();
    let mut mask = Mask::all_observed(frames, points);
    let mut state = 1u64;
    let mut next = |n: usize| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) as usize) % n.max(1)
    };
    for seg in (0..frames).step_by(120) {
        for _ in 0..3 {
            let j = 1 + next(points - 1);
            let start = seg + next(80.min(frames - seg).max(1));
            for f in start..(start + 40).min(frames) {
                mask.set(f, j, false);
            }
        }
    }
    for f in 0..frames {
        for &j in &NEVER {
            mask.set(f, j, false);
        }
    }
    let opts = InferOptions::default();
    let fps = model.config.fps as f64;
    let (_, stats) = infer::fill_with(&model, &positions, &mask, fps, &opts).unwrap();
    println!(
        "{frames} frames, {} threads: {} windows, {} skipped, {} batches",
        rayon::current_num_threads(),
        stats.windows,
        stats.skipped,
        stats.batches
    );
    for _ in 0..reps {
        mab_model::profile::enable(true);
        let t0 = Instant::now();
        infer::fill_with(&model, &positions, &mask, fps, &opts).unwrap();
        let total = t0.elapsed().as_secs_f64();
        mab_model::profile::enable(false);
        let entries = mab_model::profile::take();
        let net: f64 = entries.iter().map(|e| e.seconds).sum();
        let t1 = Instant::now();
        let (norm, layout) = (&model.normalisation, &model.layout);
        preprocess::clip_transform(layout, norm, &positions, &mask).unwrap();
        let t2 = Instant::now();
        preprocess::PriorFills::of(norm, layout, &positions, &mask).unwrap();
        let t3 = Instant::now();
        let prep = (t3 - t1).as_secs_f64();
        println!(
            "preparation: transform {:.0} ms, prior and stacked fills {:.0} ms",
            1e3 * (t2 - t1).as_secs_f64(),
            1e3 * (t3 - t2).as_secs_f64()
        );
        println!(
            "total {:.0} ms: preparation {:.0} ms, network {:.0} ms, rest {:.0} ms",
            1e3 * total,
            1e3 * prep,
            1e3 * net,
            1e3 * (total - net - prep)
        );
        for e in entries {
            println!(
                "  {:<40} {:7.1} ms  {:6.1} GFLOP/s",
                e.name,
                1e3 * e.seconds,
                e.flop / e.seconds / 1e9
            );
        }
    }
}
