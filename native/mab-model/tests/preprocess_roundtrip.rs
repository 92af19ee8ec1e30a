//! The preprocessing (height, facing frame, normalisation) and its inverse, on synthetic
//! clips whose true frames are known.

use mab_model::preprocess::{
    bone_lengths, chain_height, clip_transform, forward, inverse, ClipTransform, Encoder, Layout,
    Normalisation, Prior,
};
use mab_motion::masks::{CMU_JOINTS, CMU_PARENTS};
use mab_motion::{Mask, Positions};

fn names() -> Vec<String> {
    CMU_JOINTS.iter().map(|s| s.to_string()).collect()
}

/// A rest pose of the 31 CMU points in the body's own frame (x from the left to the right
/// shoulder, y up), root at the origin; bone directions vary per point so no two coincide.
fn rest_pose() -> Vec<[f64; 3]> {
    let mut pose = vec![[0.0; 3]; 31];
    for j in 1..31 {
        let p = CMU_PARENTS[j].unwrap();
        let k = j as f64;
        let mut off = [
            0.03 * (k * 1.3).sin(),
            -0.12 - 0.01 * (k * 0.7).cos(),
            0.02 * (k * 2.1).cos(),
        ];
        // Spine and head go up; the shoulders sit left and right of the thorax.
        if (11..=16).contains(&j) {
            off[1] = 0.1 + 0.005 * k;
        }
        if j == 17 {
            off = [-0.18, 0.02, 0.01];
        }
        if j == 24 {
            off = [0.18, 0.02, 0.01];
        }
        for a in 0..3 {
            pose[j][a] = pose[p][a] + off[a];
        }
    }
    pose
}

/// World positions: the rest pose scaled by `size`, turned by `heading(t)` about y and carried
/// by `root(t)`.
fn clip(
    frames: usize,
    size: f64,
    heading: impl Fn(f64) -> f64,
    root: impl Fn(f64) -> [f64; 3],
) -> Positions {
    let pose = rest_pose();
    let mut out = Positions::zeros(frames, 31);
    for f in 0..frames {
        let t = f as f64;
        let (c, s) = (heading(t).cos(), heading(t).sin());
        let r = root(t);
        for (j, q) in pose.iter().enumerate() {
            let q = [q[0] * size, q[1] * size, q[2] * size];
            // world = r + R_y(θ) q, with R_y(θ) x = (cos θ, 0, −sin θ).
            let w = [
                r[0] + c * q[0] + s * q[2],
                r[1] + q[1],
                r[2] - s * q[0] + c * q[2],
            ];
            let i = (f * 31 + j) * 3;
            out.data[i..i + 3].copy_from_slice(&w);
        }
    }
    out
}

fn training_norm() -> (Layout, Normalisation) {
    let layout = Layout::cmu();
    let a = clip(50, 1.0, |t| 0.1 * t, |t| [0.01 * t, 1.0, 0.0]);
    let b = clip(40, 1.1, |t| -0.05 * t, |t| [0.0, 0.9, 0.02 * t]);
    let norm = Normalisation::from_training(&layout, &names(), &[&a, &b]).unwrap();
    (layout, norm)
}

#[test]
fn inverse_undoes_forward_with_missing_root_and_shoulder() {
    let (layout, norm) = training_norm();
    let x = clip(
        120,
        0.93,
        |t| 0.4 + 0.07 * t + 0.3 * (0.1 * t).sin(),
        |t| {
            [
                0.5 + 0.02 * t,
                0.95 + 0.01 * (0.2 * t).sin(),
                -0.3 * (0.05 * t).cos(),
            ]
        },
    );
    let mut mask = Mask::all_observed(120, 31);
    for f in 10..40 {
        mask.set(f, 0, false);
        mask.set(f, 5, false);
    }
    for f in 0..25 {
        mask.set(f, 17, false);
    }
    for f in 60..90 {
        mask.set(f, 24, false);
    }
    // Garbage under the mask must not matter.
    let mut garbage = x.clone();
    for f in 10..40 {
        garbage.data[(f * 31) * 3] = f64::NAN;
    }
    let tf = clip_transform(&layout, &norm, &garbage, &mask).unwrap();
    assert_eq!(tf.root_filled, 30);
    assert_eq!(tf.heading_filled, 25 + 30);
    let n = forward(&norm, &tf, &x);
    let back = inverse(&norm, &tf, &n);
    for (i, (a, b)) in x.data.iter().zip(&back.data).enumerate() {
        assert!((a - b).abs() < 1e-9, "entry {i}: {a} vs {b}");
    }
}

