//! Forward and inverse kinematics: hand-computed cases on small skeletons, then real data.

use glam::{DQuat, DVec3};
use mab_motion::kinematics::{
    clip_from_poses, forward, forward_pose, forward_poses, interpolate_reference, inverse,
    inverse_within_dofs, joint_origins, known_joints, pose_from_frame, pose_to_frame,
    poses_from_clip, repair_poses, rest_point_lengths, Pose,
};
use mab_motion::rotation::compose_inner_first;
use mab_motion::{Axis, Channel, Clip, Joint, Mask, Positions, Skeleton, SourceFormat};

// ---------------------------------------------------------------------------------------------
// Small skeletons built by hand

fn joint(name: &str, parent: Option<usize>, offset: [f64; 3], channels: &[Channel]) -> Joint {
    Joint {
        name: name.into(),
        parent,
        offset: DVec3::from_array(offset),
        axis: DQuat::IDENTITY,
        channels: channels.to_vec(),
        end: None,
    }
}

const POS: [Channel; 3] = [
    Channel::Translation(Axis::X),
    Channel::Translation(Axis::Y),
    Channel::Translation(Axis::Z),
];
const ZXY: [Channel; 3] = [
    Channel::Rotation(Axis::Z),
    Channel::Rotation(Axis::X),
    Channel::Rotation(Axis::Y),
];
const XYZ: [Channel; 3] = [
    Channel::Rotation(Axis::X),
    Channel::Rotation(Axis::Y),
    Channel::Rotation(Axis::Z),
];

/// A BVH root at the origin with six channels: position, then a ZXY rotation.
fn bvh_root() -> Joint {
    let channels: Vec<Channel> = POS.iter().chain(ZXY.iter()).copied().collect();
    joint("Root", None, [0.0, 0.0, 0.0], &channels)
}

/// `j` with an End Site at `end` from its origin.
fn with_end(mut j: Joint, end: [f64; 3]) -> Joint {
    j.end = Some(DVec3::from(end));
    j
}

fn bvh_skeleton(joints: Vec<Joint>) -> Skeleton {
    Skeleton {
        name: "hand".into(),
        joints,
        metres_per_unit: 1.0,
        angles_in_degrees: true,
        source: SourceFormat::Bvh,
    }
}

fn assert_points(got: &[DVec3], want: &[[f64; 3]]) {
    assert_eq!(got.len(), want.len(), "{got:?}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            g.distance(DVec3::from_array(*w)) < 1e-12,
            "point {i}: got {g:?}, want {w:?}"
        );
    }
}

/// Root (6 channels, ZXY), A at (0,1,0), B at (0,1,0) with an End Site (1,0,0).
fn bvh_chain() -> Skeleton {
    bvh_skeleton(vec![
        bvh_root(),
        joint("A", Some(0), [0.0, 1.0, 0.0], &ZXY),
        with_end(joint("B", Some(1), [0.0, 1.0, 0.0], &ZXY), [1.0, 0.0, 0.0]),
    ])
}

#[test]
fn bvh_chain_with_right_angles() {
    let skel = bvh_chain();
    // Root at (1,2,3), turned Rz(90°) (x→y, y→−x); A turned Rx(90°) (y→z, z→−y).
    let frame = [1.0, 2.0, 3.0, 90.0, 0.0, 0.0, 0.0, 90.0, 0.0, 0.0, 0.0, 0.0];
    let pose = pose_from_frame(&skel, &frame).unwrap();
    let got = forward_pose(&skel, &pose).unwrap();
    // A    = (1,2,3) + Rz·(0,1,0)          = (1,2,3) + (−1,0,0) = (0,2,3)
    // B    = A + Rz·Rx·(0,1,0) = A + Rz·(0,0,1) = (0,2,4)
    // Bend = B + Rz·Rx·(1,0,0) = B + Rz·(1,0,0) = (0,3,4)
    assert_points(
        &got,
        &[
            [1.0, 2.0, 3.0],
            [0.0, 2.0, 3.0],
            [0.0, 2.0, 4.0],
            [0.0, 3.0, 4.0],
        ],
    );
    // Joint origins leave out the End Site.
    let origins = joint_origins(&skel, &pose).unwrap();
    assert_points(
        &origins,
        &[[1.0, 2.0, 3.0], [0.0, 2.0, 3.0], [0.0, 2.0, 4.0]],
    );
    // Units: the same skeleton in centimetres answers in metres.
    let mut cm = skel.clone();
    cm.metres_per_unit = 0.01;
    let got = forward_pose(&cm, &pose).unwrap();
    assert!((got[3] - DVec3::new(0.0, 0.03, 0.04)).length() < 1e-14);
}

