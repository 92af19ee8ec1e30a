//! Masks, metrics and the classical fillers, on hand-made cases, synthetic signals and (when
//! the shared data is there) real CMU validation clips.

use mab_motion::fill::{bones, fill, fill_with, pca::PcaOptions, FillOptions, Method};
use mab_motion::masks::{
    mask_for, mask_seed, protocol_a, protocol_b, protocol_c, HardCase, Protocol, Setting,
    CMU_JOINTS, CMU_PARENTS,
};
use mab_motion::metrics::{evaluate, median_bone_lengths, ErrorSums};
use mab_motion::{amc, asf, cmu, kinematics, Mask, Positions, Skeleton};

// ---------------------------------------------------------------------------------------------
// Helpers

/// Smooth synthetic motion: every coordinate a different sum of slow sines on a drifting body.
fn smooth(frames: usize, points: usize) -> Positions {
    let mut p = Positions::zeros(frames, points);
    for f in 0..frames {
        let t = f as f64 / 120.0;
        for j in 0..points {
            for a in 0..3 {
                let k = (3 * j + a) as f64;
                let v = 0.3 * (t * (0.7 + 0.13 * k)).sin()
                    + 0.1 * (t * (1.9 + 0.07 * k) + k).cos()
                    + 0.5 * t * (a as f64 - 1.0)
                    + 0.05 * k;
                p.data[(f * points + j) * 3 + a] = v;
            }
        }
    }
    p
}

/// Exactly low-rank motion: a travelling body whose posture is `rank` smooth components.
fn low_rank(frames: usize, points: usize, rank: usize) -> Positions {
    let dim = 3 * points;
    let mut p = Positions::zeros(frames, points);
    for f in 0..frames {
        let t = f as f64 / 120.0;
        let translation = [1.2 * t, 0.9 + 0.02 * (3.0 * t).sin(), 0.4 * (0.5 * t).sin()];
        for c in 0..dim {
            let mut v = translation[c % 3] + 0.2 * ((c * 7 % 11) as f64 / 11.0 - 0.5);
            for i in 0..rank {
                let loading = (((c + 1) * (i + 3)) as f64 * 0.618).sin() * 0.1;
                let score = (t * (1.0 + i as f64 * 0.37) + i as f64).sin();
                v += loading * score;
            }
            p.data[f * dim + c] = v;
        }
    }
    p
}

fn with_garbage(p: &Positions, mask: &Mask, value: f64) -> Positions {
    let mut out = p.clone();
    for f in 0..p.frames {
        for j in 0..p.points {
            if !mask.observed(f, j) {
                let i = (f * p.points + j) * 3;
                out.data[i..i + 3].fill(value);
            }
        }
    }
    out
}

fn max_error_under_mask(truth: &Positions, estimate: &Positions, mask: &Mask) -> f64 {
    let mut worst = 0.0f64;
    for f in 0..truth.frames {
        for j in 0..truth.points {
            if !mask.observed(f, j) {
                let e = (truth.get(f, j) - estimate.get(f, j)).length();
                worst = worst.max(if e.is_nan() { f64::INFINITY } else { e });
            }
        }
    }
    worst
}

fn run(method: Method, p: &Positions, mask: &Mask) -> Positions {
    match fill(method, p, mask, &FillOptions::default()) {
        Ok(f) => f.positions,
        Err(e) => panic!("{method} failed: {e}"),
    }
}

// ---------------------------------------------------------------------------------------------
// Masks

#[test]
fn masks_are_reproducible_and_depend_on_the_seed() {
    let s1 = mask_seed("02_01", "A", "30%");
    assert_eq!(s1, mask_seed("02_01", "A", "30%"));
    assert_ne!(s1, mask_seed("02_02", "A", "30%"));
    assert_ne!(s1, mask_seed("02_01", "B", "30%"));
    assert_ne!(s1, mask_seed("02_01", "A", "10%"));
    assert_eq!(protocol_a(500, 31, 0.3, 1), protocol_a(500, 31, 0.3, 1));
    assert_ne!(protocol_a(500, 31, 0.3, 1), protocol_a(500, 31, 0.3, 2));
    assert_eq!(protocol_b(500, 31, 80, 1), protocol_b(500, 31, 80, 1));
    assert_ne!(protocol_b(500, 31, 80, 1), protocol_b(500, 31, 80, 2));
    for case in HardCase::ALL {
        assert_eq!(protocol_c(500, case, 9), protocol_c(500, case, 9));
        // Some seed among a few must move the mask (the limb case has 4 × 441 outcomes).
        assert!((10..14).any(|s| protocol_c(500, case, s) != protocol_c(500, case, 9)));
    }
}

#[test]
fn protocol_a_drops_whole_blocks_at_the_rate() {
    let (frames, points) = (20_005, 31);
    for rate in [0.1, 0.3, 0.5] {
        let m = protocol_a(frames, points, rate, mask_seed("x", "A", "r"));
        let blocks = frames.div_ceil(10);
        let mut dropped = 0usize;
        for b in 0..blocks {
            let (start, end) = (b * 10, ((b + 1) * 10).min(frames));
            assert!((start..end).all(|f| m.observed(f, 0)), "root dropped");
            for j in 1..points {
                let missing = (start..end).filter(|f| !m.observed(*f, j)).count();
                assert!(
                    missing == 0 || missing == end - start,
                    "block {b} point {j} split"
                );
                dropped += usize::from(missing > 0);
            }
        }
        // Binomial with n = 60,030 pairs: 5 standard deviations is under 0.01 of the rate.
        let n = (blocks * (points - 1)) as f64;
        let observed_rate = dropped as f64 / n;
        let sd = (rate * (1.0 - rate) / n).sqrt();
        assert!(
            (observed_rate - rate).abs() < 5.0 * sd,
            "rate {rate}: {observed_rate}"
        );
        assert_eq!(
            m.missing_count(),
            (0..blocks)
                .map(|b| {
                    let len = ((b + 1) * 10).min(frames) - b * 10;
                    (1..points).filter(|j| !m.observed(b * 10, *j)).count() * len
                })
                .sum::<usize>()
        );
    }
    assert_eq!(protocol_a(100, 31, 0.0, 3).missing_count(), 0);
    assert_eq!(protocol_a(100, 31, 1.0, 3).missing_count(), 100 * 30);
}