#[test]
fn facing_frame_recovers_the_body_frame() {
    let (layout, norm) = training_norm();
    let pose = rest_pose();
    // Heading crosses ±π while the left shoulder is missing: unwrapped interpolation of a
    // linear heading and a linear root track is exact.
    let heading = |t: f64| 2.9 + 0.02 * t;
    let root = |t: f64| [0.3 - 0.01 * t, 1.0, 0.2 + 0.005 * t];
    let size = 1.07;
    let x = clip(100, size, heading, root);
    let mut mask = Mask::all_observed(100, 31);
    for f in 5..60 {
        mask.set(f, 17, false);
    }
    for f in 70..95 {
        mask.set(f, 0, false);
    }
    let tf = clip_transform(&layout, &norm, &x, &mask).unwrap();
    let s = tf.scale;
    // Uniform height: the scaled clip has the reference height.
    let h = chain_height(
        &layout,
        &bone_lengths(&layout, &x, &Mask::all_observed(100, 31)),
        None,
    )
    .unwrap();
    assert!((h * s - norm.reference_height).abs() < 1e-12);
    for f in 0..100 {
        let r = root(f as f64);
        for (got, want) in tf.root[f].iter().zip(r) {
            assert!((got - want).abs() < 1e-9, "root frame {f}");
        }
        for (j, q) in pose.iter().enumerate() {
            let i = (f * 31 + j) * 3;
            let local = tf.to_local(f, [x.data[i], x.data[i + 1], x.data[i + 2]]);
            for a in 0..3 {
                assert!(
                    (local[a] - s * size * q[a]).abs() < 1e-9,
                    "frame {f} point {j} axis {a}"
                );
            }
        }
    }
}

#[test]
fn actor_size_does_not_change_the_local_pose() {
    let (layout, norm) = training_norm();
    let small = clip(30, 0.8, |t| 0.05 * t, |t| [t * 0.01, 0.8, 0.0]);
    let big = clip(30, 1.25, |t| 0.05 * t, |t| [t * 0.01, 1.25, 0.0]);
    let all = Mask::all_observed(30, 31);
    let a = forward(
        &norm,
        &clip_transform(&layout, &norm, &small, &all).unwrap(),
        &small,
    );
    let b = forward(
        &norm,
        &clip_transform(&layout, &norm, &big, &all).unwrap(),
        &big,
    );
    for (x, y) in a.data.iter().zip(&b.data) {
        assert!((x - y).abs() < 1e-9);
    }
}

#[test]
fn training_data_lies_in_unit_range_and_json_round_trips() {
    let layout = Layout::cmu();
    let mut a = clip(50, 1.0, |t| 0.1 * t, |t| [0.01 * t, 1.0, 0.0]);
    let b = clip(40, 1.1, |t| -0.05 * t + 1.0, |t| [0.0, 0.9, 0.02 * t]);
    // The hands move, so their coordinates spread.
    for f in 0..50 {
        for j in [21, 28] {
            let i = (f * 31 + j) * 3;
            a.data[i + 1] += 0.2 * (0.3 * f as f64).sin();
        }
    }
    let norm = Normalisation::from_training(&layout, &names(), &[&a, &b]).unwrap();
    let all = Mask::all_observed(50, 31);
    let tf = clip_transform(&layout, &norm, &a, &all).unwrap();
    let n = forward(&norm, &tf, &a);
    assert!(n.data.iter().all(|v| v.abs() <= 1.0 + 1e-12));
    // Some coordinate reaches the edge of the range.
    assert!(n.data.iter().any(|v| (v.abs() - 1.0).abs() < 1e-9));
    let back = Normalisation::from_json(&norm.to_json()).unwrap();
    assert_eq!(back, norm);
    assert_eq!(back.layout(&names(), &CMU_PARENTS).unwrap(), layout);
    assert_eq!(
        norm.shoulders,
        ["lclavicle".to_string(), "rclavicle".to_string()]
    );
}