#[test]
fn bvh_channel_order_is_outer_first() {
    let mut zxy = joint("Root", None, [0.0, 0.0, 0.0], &ZXY);
    zxy.end = Some(DVec3::Z);
    let mut xyz = zxy.clone();
    xyz.channels = XYZ.to_vec();
    // Both turn 90° about Z and 90° about X; only the order differs.
    // ZXY: Rz·Rx·(0,0,1) = Rz·(0,−1,0) = (1,0,0).
    let skel = bvh_skeleton(vec![zxy]);
    let p = forward_pose(&skel, &pose_from_frame(&skel, &[90.0, 90.0, 0.0]).unwrap()).unwrap();
    assert_points(&p, &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
    // XYZ: Rx·Ry·Rz·(0,0,1) = Rx·(0,0,1) = (0,−1,0).
    let skel = bvh_skeleton(vec![xyz]);
    let p = forward_pose(&skel, &pose_from_frame(&skel, &[90.0, 0.0, 90.0]).unwrap()).unwrap();
    assert_points(&p, &[[0.0, 0.0, 0.0], [0.0, -1.0, 0.0]]);
}

/// ASF root plus bone `b` (axis 0 0 90 XYZ = Rz(90°), direction x, length 2, dof rx) and
/// bone `c` on its end (axis identity, direction y, length 1, dof rx rz).
fn asf_chain() -> Skeleton {
    let root_channels: Vec<Channel> = POS
        .iter()
        .chain(
            [
                Channel::Rotation(Axis::X),
                Channel::Rotation(Axis::Y),
                Channel::Rotation(Axis::Z),
            ]
            .iter(),
        )
        .copied()
        .collect();
    let mut b = joint("b", Some(0), [0.0, 0.0, 0.0], &[Channel::Rotation(Axis::X)]);
    b.axis = compose_inner_first(
        &[Axis::X, Axis::Y, Axis::Z],
        &[0.0, 0.0, 90f64.to_radians()],
    );
    b.end = Some(DVec3::new(2.0, 0.0, 0.0));
    let mut c = joint(
        "c",
        Some(1),
        [2.0, 0.0, 0.0],
        &[Channel::Rotation(Axis::X), Channel::Rotation(Axis::Z)],
    );
    c.end = Some(DVec3::new(0.0, 1.0, 0.0));
    Skeleton {
        name: "hand-asf".into(),
        joints: vec![joint("root", None, [0.0, 0.0, 0.0], &root_channels), b, c],
        metres_per_unit: 0.0254 / 0.45,
        angles_in_degrees: true,
        source: SourceFormat::Asf,
    }
}

#[test]
fn asf_axis_conjugation_and_inner_first_dofs() {
    let skel = asf_chain();
    let m = skel.metres_per_unit;
    // b: rx = 90° about the bone's own x, which its axis Rz(90°) turns onto world y:
    // local = C·Rx(90°)·C⁻¹ = Ry(90°) (z→x, x→−z); b's end = Ry·(2,0,0) = (0,0,−2).
    // (Without the conjugation it would stay at (2,0,0).)
    let frame = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 90.0, 0.0, 0.0];
    let p = forward_pose(&skel, &pose_from_frame(&skel, &frame).unwrap()).unwrap();
    let want = [[0.0, 0.0, 0.0], [0.0, 0.0, -2.0], [0.0, 1.0, -2.0]];
    for (g, w) in p.iter().zip(want) {
        assert!(
            g.distance(DVec3::from_array(w) * m) < 1e-12,
            "{g:?} vs {w:?}"
        );
    }
    // c: dof rx rz = (90°, 90°) applies rx first: Rz·Rx·(0,1,0) = Rz·(0,0,1) = (0,0,1);
    // then b's Ry(90°) turns it to (1,0,0): c's end = (0,0,−2) + (1,0,0).
    let frame = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 90.0, 90.0, 90.0];
    let p = forward_pose(&skel, &pose_from_frame(&skel, &frame).unwrap()).unwrap();
    assert!(
        p[2].distance(DVec3::new(1.0, 0.0, -2.0) * m) < 1e-12,
        "{:?}",
        p[2]
    );
    // Root translation (AMC values are the root's position) and rotation rx ry rz = Rz·Ry·Rx:
    // rz = 90° alone turns b's end (0,0,−2) to itself, so use ry = 90°: Ry·(0,0,−2) = (−2,0,0).
    let frame = [1.0, 2.0, 3.0, 0.0, 90.0, 0.0, 90.0, 0.0, 0.0];
    let p = forward_pose(&skel, &pose_from_frame(&skel, &frame).unwrap()).unwrap();
    assert!(p[0].distance(DVec3::new(1.0, 2.0, 3.0) * m) < 1e-12);
    assert!(
        p[1].distance(DVec3::new(-1.0, 2.0, 3.0) * m) < 1e-12,
        "{:?}",
        p[1]
    );
    // Rest lengths are the bone lengths.
    let lengths = rest_point_lengths(&skel).unwrap();
    assert!((lengths[1] - 2.0 * m).abs() < 1e-15 && (lengths[2] - m).abs() < 1e-15);
    assert_eq!(lengths[0], 0.0);
}

#[test]
fn pose_to_frame_round_trips_three_axis_joints_exactly() {
    let skel = bvh_chain();
    let frame = [
        0.5, -1.0, 2.0, 10.0, -35.0, 170.0, -80.0, 20.0, 45.0, 5.0, 60.0, -120.0,
    ];
    let pose = pose_from_frame(&skel, &frame).unwrap();
    let back = pose_to_frame(&skel, &pose).unwrap();
    let again = pose_from_frame(&skel, &back).unwrap();
    let (p, q) = (
        forward_pose(&skel, &pose).unwrap(),
        forward_pose(&skel, &again).unwrap(),
    );
    for (a, b) in p.iter().zip(&q) {
        assert!(a.distance(*b) < 1e-12);
    }
    for (a, b) in pose.rotations.iter().zip(&again.rotations) {
        assert!(a.dot(*b).abs() > 1.0 - 1e-12);
    }
    assert_eq!(&back[..3], &frame[..3]);
}

#[test]
fn pose_to_frame_finds_the_nearest_one_axis_rotation() {
    let skel = asf_chain();
    let mut pose = Pose::rest(&skel);
    // b can only turn about its x (world y after its axis); ask for a turn that also tilts.
    let wanted = DQuat::from_rotation_y(0.7) * DQuat::from_rotation_x(0.2);
    pose.rotations[1] = wanted;
    let frame = pose_to_frame(&skel, &pose).unwrap();
    let got = pose_from_frame(&skel, &frame).unwrap().rotations[1];
    let best = got.dot(wanted).abs();
    for i in 0..3600 {
        let a = (i as f64 / 10.0).to_radians();
        let d = DQuat::from_rotation_y(a).dot(wanted).abs();
        assert!(d <= best + 1e-12, "{a}: {d} beats {best}");
    }
    assert!(
        (frame[6] - 0.7f64.to_degrees()).abs() < 1e-9,
        "{}",
        frame[6]
    );
}