#[test]
fn protocol_b_drops_six_runs_per_segment() {
    for (frames, gap) in [
        (1000usize, 40usize),
        (1000, 80),
        (1000, 120),
        (250, 80),
        (50, 120),
    ] {
        let m = protocol_b(frames, 31, gap, mask_seed("y", "B", &gap.to_string()));
        let mut total = 0;
        for start in (0..frames).step_by(120) {
            let end = (start + 120).min(frames);
            let run = gap.min(end - start);
            let mut with_run = 0;
            for j in 0..31 {
                let missing: Vec<usize> = (start..end).filter(|f| !m.observed(*f, j)).collect();
                if missing.is_empty() {
                    continue;
                }
                assert_ne!(j, 0, "root dropped");
                assert_eq!(missing.len(), run, "segment {start} point {j}");
                assert_eq!(missing[run - 1] - missing[0] + 1, run, "run not contiguous");
                with_run += 1;
            }
            assert_eq!(with_run, 6, "segment at {start}");
            total += 6 * run;
        }
        assert_eq!(m.missing_count(), total);
    }
    // Fewer than 6 non-root points: all of them.
    let m = protocol_b(240, 4, 40, 5);
    for start in [0, 120] {
        for j in 1..4 {
            assert_eq!(
                (start..start + 120).filter(|f| !m.observed(*f, j)).count(),
                40
            );
        }
    }
}

/// The set of missing points, and the frames where any is missing, of a mask.
fn missing_layout(m: &Mask) -> (Vec<usize>, Vec<usize>) {
    let points = (0..m.points)
        .filter(|j| (0..m.frames).any(|f| !m.observed(f, *j)))
        .collect();
    let frames = (0..m.frames)
        .filter(|f| (0..m.points).any(|j| !m.observed(*f, j)))
        .collect();
    (points, frames)
}

fn contiguous(frames: &[usize], len: usize) -> bool {
    frames.len() == len && frames.last().map(|l| l + 1 - frames[0]) == Some(len)
}

#[test]
fn protocol_c_cases_have_their_shapes() {
    let limbs: [Vec<usize>; 4] = [
        (18..=23).collect(),
        (25..=30).collect(),
        (2..=5).collect(),
        (7..=10).collect(),
    ];
    let mut limbs_seen = [false; 4];
    for seed in 0..40u64 {
        let frames = 300;
        let m = protocol_c(frames, HardCase::Limb, seed);
        let (points, fr) = missing_layout(&m);
        let which = limbs.iter().position(|l| *l == points);
        assert!(which.is_some(), "limb case dropped {points:?}");
        limbs_seen[which.unwrap_or(0)] = true;
        assert!(contiguous(&fr, 60));
        assert_eq!(m.missing_count(), 60 * points.len());

        let m = protocol_c(frames, HardCase::Root, seed);
        let (points, fr) = missing_layout(&m);
        assert_eq!(points.len(), 4);
        assert_eq!(points[0], 0);
        assert!(contiguous(&fr, 30));
        assert_eq!(m.missing_count(), 4 * 30);

        let m = protocol_c(frames, HardCase::Edges, seed);
        let head: Vec<usize> = (0..31).filter(|j| !m.observed(0, *j)).collect();
        let tail: Vec<usize> = (0..31).filter(|j| !m.observed(frames - 1, *j)).collect();
        assert_eq!(head.len(), 4);
        assert_eq!(tail.len(), 4);
        assert!(head.iter().all(|j| !tail.contains(j) && *j != 0));
        assert!(tail.iter().all(|j| *j != 0));
        for j in &head {
            assert!((0..30).all(|f| !m.observed(f, *j)));
        }
        for j in &tail {
            assert!((frames - 30..frames).all(|f| !m.observed(f, *j)));
        }
        assert_eq!(m.missing_count(), 8 * 30);

        let m = protocol_c(frames, HardCase::Dense, seed);
        let (points, fr) = missing_layout(&m);
        assert_eq!(points.len(), 24);
        assert!(!points.contains(&0));
        assert!(contiguous(&fr, 20));
        assert_eq!(m.missing_count(), 24 * 20);
    }
    assert_eq!(limbs_seen, [true; 4]);
    // Short clips: runs clamp to the clip; the edge windows overlap but keep 8 joints.
    let m = protocol_c(25, HardCase::Limb, 1);
    assert!(missing_layout(&m).1.len() == 25);
    let m = protocol_c(40, HardCase::Edges, 1);
    assert_eq!(m.missing_count(), 8 * 30);
    assert_eq!((0..31).filter(|j| !m.observed(15, *j)).count(), 8);
    let m = protocol_c(10, HardCase::Dense, 1);
    assert_eq!(m.missing_count(), 24 * 10);
    assert_eq!(protocol_c(0, HardCase::Root, 1).frames, 0);
}