#[test]
fn height_bone_never_observed_comes_from_the_reference() {
    let (layout, norm) = training_norm();
    let x = clip(30, 1.2, |t| 0.05 * t, |_| [0.0, 1.0, 0.0]);
    let mut mask = Mask::all_observed(30, 31);
    for f in 0..30 {
        mask.set(f, 16, false); // head: the last spine bone is never seen
    }
    let full = clip_transform(&layout, &norm, &x, &Mask::all_observed(30, 31)).unwrap();
    let part = clip_transform(&layout, &norm, &x, &mask).unwrap();
    // The reference poses share proportions with this one, so the estimate is close.
    assert!(
        (part.scale / full.scale - 1.0).abs() < 0.05,
        "{} vs {}",
        part.scale,
        full.scale
    );
}

#[test]
fn nothing_observed_is_an_error() {
    let (layout, norm) = training_norm();
    let x = clip(5, 1.0, |_| 0.0, |_| [0.0; 3]);
    let none = Mask::from_vec(5, 31, vec![false; 5 * 31]).unwrap();
    assert!(clip_transform(&layout, &norm, &x, &none).is_err());
    assert!(ClipTransform::from_observed(&layout, &x, &none, 1.0).is_err());
}

#[test]
fn encoder_zeroes_or_interpolates_missing_entries() {
    let (layout, mut norm) = training_norm();
    let x = clip(40, 1.0, |t| 0.02 * t, |t| [0.01 * t, 1.0, 0.0]);
    let mut mask = Mask::all_observed(40, 31);
    for f in 10..20 {
        mask.set(f, 21, false); // a gap inside the clip
    }
    for f in 30..40 {
        mask.set(f, 5, false); // a gap to the end: held
    }
    let tf = clip_transform(&layout, &norm, &x, &mask).unwrap();
    let n = forward(&norm, &tf, &x);
    let (mut xs, mut ms) = (vec![0f32; 93], vec![0f32; 93]);
    Encoder::new(&norm, &tf, &x, &mask).encode_frame(15, &mut xs, &mut ms);
    assert_eq!(&xs[63..66], &[0.0, 0.0, 0.0]);
    assert_eq!(&ms[63..66], &[0.0, 0.0, 0.0]);
    assert_eq!(ms[0], 1.0);
    assert_eq!(xs[0], n.data[15 * 93] as f32);

    norm.prior = Prior::Linear;
    let enc = Encoder::new(&norm, &tf, &x, &mask);
    enc.encode_frame(15, &mut xs, &mut ms);
    // Frames 9 and 20 bound the gap; 15 is 6/11 of the way.
    for a in 0..3 {
        let (p, q) = (n.data[9 * 93 + 63 + a], n.data[20 * 93 + 63 + a]);
        let want = p + (q - p) * 6.0 / 11.0;
        assert!(
            (xs[63 + a] as f64 - want).abs() < 1e-6,
            "{} vs {want}",
            xs[63 + a]
        );
        assert_eq!(ms[63 + a], 0.0);
    }
    enc.encode_frame(35, &mut xs, &mut ms);
    for a in 0..3 {
        assert!((xs[15 + a] as f64 - n.data[29 * 93 + 15 + a]).abs() < 1e-6);
    }
}