#[test]
fn non_root_translation_channels_replace_the_offset() {
    let channels: Vec<Channel> = POS.iter().chain(ZXY.iter()).copied().collect();
    let mut a = joint("A", Some(0), [0.0, 5.0, 0.0], &channels);
    a.end = Some(DVec3::X);
    let skel = bvh_skeleton(vec![joint("Root", None, [0.0, 0.0, 0.0], &channels), a]);
    let frame = [0.0; 6]
        .iter()
        .chain(&[0.0, 5.0, 0.0, 0.0, 0.0, 0.0])
        .copied()
        .collect::<Vec<_>>();
    let p = forward_pose(&skel, &pose_from_frame(&skel, &frame).unwrap()).unwrap();
    assert_points(&p, &[[0.0, 0.0, 0.0], [0.0, 5.0, 0.0], [1.0, 5.0, 0.0]]);
    let pose = pose_from_frame(
        &skel,
        &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0],
    )
    .unwrap();
    assert_eq!(pose.offsets[1], DVec3::new(1.0, 2.0, 3.0));
    assert_eq!(pose_to_frame(&skel, &pose).unwrap()[6..9], [1.0, 2.0, 3.0]);
}

#[test]
fn shape_errors_instead_of_panics() {
    let skel = bvh_chain();
    assert!(pose_from_frame(&skel, &[0.0; 3]).is_err());
    let clip = Clip {
        frames: 2,
        channels: 5,
        fps: 120.0,
        data: vec![0.0; 10],
    };
    let err = forward(&skel, &clip).unwrap_err().to_string();
    assert!(err.contains("channels"), "{err}");
    let mut pose = Pose::rest(&skel);
    pose.rotations.pop();
    assert!(forward_pose(&skel, &pose).is_err());
    let targets = Positions::zeros(2, 3);
    assert!(inverse(&skel, &targets, &[Pose::rest(&skel), Pose::rest(&skel)]).is_err());
    let mut targets = Positions::zeros(1, 4);
    targets.data[5] = f64::NAN;
    let err = inverse(&skel, &targets, &[Pose::rest(&skel)])
        .unwrap_err()
        .to_string();
    assert!(err.contains("\"A\"") && err.contains("frame 0"), "{err}");
}

/// A 4-joint chain with a branch: root with two children (so its rotation is fixed by two
/// directions), one of which has a child.
fn branching() -> Skeleton {
    bvh_skeleton(vec![
        bvh_root(),
        joint("U", Some(0), [1.0, 0.0, 0.0], &ZXY),
        with_end(joint("L", Some(1), [0.0, -2.0, 0.0], &ZXY), [0.0, 0.0, 1.0]),
        with_end(
            joint("R", Some(0), [-1.0, 0.0, 0.5], &ZXY),
            [0.0, -3.0, 0.0],
        ),
    ])
}

#[test]
fn inverse_reproduces_hand_built_poses() {
    let skel = branching();
    let frames = [
        [
            0.1, 0.9, -0.3, 30.0, -20.0, 75.0, 10.0, 80.0, -40.0, 5.0, -60.0, 33.0, 120.0, 15.0,
            -9.0,
        ],
        [
            -2.0, 1.0, 0.5, -170.0, 85.0, 3.0, 90.0, 90.0, 90.0, -45.0, 10.0, 0.0, 0.0, 0.0, 179.0,
        ],
    ];
    let truth: Vec<Pose> = frames
        .iter()
        .map(|f| pose_from_frame(&skel, f).unwrap())
        .collect();
    let targets = forward_poses(&skel, &truth).unwrap();
    // A reference that is wrong everywhere still meets every target, because each joint is
    // pinned by a bone (the root by two).
    let wrong = vec![Pose::rest(&skel); 2];
    let solved = inverse(&skel, &targets, &wrong).unwrap();
    let again = forward_poses(&skel, &solved).unwrap();
    let err = max_distance(&targets, &again);
    assert!(err < 1e-9, "max error {err}");
    // The root's rotation is fully determined by its two children, whatever the reference.
    for (s, t) in solved.iter().zip(&truth) {
        assert!(s.rotations[0].dot(t.rotations[0]).abs() > 1.0 - 1e-12);
    }
    // With the true poses as reference, the true rotations come back.
    let solved = inverse(&skel, &targets, &truth).unwrap();
    for (s, t) in solved.iter().zip(&truth) {
        for (a, b) in s.rotations.iter().zip(&t.rotations) {
            assert!(a.dot(*b).abs() > 1.0 - 1e-12, "{a:?} vs {b:?}");
        }
    }
}

#[test]
fn inverse_turns_a_single_bone_by_the_smallest_rotation() {
    // Root + one bone: the bone has one direction, so the twist about it comes from the
    // reference, and the turn is the shortest arc.
    let mut a = joint("A", Some(0), [0.0, 0.0, 0.0], &ZXY);
    a.end = Some(DVec3::new(0.0, 2.0, 0.0));
    let skel = bvh_skeleton(vec![joint("Root", None, [0.0, 0.0, 0.0], &POS), a]);
    // Reference: A twisted 30° about its own bone (y). Target: the end at (2,0,0), a 90° swing
    // about −z from (0,2,0). Expected local rotation: Rz(−90°)·Ry(30°).
    let mut reference = Pose::rest(&skel);
    reference.rotations[1] = DQuat::from_rotation_y(30f64.to_radians());
    let targets =
        Positions::from_vec(1, 3, vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0]).unwrap();
    let solved = inverse(&skel, &targets, &[reference]).unwrap();
    let want =
        DQuat::from_rotation_z(-90f64.to_radians()) * DQuat::from_rotation_y(30f64.to_radians());
    assert!(
        solved[0].rotations[1].dot(want).abs() > 1.0 - 1e-12,
        "{:?}",
        solved[0].rotations[1]
    );
}