#[test]
fn settings_name_and_seed_their_masks() {
    let names: Vec<Vec<String>> = Protocol::ALL
        .iter()
        .map(|p| p.settings().iter().map(|s| s.name()).collect())
        .collect();
    assert_eq!(
        names,
        vec![
            vec!["10%", "30%", "50%"],
            vec!["40", "80", "120"],
            vec!["limb", "root", "edges", "dense"],
        ]
    );
    let a = Setting::Random { rate: 0.3 };
    assert_eq!(
        a.mask("05_01", 400, 31).ok(),
        Some(protocol_a(400, 31, 0.3, mask_seed("05_01", "A", "30%")))
    );
    let b = Setting::LongGap { gap: 80 };
    assert_eq!(
        mask_for(Protocol::B, &b, "05_01", 400, 20).ok(),
        Some(protocol_b(400, 20, 80, mask_seed("05_01", "B", "80")))
    );
    let c = Setting::Hard(HardCase::Dense);
    assert_eq!(
        c.mask("05_01", 400, 31).ok(),
        Some(protocol_c(
            400,
            HardCase::Dense,
            mask_seed("05_01", "C", "dense")
        ))
    );
    assert!(c.mask("05_01", 400, 20).is_err());
    assert!(mask_for(Protocol::A, &b, "05_01", 400, 31).is_err());
    assert!(Setting::Random { rate: 1.5 }.mask("x", 10, 31).is_err());
    assert_eq!("B".parse::<Protocol>().ok(), Some(Protocol::B));
    assert_eq!("edges".parse::<HardCase>().ok(), Some(HardCase::Edges));
}

#[test]
fn cmu_layout_matches_the_asf_hierarchy() {
    assert_eq!(CMU_JOINTS[0], "root");
    assert_eq!(CMU_JOINTS[13], "thorax");
    assert_eq!(CMU_JOINTS[30], "rthumb");
    let parent = |name: &str| {
        let j = CMU_JOINTS.iter().position(|n| *n == name);
        j.and_then(|j| CMU_PARENTS[j]).map(|p| CMU_JOINTS[p])
    };
    // Read the hierarchy from a real ASF file when it is there.
    let asf = data_dir().join("cmu/subjects/02/02.asf");
    let Ok(text) = std::fs::read_to_string(&asf) else {
        no_data(&asf);
        return;
    };
    let mut inside = false;
    let mut checked = 0;
    for line in text.lines() {
        let line = line.trim();
        match line {
            ":hierarchy" => inside = true,
            "begin" => {}
            "end" if inside => break,
            _ if inside => {
                let mut words = line.split_whitespace();
                let Some(p) = words.next() else { continue };
                for child in words {
                    assert_eq!(parent(child), Some(p), "{child}");
                    checked += 1;
                }
            }
            _ => {}
        }
    }
    assert_eq!(checked, 30);
}

// ---------------------------------------------------------------------------------------------
// Metrics

#[test]
fn metrics_match_a_hand_computed_case() {
    // A chain 0 → 1 → 2 over two frames; bone lengths 1 (point 1) and 2 (point 2).
    let truth = Positions::from_vec(
        2,
        3,
        vec![
            0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 2.0, 0.0, // frame 0
            1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 2.0, 2.0, 0.0, // frame 1
        ],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let mut est = truth.clone();
    // Frame 0: point 2 off by (0, 0, 0.3) → ‖e‖ = 0.3, bone 2 length √(4 + 0.09).
    est.data[8] = 0.3;
    // Frame 1: point 1 off by (0.3, 0.4, 0) → ‖e‖ = 0.5.
    est.data[12] = 2.3;
    est.data[13] = 0.4;
    let mut mask = Mask::all_observed(2, 3);
    mask.set(0, 2, false);
    mask.set(1, 1, false);
    let parents = [None, Some(0), Some(1)];
    let lengths = [0.0, 1.0, 2.0];
    let s = evaluate(&truth, &est, &mask, &parents, &lengths).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.coordinates, 6);
    assert_eq!(s.points, 2);
    let rmse = ((0.09 + 0.09 + 0.16) / 6.0f64).sqrt() * 1000.0;
    assert!((s.rmse_mm() - rmse).abs() < 1e-9);
    assert!((s.mpjpe_mm() - 400.0).abs() < 1e-9);
    // Bones with a masked end: frame 0 bone 2; frame 1 bones 1 and 2.
    assert_eq!(s.bones, 3);
    let b0 = (4.09f64).sqrt() - 2.0;
    let b1 = ((1.3f64 * 1.3 + 0.16).sqrt() - 1.0).abs();
    let b2 = ((0.3f64 * 0.3 + (2.0 - 0.4) * (2.0 - 0.4)).sqrt() - 2.0).abs();
    assert!((s.ble_mm() - 1000.0 * (b0 + b1 + b2) / 3.0).abs() < 1e-9);
    // Normalised: root-relative truth spans [0, 2], so the scale is 2; the root is exact.
    let norm = ((0.09 + 0.09 + 0.16) / 4.0 / 6.0f64).sqrt();
    assert!((s.rmse_normalised() - norm).abs() < 1e-12);

    // Pooling two clips is the same as measuring them together.
    let mut pooled = ErrorSums::default();
    pooled.add(&s);
    pooled.add(&s);
    assert!((pooled.rmse_mm() - s.rmse_mm()).abs() < 1e-9);
    assert_eq!(pooled.points, 4);
    assert!(ErrorSums::default().rmse_mm().is_nan());
}

