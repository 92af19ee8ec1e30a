//! Wall time of each classical filler on one long take, the add-on benchmark's occlusion
//! shape (scripts/bench_addon.py): in every 120-frame segment, 3 points and their descendants
//! missing for 40 frames.
//!
//!     cargo run --release -p mab-motion --example fill_speed -- [FRAMES] [REPEATS] [MASK]
//!
//! MASK `a30` masks as protocol A at 30% instead (`Setting::Random`, 10-frame blocks of
//! single points: a new missing pattern every few frames, the training masks' shape).
//!
//! The take is CMU subject 14's clips 14_02 and 14_06 (AMC, 31 points) laid end to end and
//! cut to FRAMES (default 10,000). Prints the best of REPEATS (default 3) per method in wall
//! time and in CPU time of the whole process (less moved by other load), and the RMSE over
//! the missing entries so that a faster fill can be checked to be the same fill.

use std::time::Instant;

use mab_motion::fill::{fill, FillOptions, Method};
use mab_motion::masks::{Rng, CMU_PARENTS};
use mab_motion::{amc, asf, cmu, kinematics, Mask, Positions};

// The process CPU-time reader the mab-model benches use.
#[path = "../../mab-model/benches/common/cpu_time.rs"]
#[allow(dead_code)]
mod cpu_time;
use cpu_time::cpu_seconds;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let frames: usize = args.first().map_or(Ok(10_000), |a| a.parse())?;
    let repeats: usize = args.get(1).map_or(Ok(3), |a| a.parse())?;
    let data = cmu::data_dir();
    let skel = asf::read_asf(&data.join("cmu/subjects/14/14.asf"))?;
    let mut rows = Vec::new();
    for clip in ["14_02", "14_06"] {
        let clip = amc::read_amc(&data.join(format!("cmu/subjects/14/{clip}.amc")), &skel)?;
        let p = kinematics::forward(&skel, &clip)?;
        rows.extend_from_slice(&p.data);
    }
    let points = 31;
    let available = rows.len() / (3 * points);
    let frames = frames.min(available);
    rows.truncate(frames * 3 * points);
    let truth = Positions::from_vec(frames, points, rows)?;

    let mut children = vec![Vec::new(); points];
    for (p, parent) in CMU_PARENTS.iter().enumerate() {
        if let Some(q) = parent {
            children[*q].push(p);
        }
    }
    let mut mask = Mask::all_observed(frames, points);
    if args.get(2).map(String::as_str) == Some("a30") {
        let mask =
            mab_motion::masks::Setting::Random { rate: 0.3 }.mask("14_02", frames, points)?;
        println!(
            "{frames} frames x {points} points, protocol A 30%: {} missing entries",
            mask.missing_count()
        );
        return run(&truth, &mask, &FillOptions::default(), repeats);
    }
    let mut rng = Rng::new(1);
    let mut candidates: Vec<usize> = (1..points).collect();
    for seg in (0..frames).step_by(120) {
        let room = (frames - seg).min(120);
        if room <= 40 {
            break;
        }
        for bone in rng.choose(&mut candidates, 3) {
            let start = seg + rng.below(room - 40);
            let mut stack = vec![bone];
            while let Some(p) = stack.pop() {
                for f in start..start + 40 {
                    mask.set(f, p, false);
                }
                stack.extend_from_slice(&children[p]);
            }
        }
    }
    println!(
        "{frames} frames x {points} points, {} missing entries",
        mask.missing_count()
    );
    let opts = FillOptions::default();
    run(&truth, &mask, &opts, repeats)?;
    // A rig that lacks some of the model's points (here the fingers and thumbs) leaves them
    // missing in every frame.
    for p in [22, 23, 29, 30] {
        for f in 0..frames {
            mask.set(f, p, false);
        }
    }
    println!("the same with the fingers and thumbs never observed");
    run(&truth, &mask, &opts, repeats)
}

fn run(
    truth: &Positions,
    mask: &Mask,
    opts: &FillOptions,
    repeats: usize,
) -> Result<(), Box<dyn std::error::Error>> {
    let (frames, points) = (truth.frames, truth.points);
    for method in Method::ALL {
        let (mut best, mut best_cpu) = (f64::INFINITY, f64::INFINITY);
        let mut rmse = 0.0;
        for _ in 0..repeats {
            let (t, cpu) = (Instant::now(), cpu_seconds());
            let out = fill(method, truth, mask, opts)?;
            best = best.min(t.elapsed().as_secs_f64());
            best_cpu = best_cpu.min(cpu_seconds() - cpu);
            let (mut sum, mut n) = (0.0, 0usize);
            for f in 0..frames {
                for p in 0..points {
                    if !mask.observed(f, p) {
                        sum += out.positions.get(f, p).distance_squared(truth.get(f, p));
                        n += 1;
                    }
                }
            }
            rmse = (sum / n.max(1) as f64).sqrt();
        }
        println!(
            "{:>7}: {:8.1} ms, {:6.0} CPU-ms  (RMSE {:.4} mm)",
            method.name(),
            best * 1e3,
            best_cpu * 1e3,
            rmse * 1e3
        );
    }
    Ok(())
}