#[test]
fn coincident_joints_give_no_nan() {
    // cgspeed-style: joints on top of their parents and zero End Sites.
    let mut tip = joint("Tip", Some(2), [0.0, 0.0, 0.0], &ZXY);
    tip.end = Some(DVec3::ZERO);
    let skel = bvh_skeleton(vec![
        bvh_root(),
        joint("Same", Some(0), [0.0, 0.0, 0.0], &ZXY),
        joint("Arm", Some(1), [0.0, 3.0, 0.0], &ZXY),
        tip,
    ]);
    let truth = pose_from_frame(
        &skel,
        &[
            1.0, 2.0, 3.0, 10.0, 20.0, 30.0, 40.0, -50.0, 60.0, 0.0, 0.0, 0.0, 7.0, 8.0, 9.0,
        ],
    )
    .unwrap();
    let targets = forward_poses(&skel, std::slice::from_ref(&truth)).unwrap();
    let solved = inverse(&skel, &targets, &[Pose::rest(&skel)]).unwrap();
    for q in &solved[0].rotations {
        assert!(q.is_finite() && q.is_normalized(), "{q:?}");
    }
    let again = forward_poses(&skel, &solved).unwrap();
    assert!(again.data.iter().all(|v| v.is_finite()));
    assert!(max_distance(&targets, &again) < 1e-9);
    let frame = pose_to_frame(&skel, &solved[0]).unwrap();
    assert!(frame.iter().all(|v| v.is_finite()));
    let lengths = rest_point_lengths(&skel).unwrap();
    assert_eq!(lengths, vec![0.0, 0.0, 3.0, 0.0, 0.0]);
}

#[test]
fn interpolated_reference_slerps_across_a_gap() {
    let skel = branching();
    let turn = |deg: f64| {
        let mut p = Pose::rest(&skel);
        p.rotations[1] = DQuat::from_rotation_z(deg.to_radians());
        p.root_translation = DVec3::new(deg, 0.0, 0.0);
        p
    };
    // Frames 0..5; joint U unknown in frames 1..=3 (known 0° at 0, 80° at 4); the root unknown
    // in frame 4 only (it holds frame 3's value, the last known one).
    let poses = vec![turn(0.0), turn(999.0), turn(999.0), turn(999.0), turn(80.0)];
    let mut known = Mask::all_observed(5, 4);
    for f in 1..=3 {
        known.set(f, 1, false);
    }
    known.set(4, 0, false);
    let got = interpolate_reference(&poses, &known).unwrap();
    for (f, want) in [(1, 20.0), (2, 40.0), (3, 60.0)] {
        let q = got[f].rotations[1];
        let w = DQuat::from_rotation_z(f64::to_radians(want));
        assert!(q.dot(w).abs() > 1.0 - 1e-12, "frame {f}");
    }
    assert_eq!(got[4].root_translation.x, 999.0);
    assert_eq!(got[0], poses[0]);
    assert!(interpolate_reference(&poses, &Mask::all_observed(4, 4)).is_err());
}

#[test]
fn known_joints_follow_the_points_that_pin_them() {
    let skel = branching();
    // Points: 0 Root, 1 U, 2 L, 3 L_end, 4 R, 5 R_end.
    let mut observed = Mask::all_observed(2, 6);
    observed.set(1, 3, false); // L's end missing in frame 1 → L unknown there
    observed.set(0, 1, false); // U's origin missing in frame 0 → the root (pinned by U, R) unknown
    let known = known_joints(&skel, &observed).unwrap();
    assert!(!known.observed(1, 2) && known.observed(1, 1) && known.observed(1, 0));
    assert!(!known.observed(0, 0) && known.observed(0, 1) && known.observed(0, 2));
}

#[test]
fn repair_poses_keeps_untouched_joints_and_meets_filled_points() {
    let skel = branching();
    let n = 9;
    let truth: Vec<Pose> = (0..n)
        .map(|f| {
            let t = f as f64;
            let frame = [
                t * 0.1,
                1.0,
                0.0,
                5.0 * t,
                2.0 * t,
                -3.0 * t,
                10.0 + t,
                20.0,
                3.0 * t,
                -5.0 * t,
                40.0,
                2.0,
                7.0,
                t,
                0.0,
            ];
            pose_from_frame(&skel, &frame).unwrap()
        })
        .collect();
    let positions = forward_poses(&skel, &truth).unwrap();
    // L's end (point 3) missing in frames 3..=5; the original L rotations there are garbage.
    let mut observed = Mask::all_observed(n, 6);
    let mut original = truth.clone();
    for (f, pose) in original.iter_mut().enumerate().take(6).skip(3) {
        observed.set(f, 3, false);
        pose.rotations[2] = DQuat::from_rotation_x(2.0);
    }
    let repaired = repair_poses(&skel, &positions, &original, &observed).unwrap();
    let again = forward_poses(&skel, &repaired).unwrap();
    assert!(max_distance(&positions, &again) < 1e-9);
    for f in 0..n {
        for j in 0..4 {
            if (3..=5).contains(&f) && j == 2 {
                // Solved: not the garbage, and twist interpolated from frames 2 and 6.
                assert!(repaired[f].rotations[j].dot(original[f].rotations[j]).abs() < 0.99);
            } else {
                assert_eq!(
                    repaired[f].rotations[j], original[f].rotations[j],
                    "{f} {j}"
                );
            }
        }
    }
}

#[test]
fn clip_from_poses_keeps_angles_continuous() {
    let skel = bvh_chain();
    // Root spinning about y past ±180°: the written angles must keep increasing.
    let poses: Vec<Pose> = (0..40)
        .map(|f| {
            let mut p = Pose::rest(&skel);
            p.rotations[0] = DQuat::from_rotation_y((10.0 * f as f64).to_radians());
            p
        })
        .collect();
    let clip = clip_from_poses(&skel, &poses, 30.0).unwrap();
    for f in 1..clip.frames {
        let (a, b) = (clip.frame(f - 1)[5], clip.frame(f)[5]);
        assert!((b - a - 10.0).abs() < 1e-9, "frame {f}: {a} → {b}");
    }
    let back = poses_from_clip(&skel, &clip).unwrap();
    for (a, b) in back.iter().zip(&poses) {
        assert!(a.rotations[0].dot(b.rotations[0]).abs() > 1.0 - 1e-12);
    }
}