#[test]
fn normalised_error_moves_with_a_missing_root() {
    let truth = Positions::from_vec(1, 2, vec![0.0, 0.0, 0.0, 0.0, 4.0, 0.0])
        .unwrap_or_else(|e| panic!("{e}"));
    let mut est = truth.clone();
    est.data[0] = 1.0; // root off by 1 in x
    let mut mask = Mask::all_observed(1, 2);
    mask.set(0, 0, false);
    let s = evaluate(&truth, &est, &mask, &[None, Some(0)], &[0.0, 4.0])
        .unwrap_or_else(|e| panic!("{e}"));
    assert!((s.rmse_mm() - 1000.0 / 3f64.sqrt()).abs() < 1e-9);
    // Root-relative, the root's own error is 0.
    assert_eq!(s.rmse_normalised(), 0.0);
    mask.set(0, 1, false);
    let s = evaluate(&truth, &est, &mask, &[None, Some(0)], &[0.0, 4.0])
        .unwrap_or_else(|e| panic!("{e}"));
    // Point 1 is exact, so relative to the moved root it is off by 1/4 in x.
    assert!((s.rmse_normalised() - (0.0625f64 / 6.0).sqrt()).abs() < 1e-12);
    // BLE: bone of length 4 measured as √17.
    assert!((s.ble_mm() - 1000.0 * (17f64.sqrt() - 4.0)).abs() < 1e-9);
}

#[test]
fn metrics_refuse_bad_input() {
    let truth = smooth(4, 3);
    let mut est = truth.clone();
    let mut mask = Mask::all_observed(4, 3);
    mask.set(2, 1, false);
    est.data[(2 * 3 + 1) * 3] = f64::NAN;
    let parents = [None, Some(0), Some(1)];
    let e = evaluate(&truth, &est, &mask, &parents, &[0.0, 1.0, 1.0]);
    assert!(e.is_err_and(|e| e.to_string().contains("frame 2, point 1")));
    let e = evaluate(&truth, &truth, &mask, &parents[..2], &[0.0, 1.0, 1.0]);
    assert!(e.is_err());
    let e = evaluate(
        &truth,
        &truth,
        &mask,
        &[None, Some(5), Some(1)],
        &[0.0, 1.0, 1.0],
    );
    assert!(e.is_err());
    let e = evaluate(&truth, &truth, &mask, &parents, &[0.0, f64::NAN, 1.0]);
    assert!(e.is_err());
    assert!(evaluate(
        &truth,
        &truth,
        &Mask::all_observed(3, 3),
        &parents,
        &[0.0; 3]
    )
    .is_err());
}

#[test]
fn median_bone_lengths_use_frames_with_both_ends_observed() {
    // Point 1 sits 1, 1, 5 (outlier), 1 m from the root; frame 1 has the child unobserved and
    // a wrong value there.
    let mut p = Positions::zeros(4, 3);
    for (f, d) in [1.0, 9.0, 5.0, 1.0].iter().enumerate() {
        p.data[(f * 3 + 1) * 3] = *d;
        p.data[(f * 3 + 2) * 3] = *d;
        p.data[(f * 3 + 2) * 3 + 1] = 2.0;
    }
    let mut m = Mask::all_observed(4, 3);
    m.set(1, 1, false);
    m.set(0, 2, false);
    m.set(1, 2, false);
    m.set(2, 2, false);
    m.set(3, 2, false);
    let l =
        median_bone_lengths(&p, &m, &[None, Some(0), Some(1)]).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(l[0], 0.0);
    assert_eq!(l[1], 1.0);
    assert!(l[2].is_nan());
}

// ---------------------------------------------------------------------------------------------
// Fillers

#[test]
fn method_names_parse() {
    for m in Method::ALL {
        assert_eq!(m.name().parse::<Method>().ok(), Some(m));
    }
    assert!("cubic".parse::<Method>().is_err());
}

#[test]
fn linear_is_exact_on_a_linear_track_and_holds_edges() {
    let (frames, points) = (40, 2);
    let mut p = Positions::zeros(frames, points);
    for f in 0..frames {
        for j in 0..points {
            for a in 0..3 {
                p.data[(f * points + j) * 3 + a] = 0.25 * f as f64 - 0.5 * a as f64 + j as f64;
            }
        }
    }
    let mut m = Mask::all_observed(frames, points);
    for f in (5..17).chain(30..34) {
        m.set(f, 1, false);
    }
    for f in (0..4).chain(36..40) {
        m.set(f, 0, false);
    }
    let out = run(Method::Linear, &with_garbage(&p, &m, f64::NAN), &m);
    for f in 5..34 {
        for a in 0..3 {
            let i = (f * points + 1) * 3 + a;
            assert!((out.data[i] - p.data[i]).abs() < 1e-12, "frame {f}");
        }
    }
    for f in 0..4 {
        assert_eq!(out.get(f, 0), p.get(4, 0), "head edge holds");
    }
    for f in 36..40 {
        assert_eq!(out.get(f, 0), p.get(35, 0), "tail edge holds");
    }
}

#[test]
fn spline_is_exact_on_a_cubic_interior() {
    let (frames, points) = (60, 3);
    let cubic = |x: f64, k: f64| 1e-5 * k * x * x * x - 2e-3 * x * x + 0.05 * k * x + k;
    let mut p = Positions::zeros(frames, points);
    for f in 0..frames {
        for c in 0..3 * points {
            p.data[f * 3 * points + c] = cubic(f as f64, c as f64 + 1.0);
        }
    }
    let mut m = Mask::all_observed(frames, points);
    for f in (3..9).chain(20..41).chain(45..46) {
        m.set(f, 1, false);
    }
    for f in (10..13).chain(50..52) {
        m.set(f, 2, false);
    }
    let out = run(Method::Spline, &with_garbage(&p, &m, 1e9), &m);
    assert!(max_error_under_mask(&p, &out, &m) < 1e-9);
    // Linear cannot do that: the test can tell the two apart.
    let lin = run(Method::Linear, &p, &m);
    assert!(max_error_under_mask(&p, &lin, &m) > 1e-3);
}

#[test]
fn spline_holds_edges() {
    let p = smooth(50, 2);
    let mut m = Mask::all_observed(50, 2);
    for f in (0..7).chain(44..50) {
        m.set(f, 1, false);
    }
    let out = run(Method::Spline, &p, &m);
    for f in 0..7 {
        assert_eq!(out.get(f, 1), p.get(7, 1));
    }
    for f in 44..50 {
        assert_eq!(out.get(f, 1), p.get(43, 1));
    }
}

#[test]
fn every_method_copies_observed_entries_and_ignores_the_masked_ones() {
    let p = smooth(400, 31);
    let m = protocol_b(400, 31, 80, 17);
    for method in Method::ALL {
        let a = fill(
            method,
            &with_garbage(&p, &m, f64::NAN),
            &m,
            &FillOptions::default(),
        );
        let b = fill(
            method,
            &with_garbage(&p, &m, -7.5e3),
            &m,
            &FillOptions::default(),
        );
        let (a, b) = match (a, b) {
            (Ok(a), Ok(b)) => (a, b),
            (a, b) => panic!("{method}: {:?} {:?}", a.err(), b.err()),
        };
        assert_eq!(a, b, "{method}: masked values leaked into the result");
        for f in 0..400 {
            for j in 0..31 {
                let (x, y) = (p.xyz(f, j), a.positions.xyz(f, j));
                if m.observed(f, j) {
                    assert!(x.iter().zip(y).all(|(x, y)| x.to_bits() == y.to_bits()));
                    assert!(!a.filled.observed(f, j));
                } else {
                    assert!(y.iter().all(|v| v.is_finite()), "{method} left NaN");
                    assert!(a.filled.observed(f, j));
                }
            }
        }
    }
}

#[test]
fn max_gap_leaves_long_gaps_open() {
    let p = smooth(100, 4);
    let mut m = Mask::all_observed(100, 4);
    for f in 10..15 {
        m.set(f, 1, false); // 5 frames
    }
    for f in 40..44 {
        m.set(f, 2, false); // 4 frames
    }
    for f in 95..100 {
        m.set(f, 3, false); // 5 frames at the end
    }
    for method in Method::ALL {
        let opts = FillOptions {
            max_gap: 4,
            parents: None,
        };
        let out = fill(method, &p, &m, &opts).unwrap_or_else(|e| panic!("{e}"));
        for f in 10..15 {
            assert!(out.positions.xyz(f, 1).iter().all(|v| v.is_nan()));
            assert!(!out.filled.observed(f, 1));
        }
        for f in 95..100 {
            assert!(out.positions.xyz(f, 3).iter().all(|v| v.is_nan()));
        }
        for f in 40..44 {
            assert!(out.positions.xyz(f, 2).iter().all(|v| v.is_finite()));
            assert!(out.filled.observed(f, 2));
        }
        assert_eq!(out.filled.missing_count(), 4 * 100 - 4);
        let all = fill(method, &p, &m, &FillOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(all.filled.missing_count(), 4 * 100 - 14);
    }
}

#[test]
fn non_finite_observed_values_are_errors() {
    let mut p = smooth(20, 3);
    p.data[(7 * 3 + 2) * 3 + 1] = f64::INFINITY;
    let m = Mask::all_observed(20, 3);
    for method in Method::ALL {
        let e = fill(method, &p, &m, &FillOptions::default());
        assert!(e.is_err_and(|e| e.to_string().contains("frame 7, point 2")));
    }
    let e = fill(
        Method::Linear,
        &p,
        &Mask::all_observed(19, 3),
        &FillOptions::default(),
    );
    assert!(e.is_err());
    // Public fields can disagree with the buffer; that is an error, not a panic.
    let mut short = smooth(20, 3);
    short.data.pop();
    let all = Mask::all_observed(20, 3);
    assert!(fill(Method::Pca, &short, &all, &FillOptions::default()).is_err());
    assert!(evaluate(&short, &short, &all, &[None; 3], &[0.0; 3]).is_err());
}

#[test]
fn a_point_never_observed_takes_its_parents_track() {
    let p = smooth(60, 31);
    let mut m = Mask::all_observed(60, 31);
    for f in 0..60 {
        m.set(f, 22, false); // lfingers, child of lhand (21)
        m.set(f, 21, false); // lhand too: both come from lwrist (20)
    }
    for f in 10..20 {
        m.set(f, 20, false);
    }
    for method in [Method::Linear, Method::Spline, Method::Pca] {
        let out = run(method, &p, &m);
        for f in 0..60 {
            assert_eq!(out.get(f, 22), out.get(f, 20), "{method} frame {f}");
            assert_eq!(out.get(f, 21), out.get(f, 20));
        }
    }
    // Other layouts need the parents.
    let p = smooth(30, 5);
    let mut m = Mask::all_observed(30, 5);
    for f in 0..30 {
        m.set(f, 4, false);
    }
    let e = fill(Method::Linear, &p, &m, &FillOptions::default());
    assert!(e.is_err_and(|e| e.to_string().contains("needs a skeleton")));
    let opts = FillOptions {
        max_gap: 0,
        parents: Some(vec![None, Some(0), Some(1), Some(2), Some(2)]),
    };
    let out = fill(Method::Spline, &p, &m, &opts).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(out.positions.get(12, 4), p.get(12, 2));
    let cyclic = FillOptions {
        max_gap: 0,
        parents: Some(vec![None, Some(2), Some(1), Some(2), Some(2)]),
    };
    assert!(fill(Method::Linear, &p, &m, &cyclic).is_err());
}

#[test]
fn pca_recovers_a_low_rank_signal() {
    let (frames, points) = (600, 12);
    let truth = low_rank(frames, points, 4);
    // Long gaps, several points at once, and the root.
    let mut m = protocol_b(frames, points, 80, 3);
    for f in 200..260 {
        m.set(f, 0, false);
        m.set(f, 5, false);
    }
    let out = run(Method::Pca, &with_garbage(&truth, &m, f64::NAN), &m);
    let pca = max_error_under_mask(&truth, &out, &m);
    let lin = max_error_under_mask(&truth, &run(Method::Linear, &truth, &m), &m);
    // The defaults stop refitting once nothing moves by 0.1 mm.
    assert!(pca < 1e-3, "pca max error {pca} m (linear {lin} m)");
    assert!(lin > 50.0 * pca);
    // Refitting to convergence recovers the signal to rounding.
    let tight = PcaOptions {
        tolerance: 1e-10,
        max_iterations: 2000,
        ..PcaOptions::default()
    };
    let out = fill_with(Method::Pca, &truth, &m, &FillOptions::default(), &tight)
        .unwrap_or_else(|e| panic!("{e}"));
    let pca = max_error_under_mask(&truth, &out.positions, &m);
    assert!(pca < 1e-6, "converged pca max error {pca} m");
}

/// Seconds this thread has run on a CPU (Linux's schedstat), so that a busy machine does not
/// fail the speed check; wall-clock seconds elsewhere.
fn thread_seconds() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map(|ns| ns * 1e-9)
        .unwrap_or_else(|| {
            use std::sync::OnceLock;
            static START: OnceLock<std::time::Instant> = OnceLock::new();
            START
                .get_or_init(std::time::Instant::now)
                .elapsed()
                .as_secs_f64()
        })
}