fn max_distance(a: &Positions, b: &Positions) -> f64 {
    assert_eq!((a.frames, a.points), (b.frames, b.points));
    (0..a.frames)
        .flat_map(|f| (0..a.points).map(move |p| (f, p)))
        .map(|(f, p)| {
            let d = a.get(f, p).distance(b.get(f, p));
            // `f64::max` would pass over a NaN.
            assert!(
                d.is_finite(),
                "frame {f} point {p}: {:?} vs {:?}",
                a.get(f, p),
                b.get(f, p)
            );
            d
        })
        .fold(0.0, f64::max)
}

// ---------------------------------------------------------------------------------------------
// Real data: the CMU clips and the BVH files of the shared data folder

use common::{data_dir, files_with, CMU_ORDER};
use mab_motion::{amc, asf, bvh, PointKind};
use std::path::Path;

mod common;

fn cmu_clip(dir: &Path, name: &str) -> (Skeleton, Clip) {
    let subject = name.split('_').next().unwrap();
    let base = dir.join("cmu/subjects").join(subject);
    let skel = asf::read_asf(&base.join(format!("{subject}.asf"))).unwrap();
    let clip = amc::read_amc(&base.join(format!("{name}.amc")), &skel).unwrap();
    (skel, clip.without_blank_frames())
}

/// Largest `| ‖p − parent‖ − rest length |` over every frame and point, metres, leaving out
/// points whose joint moves its own origin (non-root translation channels).
fn worst_length_drift(skel: &Skeleton, positions: &Positions) -> (f64, String) {
    let rest = rest_point_lengths(skel).unwrap();
    let points = skel.points();
    let mut worst = (0.0, String::new());
    for (i, p) in points.iter().enumerate() {
        let Some(parent) = p.parent else { continue };
        let moves = skel.joints[p.joint].parent.is_some()
            && p.kind == PointKind::Origin
            && skel.joints[p.joint]
                .channels
                .iter()
                .any(|c| matches!(c, Channel::Translation(_)));
        if moves {
            continue;
        }
        for f in 0..positions.frames {
            let d = (positions.get(f, i).distance(positions.get(f, parent)) - rest[i]).abs();
            assert!(d.is_finite(), "point {:?} frame {f} is not finite", p.name);
            if d > worst.0 {
                worst = (d, format!("point {:?} frame {f}", p.name));
            }
        }
    }
    worst
}

#[test]
fn bone_lengths_hold_in_every_frame_of_every_file() {
    let Some(dir) = data_dir() else { return };
    let mut worst = (0.0, String::new());
    let mut files = 0;
    let mut frames = 0;
    for asf_path in files_with(&dir.join("cmu/subjects"), "asf") {
        let skel = asf::read_asf(&asf_path).unwrap();
        for amc_path in files_with(asf_path.parent().unwrap(), "amc") {
            let clip = amc::read_amc(&amc_path, &skel).unwrap();
            let positions = forward(&skel, &clip).unwrap();
            assert_eq!(positions.points, 31);
            let (d, at) = worst_length_drift(&skel, &positions);
            if d > worst.0 {
                worst = (d, format!("{}: {at}", amc_path.display()));
            }
            files += 1;
            frames += clip.frames;
        }
    }
    assert_eq!(files, 171);
    eprintln!(
        "AMC: {files} clips, {frames} frames, worst bone length drift {:.3e} m ({})",
        worst.0, worst.1
    );
    assert!(worst.0 < 1e-6, "{worst:?}");
    let mut worst = (0.0, String::new());
    let mut files = 0;
    for path in files_with(&dir.join("cmu/bvh"), "bvh")
        .into_iter()
        .chain(files_with(&dir.join("foreign"), "bvh"))
    {
        let (skel, clip) = bvh::read_bvh(&path).unwrap();
        let positions = forward(&skel, &clip).unwrap();
        let (d, at) = worst_length_drift(&skel, &positions);
        if d > worst.0 {
            worst = (d, format!("{}: {at}", path.display()));
        }
        files += 1;
    }
    assert_eq!(files, 47 + 17);
    eprintln!(
        "BVH: {files} files, worst bone length drift {:.3e} m ({})",
        worst.0, worst.1
    );
    assert!(worst.0 < 1e-6, "{worst:?}");
}

/// For each point of `a`, the point of `b` nearest to it in frame 0.
fn match_points(a: &Positions, b: &Positions) -> Vec<usize> {
    (0..a.points)
        .map(|i| {
            (0..b.points)
                .min_by(|&x, &y| {
                    let dx = a.get(0, i).distance(b.get(0, x));
                    let dy = a.get(0, i).distance(b.get(0, y));
                    dx.total_cmp(&dy)
                })
                .unwrap()
        })
        .collect()
}