#[test]
fn pca_is_fast_enough_for_the_bench() {
    let frames = 2000;
    // A real take where the data is there (86_01, a validation clip, has 4579 frames), else
    // a synthetic one with a few strong components and a little of everything else.
    let p = match load_cmu("86_01") {
        Some((_, p, _)) => p.slice_frames(0, frames),
        None => {
            let mut p = low_rank(frames, 31, 12);
            for (v, n) in p.data.iter_mut().zip(&smooth(frames, 31).data) {
                *v += 0.01 * n;
            }
            p
        }
    };
    for setting in [Setting::Random { rate: 0.5 }, Setting::LongGap { gap: 120 }] {
        let mask = setting
            .mask("86_01", frames, 31)
            .unwrap_or_else(|e| panic!("{e}"));
        let start = thread_seconds();
        let out = run(Method::Pca, &p, &mask);
        let took = thread_seconds() - start;
        eprintln!(
            "pca, 2000 frames x 31 points, {}: {took:.3} s",
            setting.name()
        );
        assert!(out.data.iter().all(|v| v.is_finite()));
        assert!(took < 0.8, "{}: {took} s", setting.name());
    }
    // Full-rank synthetic data is the worst case (the component cap binds): bounded, if slower.
    let start = thread_seconds();
    let out = run(
        Method::Pca,
        &smooth(frames, 31),
        &protocol_a(frames, 31, 0.5, 11),
    );
    eprintln!(
        "pca on full-rank synthetic data: {:.3} s",
        thread_seconds() - start
    );
    assert!(out.data.iter().all(|v| v.is_finite()));
}

// ---------------------------------------------------------------------------------------------
// Real data

fn data_dir() -> std::path::PathBuf {
    mab_motion::cmu::data_dir()
}

/// The shared data is missing: a failure, unless `MAB_ALLOW_NO_DATA=1` says to skip.
fn no_data(path: &std::path::Path) {
    assert!(
        std::env::var("MAB_ALLOW_NO_DATA").as_deref() == Ok("1"),
        "{} not found: set MAB_DATA to the shared data folder (or MAB_ALLOW_NO_DATA=1 to skip)",
        path.display()
    );
    eprintln!(
        "skipped: {} not found (MAB_ALLOW_NO_DATA=1)",
        path.display()
    );
}

/// A CMU clip's skeleton, world positions (blank frames dropped) and rest bone lengths; `None`
/// (with a note) when the shared data is not there.
fn load_cmu(clip: &str) -> Option<(Skeleton, Positions, Vec<f64>)> {
    let (asf_path, amc_path) = cmu::clip_paths(&data_dir(), clip);
    if !amc_path.exists() {
        no_data(&amc_path);
        return None;
    }
    let skel = asf::read_asf(&asf_path).unwrap_or_else(|e| panic!("{e}"));
    let motion = amc::read_amc(&amc_path, &skel)
        .unwrap_or_else(|e| panic!("{e}"))
        .without_blank_frames();
    let positions = kinematics::forward(&skel, &motion).unwrap_or_else(|e| panic!("{e}"));
    let lengths = kinematics::rest_point_lengths(&skel).unwrap_or_else(|e| panic!("{e}"));
    Some((skel, positions, lengths))
}

#[test]
fn real_clip_layout_and_metrics_agree_with_the_skeleton() {
    // 05_02 is a validation clip (not in PROTOCOL.md's test split).
    assert!(!cmu::is_test_clip("05_02"));
    let Some((skel, truth, lengths)) = load_cmu("05_02") else {
        return;
    };
    let points = skel.points();
    let names: Vec<&str> = points.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, CMU_JOINTS);
    let parents: Vec<Option<usize>> = points.iter().map(|p| p.parent).collect();
    assert_eq!(parents, CMU_PARENTS);
    let mask = Setting::LongGap { gap: 80 }
        .mask("05_02", truth.frames, truth.points)
        .unwrap_or_else(|e| panic!("{e}"));
    let s =
        evaluate(&truth, &truth, &mask, &CMU_PARENTS, &lengths).unwrap_or_else(|e| panic!("{e}"));
    assert!(s.points > 0);
    assert_eq!(s.rmse_mm(), 0.0);
    // Forward kinematics keeps bones rigid, so the truth has no bone-length error.
    assert!(s.ble_mm() < 1e-6, "{}", s.ble_mm());
    let medians =
        median_bone_lengths(&truth, &mask, &CMU_PARENTS).unwrap_or_else(|e| panic!("{e}"));
    for (j, (m, l)) in medians.iter().zip(&lengths).enumerate() {
        assert!((m - l).abs() < 1e-9, "point {j}: median {m} vs rest {l}");
    }
}

#[test]
fn pca_beats_the_interpolators_on_real_long_gaps() {
    // Validation clips only: walking-like, dance, and a long everyday take.
    let clips = ["05_02", "16_01", "49_02"];
    let mut sums: [ErrorSums; 3] = Default::default();
    for clip in clips {
        assert!(!cmu::is_test_clip(clip));
        let Some((_, truth, lengths)) = load_cmu(clip) else {
            return;
        };
        for setting in [Setting::LongGap { gap: 80 }, Setting::Hard(HardCase::Edges)] {
            let mask = setting
                .mask(clip, truth.frames, truth.points)
                .unwrap_or_else(|e| panic!("{e}"));
            let methods = [Method::Linear, Method::Spline, Method::Pca];
            for (i, method) in methods.into_iter().enumerate() {
                let out = run(method, &with_garbage(&truth, &mask, f64::NAN), &mask);
                let e = evaluate(&truth, &out, &mask, &CMU_PARENTS, &lengths)
                    .unwrap_or_else(|e| panic!("{e}"));
                sums[i].add(&e);
            }
        }
    }
    let rmse: Vec<f64> = sums.iter().map(|s| s.rmse_mm()).collect();
    eprintln!("B 80 + C edges on {clips:?}: linear / spline / pca RMSE {rmse:.1?} mm");
    assert!(
        rmse[2] < 0.6 * rmse[0],
        "pca {} vs linear {}",
        rmse[2],
        rmse[0]
    );
    assert!(
        rmse[2] < 0.6 * rmse[1],
        "pca {} vs spline {}",
        rmse[2],
        rmse[1]
    );
}

#[test]
fn keeping_bone_lengths_lowers_error_on_real_gaps_and_moves_only_filled_points() {
    // A validation clip; blend's fill under protocol B 80 and A 30%, projected onto the
    // lengths that the masked take's own observed frames give.
    let clip = "05_02";
    assert!(!cmu::is_test_clip(clip));
    let Some((_, truth, lengths)) = load_cmu(clip) else {
        return;
    };
    for setting in [Setting::LongGap { gap: 80 }, Setting::Random { rate: 0.3 }] {
        let mask = setting
            .mask(clip, truth.frames, truth.points)
            .unwrap_or_else(|e| panic!("{e}"));
        let filled = run(Method::Blend, &with_garbage(&truth, &mask, f64::NAN), &mask);
        let mut kept = filled.clone();
        bones::keep_observed_lengths(&mut kept, &mask, &CMU_PARENTS)
            .unwrap_or_else(|e| panic!("{e}"));
        for f in 0..truth.frames {
            for j in 0..truth.points {
                if mask.observed(f, j) {
                    assert_eq!(kept.xyz(f, j), truth.xyz(f, j), "frame {f} point {j}");
                }
            }
        }
        let score = |p: &Positions| {
            evaluate(&truth, p, &mask, &CMU_PARENTS, &lengths).unwrap_or_else(|e| panic!("{e}"))
        };
        let (before, after) = (score(&filled), score(&kept));
        eprintln!(
            "{setting}: blend RMSE {:.2} -> {:.2} mm, BLE {:.2} -> {:.2} mm",
            before.rmse_mm(),
            after.rmse_mm(),
            before.ble_mm(),
            after.ble_mm()
        );
        assert!(after.ble_mm() < 0.2, "{setting}: BLE {}", after.ble_mm());
        assert!(
            after.rmse_mm() < 0.9 * before.rmse_mm(),
            "{setting}: RMSE {} -> {}",
            before.rmse_mm(),
            after.rmse_mm()
        );
    }
}