#[test]
fn amc_through_bvh_gives_the_same_points() {
    let Some(dir) = data_dir() else { return };
    let tmp = std::env::temp_dir().join(format!("mab-kin-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let mut worst: f64 = 0.0;
    for name in [
        "02_01", "09_10", "13_29", "16_15", "86_01", "131_04", "135_02",
    ] {
        let (skel, clip) = cmu_clip(&dir, name);
        let want = forward(&skel, &clip).unwrap();
        let (bskel, bclip) = bvh::from_asf(&skel, &clip).unwrap();
        let path = tmp.join(format!("{name}.bvh"));
        bvh::write_bvh_file(&path, &bskel, &bclip).unwrap();
        let (rskel, rclip) = bvh::read_bvh(&path).unwrap();
        assert!((rskel.metres_per_unit - skel.metres_per_unit).abs() < 1e-15);
        let got = forward(&rskel, &rclip).unwrap();
        let map = match_points(&want, &got);
        // The ASF bone end is the next BVH joint's origin or an End Site, never a point that
        // only happens to be near.
        let bpoints = rskel.points();
        for (i, &k) in map.iter().enumerate() {
            let p = &skel.points()[i];
            let q = &bpoints[k];
            let ok = match (p.kind, q.kind) {
                (PointKind::End, PointKind::End) => {
                    rskel.joints[q.joint].name == skel.joints[p.joint].name
                }
                (PointKind::End, PointKind::Origin) => {
                    rskel.joints[q.joint]
                        .parent
                        .map(|j| rskel.joints[j].name.as_str())
                        == Some(skel.joints[p.joint].name.as_str())
                }
                (PointKind::Origin, PointKind::Origin) => q.joint == 0 && p.joint == 0,
                _ => false,
            };
            assert!(
                ok,
                "{name}: ASF point {:?} matched BVH point {:?}",
                p.name, q.name
            );
        }
        for f in 0..want.frames {
            for (i, &k) in map.iter().enumerate() {
                let d = want.get(f, i).distance(got.get(f, k));
                worst = worst.max(d);
                assert!(d < 1e-4, "{name} frame {f} point {i}: {d} m");
            }
        }
    }
    std::fs::remove_dir_all(&tmp).ok();
    eprintln!("AMC vs from_asf → write_bvh → read_bvh: worst point distance {worst:.3e} m");
}

/// Marks frames `first..=last` unknown for every joint.
fn unknown_frames(frames: usize, joints: usize, first: usize, last: usize) -> Mask {
    let mut m = Mask::all_observed(frames, joints);
    for f in first..=last {
        for j in 0..joints {
            m.set(f, j, false);
        }
    }
    m
}

struct RoundTrip {
    true_reference: f64,
    interpolated: f64,
    interpolated_channels: f64,
    within_dofs: f64,
    within_dofs_channels: f64,
    seconds: f64,
}

/// FK → IK → FK with (a) the true poses as reference and (b) a reference slerped across a
/// 30-frame range from the frames 10 before and 10 after it. Worst point errors in metres.
fn ik_round_trip(skel: &Skeleton, clip: &Clip, what: &str) -> RoundTrip {
    let truth = poses_from_clip(skel, clip).unwrap();
    let targets = forward_poses(skel, &truth).unwrap();
    let solved = inverse(skel, &targets, &truth).unwrap();
    let a = max_distance(&targets, &forward_poses(skel, &solved).unwrap());
    // With the truth as reference, the truth comes back.
    for (f, (s, t)) in solved.iter().zip(&truth).enumerate() {
        for (j, (x, y)) in s.rotations.iter().zip(&t.rotations).enumerate() {
            assert!(
                x.dot(*y).abs() > 1.0 - 1e-9,
                "{what} frame {f} joint {j}: {x:?} vs {y:?}"
            );
        }
    }
    let start = clip.frames / 3;
    let (first, last) = (start, start + 29);
    assert!(last + 10 < clip.frames, "{what} is too short");
    let known = unknown_frames(clip.frames, skel.joints.len(), first - 9, last + 9);
    let reference = interpolate_reference(&truth, &known).unwrap();
    let range = targets.slice_frames(first, last + 1);
    let solved = inverse(skel, &range, &reference[first..=last]).unwrap();
    let b = max_distance(&range, &forward_poses(skel, &solved).unwrap());
    // Written back as channel values: exact for 3-axis joints, nearest for the others.
    let written = clip_from_poses(skel, &solved, clip.fps).unwrap();
    let c = max_distance(&range, &forward(skel, &written).unwrap());
    // Solved within each joint's channels instead: those write back exactly.
    let t = std::time::Instant::now();
    let solved = inverse_within_dofs(skel, &range, &reference[first..=last]).unwrap();
    let seconds = t.elapsed().as_secs_f64();
    let d = max_distance(&range, &forward_poses(skel, &solved).unwrap());
    let written = clip_from_poses(skel, &solved, clip.fps).unwrap();
    let e = max_distance(&range, &forward(skel, &written).unwrap());
    RoundTrip {
        true_reference: a,
        interpolated: b,
        interpolated_channels: c,
        within_dofs: d,
        within_dofs_channels: e,
        seconds,
    }
}

#[test]
fn inverse_kinematics_round_trips_real_clips() {
    let Some(dir) = data_dir() else { return };
    let mut worst = [0.0f64; 4];
    let mut clips: Vec<(String, Skeleton, Clip)> = ["02_01", "13_29", "14_04", "86_01", "135_02"]
        .iter()
        .map(|n| {
            let (s, c) = cmu_clip(&dir, n);
            (n.to_string(), s, c)
        })
        .collect();
    for name in ["08_01_1", "131_01", "39_05_2"] {
        let (s, c) = bvh::read_bvh(&dir.join("cmu/bvh").join(format!("{name}.bvh"))).unwrap();
        clips.push((name.to_string(), s, c));
    }
    for (name, skel, clip) in &clips {
        let r = ik_round_trip(skel, clip, name);
        eprintln!(
            "{name}: true reference {:.1e} m; interpolated reference {:.1e} m, its channels \
             {:.1e} m; within dofs {:.1e} m, its channels {:.1e} m ({:.2} s for 30 frames)",
            r.true_reference,
            r.interpolated,
            r.interpolated_channels,
            r.within_dofs,
            r.within_dofs_channels,
            r.seconds
        );
        assert!(r.true_reference < 1e-3, "{name}");
        assert!(r.interpolated < 1e-3, "{name}");
        // Solving within the channels must meet the targets and survive writing them.
        assert!(
            r.within_dofs < 1e-3 && r.within_dofs_channels < 1e-3,
            "{name}"
        );
        if skel.source == mab_motion::SourceFormat::Bvh {
            // Every cgspeed joint has three rotation channels, so channels lose nothing.
            assert!(r.interpolated_channels < 1e-3, "{name}");
        }
        for (w, v) in worst.iter_mut().zip([
            r.true_reference,
            r.interpolated,
            r.within_dofs,
            r.within_dofs_channels,
        ]) {
            *w = w.max(v);
        }
    }
    eprintln!(
        "IK round trip, worst: true reference {:.1e} m, interpolated {:.1e} m, within dofs \
         {:.1e} m ({:.1e} m as channels)",
        worst[0], worst[1], worst[2], worst[3]
    );
}

#[test]
fn repair_poses_restores_a_hidden_arm_on_real_clips() {
    let Some(dir) = data_dir() else { return };
    let mut cases: Vec<(String, Skeleton, Clip, Vec<usize>)> = Vec::new();
    for name in ["02_01", "135_02"] {
        let (s, c) = cmu_clip(&dir, name);
        // PROTOCOL.md's "limb" case: the left arm from the elbow to the fingertips.
        cases.push((name.to_string(), s, c, (18..=23).collect()));
    }
    let (s, c) = bvh::read_bvh(&dir.join("cmu/bvh/08_01_1.bvh")).unwrap();
    let arm: Vec<usize> = s
        .points()
        .iter()
        .enumerate()
        .filter(|(_, p)| {
            [
                "LeftForeArm",
                "LeftHand",
                "LeftFingerBase",
                "LeftHandIndex1",
                "LThumb",
            ]
            .iter()
            .any(|n| p.name.starts_with(n))
        })
        .map(|(i, _)| i)
        .collect();
    assert!(arm.len() >= 5, "{arm:?}");
    cases.push(("08_01_1".into(), s, c, arm));
    for (name, skel, clip, hidden) in &cases {
        let truth = poses_from_clip(skel, clip).unwrap();
        let positions = forward_poses(skel, &truth).unwrap();
        let (first, last) = (clip.frames / 2 - 30, clip.frames / 2 + 29);
        let mut observed = Mask::all_observed(clip.frames, positions.points);
        for f in first..=last {
            for &p in hidden {
                observed.set(f, p, false);
            }
        }
        // The take's own rotations inside the gap are garbage (what an occlusion leaves).
        let known = known_joints(skel, &observed).unwrap();
        let mut original = truth.clone();
        for (f, pose) in original.iter_mut().enumerate() {
            for j in 0..skel.joints.len() {
                if !known.observed(f, j) {
                    pose.rotations[j] = DQuat::from_rotation_x(1.0 + j as f64);
                }
            }
        }
        let repaired = repair_poses(skel, &positions, &original, &observed).unwrap();
        let got = forward_poses(skel, &repaired).unwrap();
        let err = max_distance(&positions, &got);
        let written = clip_from_poses(skel, &repaired, clip.fps).unwrap();
        let err_written = max_distance(&positions, &forward(skel, &written).unwrap());
        eprintln!(
            "{name}: repaired arm, worst point error {err:.1e} m ({err_written:.1e} m as channels)"
        );
        assert!(
            err < 1e-3 && err_written < 1e-3,
            "{name}: {err} {err_written}"
        );
        for f in (0..first).chain(last + 1..clip.frames) {
            assert_eq!(
                repaired[f], original[f],
                "{name}: frame {f} outside the gap changed"
            );
        }
    }
}

#[test]
fn cmu_points_follow_the_protocol_order() {
    let Some(dir) = data_dir() else { return };
    for asf_path in files_with(&dir.join("cmu/subjects"), "asf") {
        let skel = asf::read_asf(&asf_path).unwrap();
        let names: Vec<String> = skel.points().into_iter().map(|p| p.name).collect();
        assert_eq!(names, CMU_ORDER, "{}", asf_path.display());
        // A point's position is the root's or a bone's end: the femur's end is the knee, a
        // thigh's length below the hip.
        let lengths = rest_point_lengths(&skel).unwrap();
        let femur = &skel.joints[2];
        let want = femur.end.unwrap().length() * skel.metres_per_unit;
        assert!((lengths[2] - want).abs() < 1e-12 && (0.3..0.6).contains(&want));
    }
}

/// Deterministic noise in [-1, 1].
fn noise(i: usize) -> f64 {
    let x = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let x = (x ^ (x >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    ((x >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
}

#[test]
fn inverse_of_noisy_targets_keeps_lengths_and_stays_near() {
    let Some(dir) = data_dir() else { return };
    for name in ["02_01", "86_01"] {
        let (skel, clip) = cmu_clip(&dir, name);
        let clip = Clip {
            frames: 120,
            data: clip.data[..120 * clip.channels].to_vec(),
            ..clip
        };
        let truth = poses_from_clip(&skel, &clip).unwrap();
        let positions = forward_poses(&skel, &truth).unwrap();
        // ±5 mm on every coordinate, like a filler that does not know the bone lengths.
        let mut noisy = positions.clone();
        for (i, v) in noisy.data.iter_mut().enumerate() {
            *v += 0.005 * noise(i);
        }
        for (what, solved) in [
            ("free", inverse(&skel, &noisy, &truth).unwrap()),
            (
                "within dofs",
                inverse_within_dofs(&skel, &noisy, &truth).unwrap(),
            ),
        ] {
            let got = forward_poses(&skel, &solved).unwrap();
            let (drift, at) = worst_length_drift(&skel, &got);
            assert!(drift < 1e-9, "{name} {what}: {drift} at {at}");
            let to_truth = max_distance(&positions, &got);
            let rms = (got
                .data
                .iter()
                .zip(&positions.data)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
                / got.data.len() as f64)
                .sqrt();
            eprintln!(
                "{name} {what}: ±5 mm noise → worst {to_truth:.4} m, rms {rms:.4} m from the truth"
            );
            // Errors accumulate down the chains but stay of the noise's order.
            assert!(
                to_truth < 0.03 && rms < 0.005,
                "{name} {what}: {to_truth} {rms}"
            );
        }
    }
}

#[test]
fn rest_frame_rotations_round_trip() {
    let skel = asf_chain();
    let frame = [0.3, 0.1, -0.2, 10.0, 20.0, 30.0, 45.0, -30.0, 60.0];
    let pose = pose_from_frame(&skel, &frame).unwrap();
    let in_rest = pose.rest_frame_rotations(&skel).unwrap();
    // Joint b: R(channels) = Rx(45°) in its own frame, whatever its axis.
    let want = DQuat::from_rotation_x(45f64.to_radians());
    assert!(in_rest[1].dot(want).abs() > 1.0 - 1e-12);
    let back = Pose::from_rest_frame_rotations(&skel, pose.root_translation, &in_rest).unwrap();
    for (a, b) in back.rotations.iter().zip(&pose.rotations) {
        assert!(a.dot(*b).abs() > 1.0 - 1e-12);
    }
    let bad = [
        DQuat::IDENTITY,
        DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0),
        DQuat::IDENTITY,
    ];
    let err = Pose::from_rest_frame_rotations(&skel, DVec3::ZERO, &bad).unwrap_err();
    assert!(err.to_string().contains("\"b\""), "{err}");
}

/// Per pair, the mean and standard deviation (metres) of `fk − marker` over the take, after
/// turning the z-up markers to y up and fitting the yaw and shift between the two worlds.
fn marker_offsets(
    fk: &Positions,
    markers: &Positions,
    pairs: &[(usize, Vec<usize>)],
) -> (f64, Vec<(f64, f64)>) {
    let frames = fk.frames.min(markers.frames);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for f in 0..frames {
        for (p, ms) in pairs {
            let m = ms
                .iter()
                .map(|&k| markers.get(f, k))
                .fold(DVec3::ZERO, |x, y| x + y)
                / ms.len() as f64;
            a.push(fk.get(f, *p));
            b.push(DVec3::new(m.x, m.z, -m.y));
        }
    }
    let mean = |v: &[DVec3]| v.iter().fold(DVec3::ZERO, |x, y| x + *y) / v.len() as f64;
    let (ca, cb) = (mean(&a), mean(&b));
    // Both worlds are upright: only a turn about y (2-D Procrustes) and a shift remain.
    let (mut dot, mut cross) = (0.0, 0.0);
    for (x, y) in a.iter().zip(&b) {
        let (x, y) = (*x - ca, *y - cb);
        dot += x.x * y.x + x.z * y.z;
        cross += y.z * x.x - y.x * x.z;
    }
    let yaw = cross.atan2(dot);
    let turn = DQuat::from_rotation_y(yaw);
    let mut per_pair = vec![Vec::new(); pairs.len()];
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        per_pair[i % pairs.len()].push(*x - (turn * (*y - cb) + ca));
    }
    let stats = per_pair
        .iter()
        .map(|d| {
            let m = mean(d);
            let var = d.iter().map(|v| (*v - m).length_squared()).sum::<f64>() / d.len() as f64;
            (m.length(), var.sqrt())
        })
        .collect();
    (yaw, stats)
}

/// ASF conventions checked against something that shares none of our code: CMU's own marker
/// file of the take 02_01 (skin markers, z up, the same 343 frames). A joint centre sits a few
/// centimetres from the markers placed over it, and stays there while the body moves; the
/// same clip with the bones' rest orientations left out, or with the dof order read the other
/// way, does not.
#[test]
fn asf_forward_kinematics_follows_the_markers_of_the_same_take() {
    let Some(dir) = data_dir() else { return };
    let c = mab_motion::c3d::read_c3d(&dir.join("c3d/02_01.c3d")).unwrap();
    let (skel, clip) = cmu_clip(&dir, "02_01");
    assert_eq!(c.frames(), clip.frames);
    assert_eq!(c.mask.missing_count(), 0);
    let marker = |n: &str| {
        c.labels
            .iter()
            .position(|l| l.rsplit(':').next() == Some(n))
            .unwrap_or_else(|| panic!("no marker {n} in 02_01.c3d"))
    };
    let markers = |names: &[&str]| names.iter().map(|n| marker(n)).collect::<Vec<_>>();
    // PROTOCOL.md points: 0 root, 2/7 knees (femur ends), 3/8 ankles (tibia ends),
    // 18/25 elbows (humerus ends), 20/27 the `lwrist`/`rwrist` ends (which the wrist markers
    // follow to about a centimetre; the radius ends sit ~7 cm back and swing with the
    // forearm's roll), 16 head.
    let pairs = vec![
        (0, markers(&["LFWT", "RFWT", "LBWT", "RBWT"])),
        (2, markers(&["LKNE"])),
        (7, markers(&["RKNE"])),
        (3, markers(&["LANK"])),
        (8, markers(&["RANK"])),
        (18, markers(&["LELB"])),
        (25, markers(&["RELB"])),
        (20, markers(&["LWRA", "LWRB"])),
        (27, markers(&["RWRA", "RWRB"])),
        (16, markers(&["LFHD", "RFHD", "LBHD", "RBHD"])),
    ];
    let (yaw, ours) = marker_offsets(&forward(&skel, &clip).unwrap(), &c.positions, &pairs);
    for ((p, _), (offset, sd)) in pairs.iter().zip(&ours) {
        eprintln!(
            "02_01 point {p}: {offset:.3} m from its markers (sd {sd:.3} m); yaw {:.1}°",
            yaw.to_degrees()
        );
        assert!(
            *offset < 0.1 && *sd < 0.03,
            "point {p}: {offset} m, sd {sd} m"
        );
    }
    // The wrong readings, for contrast.
    let mut no_axis = skel.clone();
    for j in &mut no_axis.joints {
        j.axis = DQuat::IDENTITY;
    }
    let (mut reversed, mut reversed_clip) = (skel.clone(), clip.clone());
    let starts = skel.channel_offsets();
    for (j, joint) in reversed.joints.iter_mut().enumerate() {
        let rot: Vec<usize> = (0..joint.channels.len())
            .filter(|&k| matches!(joint.channels[k], Channel::Rotation(_)))
            .collect();
        let mut channels = joint.channels.clone();
        for (a, b) in rot.iter().zip(rot.iter().rev()) {
            channels[*a] = joint.channels[*b];
            for f in 0..clip.frames {
                reversed_clip.frame_mut(f)[starts[j] + a] = clip.frame(f)[starts[j] + b];
            }
        }
        joint.channels = channels;
    }
    for (what, s, cl) in [
        ("no rest orientations", &no_axis, &clip),
        ("dofs applied in the other order", &reversed, &reversed_clip),
    ] {
        let (_, wrong) = marker_offsets(&forward(s, cl).unwrap(), &c.positions, &pairs);
        let worst = wrong.iter().map(|(o, sd)| o.max(*sd)).fold(0.0, f64::max);
        eprintln!("02_01 with {what}: worst offset or sd {worst:.3} m");
        assert!(worst > 0.1, "{what} should not match the markers: {worst}");
    }
}