#[test]
fn degenerate_inputs_give_finite_fills_or_clear_errors() {
    // A body that never moves: every method must give it back exactly.
    let mut still = Positions::zeros(50, 4);
    for (i, v) in still.data.iter_mut().enumerate() {
        *v = (i % 12) as f64 * 0.1;
    }
    let mut m = Mask::all_observed(50, 4);
    for f in 10..30 {
        for j in 0..4 {
            m.set(f, j, j == 3 && f < 20); // frames 20..30 have nothing observed at all
        }
    }
    for method in Method::ALL {
        let out = run(method, &with_garbage(&still, &m, f64::NAN), &m);
        assert!(max_error_under_mask(&still, &out, &m) < 1e-12, "{method}");
    }
    // Tiny shapes: one frame, one point, no frames.
    for (frames, points) in [(1usize, 5usize), (6, 1), (0, 31), (3, 0)] {
        let p = smooth(frames, points);
        let mut m = Mask::all_observed(frames, points);
        if frames > 1 && points > 0 {
            m.set(frames / 2, 0, false);
        }
        for method in Method::ALL {
            let out = run(method, &p, &m);
            assert!(
                out.data.iter().all(|v| v.is_finite()),
                "{method} {frames}x{points}"
            );
        }
    }
    // Many points (a marker set, not a skeleton): pca still fills, far better than linear
    // (not exactly: a component under 0.2% of the variance is left out by design).
    let p = low_rank(300, 60, 6);
    let m = protocol_b(300, 60, 80, 4);
    let pca = max_error_under_mask(&p, &run(Method::Pca, &p, &m), &m);
    let lin = max_error_under_mask(&p, &run(Method::Linear, &p, &m), &m);
    assert!(pca < 0.25 * lin, "pca {pca} m, linear {lin} m");
}

#[test]
fn blend_is_deterministic_and_tracks_the_better_parent_on_short_gaps() {
    // Validation clips only (the blend's rule was chosen on them): protocol A's 10-frame blocks
    // at 30%, where neither the spline nor the PCA wins everywhere. The probes only estimate
    // which parent suits a take, so the mix is not always below both (pooled over all 16
    // validation clips it is: 13.8 mm against 16.1 PCA and 19.7 spline); it must stay near the
    // better one and far from the worse.
    let clips = ["13_30", "16_11", "49_05", "127_07"];
    let mut sums: [ErrorSums; 3] = Default::default();
    for clip in clips {
        assert!(!cmu::is_test_clip(clip));
        let Some((_, truth, lengths)) = load_cmu(clip) else {
            return;
        };
        let mask = Setting::Random { rate: 0.3 }
            .mask(clip, truth.frames, truth.points)
            .unwrap_or_else(|e| panic!("{e}"));
        for (i, method) in [Method::Spline, Method::Pca, Method::Blend]
            .into_iter()
            .enumerate()
        {
            let out = run(method, &with_garbage(&truth, &mask, f64::NAN), &mask);
            let e = evaluate(&truth, &out, &mask, &CMU_PARENTS, &lengths)
                .unwrap_or_else(|e| panic!("{e}"));
            sums[i].add(&e);
        }
        let again = run(Method::Blend, &with_garbage(&truth, &mask, 7.0), &mask);
        let first = run(Method::Blend, &with_garbage(&truth, &mask, f64::NAN), &mask);
        assert_eq!(again.data, first.data, "{clip}: blend is not deterministic");
    }
    let rmse: Vec<f64> = sums.iter().map(|s| s.rmse_mm()).collect();
    eprintln!("A 30% on {clips:?}: spline / pca / blend RMSE {rmse:.2?} mm");
    let (best, worst) = (rmse[0].min(rmse[1]), rmse[0].max(rmse[1]));
    assert!(rmse[2] < 1.25 * best && rmse[2] < 0.6 * worst, "{rmse:?}");
}

#[test]
fn pca_is_the_same_on_any_number_of_threads_and_skips_never_observed_points() {
    // The refits run in parallel over fixed blocks, so the thread count must not move a bit.
    let Some((_, truth, _)) = load_cmu("16_11") else {
        return;
    };
    let mut mask = Setting::LongGap { gap: 40 }
        .mask("16_11", truth.frames, truth.points)
        .unwrap_or_else(|e| panic!("{e}"));
    let on = |threads: usize, mask: &Mask| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| run(Method::Pca, &truth, mask))
    };
    let bits = |p: &Positions| p.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let one = on(1, &mask);
    assert_eq!(bits(&one), bits(&on(3, &mask)));

    // A point hidden in every frame (a rig without fingers) is left out of the model: the
    // other points' fill is what it would be without that point, and the hidden point sits on
    // its parent (fill.rs's rule for points never observed).
    let lfingers = 22;
    for f in 0..truth.frames {
        mask.set(f, lfingers, false);
    }
    let with_hidden = on(2, &mask);
    let keep: Vec<usize> = (0..truth.points).filter(|p| *p != lfingers).collect();
    let sub = |p: &Positions| {
        let mut out = Positions::zeros(p.frames, keep.len());
        for f in 0..p.frames {
            for (q, j) in keep.iter().enumerate() {
                out.set(f, q, p.get(f, *j));
            }
        }
        out
    };
    let mut sub_mask = Mask::all_observed(truth.frames, keep.len());
    for f in 0..truth.frames {
        for (q, j) in keep.iter().enumerate() {
            sub_mask.set(f, q, mask.observed(f, *j));
        }
    }
    let parents: Vec<Option<usize>> = keep
        .iter()
        .map(|j| CMU_PARENTS[*j].map(|p| keep.iter().position(|k| *k == p).unwrap()))
        .collect();
    let opts = FillOptions {
        parents: Some(parents),
        ..FillOptions::default()
    };
    let without = fill(Method::Pca, &sub(&truth), &sub_mask, &opts).unwrap();
    assert_eq!(bits(&sub(&with_hidden)), bits(&without.positions));
    let parent = CMU_PARENTS[lfingers].unwrap();
    for f in 0..truth.frames {
        assert_eq!(with_hidden.get(f, lfingers), with_hidden.get(f, parent));
    }
}
