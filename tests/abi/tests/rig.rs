//! A rig's kinematics and detection through the C ABI, as the Blender add-on calls them:
//! `mab_skeleton_positions` (forward kinematics on pose arrays), `mab_detect_poses` (the take
//! detection of `mab repair --detect` on pose arrays and a key mask), and CMU's joint names
//! from `mab_model_joint_name` without a model.

use std::ffi::c_char;
use std::ptr::null_mut;

#[macro_use]
mod common;
use common::*;

/// `mab_detect_poses` on a take's arrays (`rotations` for its own): the status, the message
/// and the ranges.
fn detect_poses(
    t: &AbiTake,
    rotations: &[f32],
    keyed: Option<&[u8]>,
) -> (Status, String, Vec<Range>) {
    let mut h: H = null_mut();
    let mut e = Err::new();
    let (keyed, keyed_len) = opt(keyed);
    let call = DetectPosesCall {
        keyed,
        keyed_len,
        ..DetectPosesCall::new(
            t.skel.0,
            rotations,
            &t.translations,
            t.info.frames,
            t.info.fps,
            &mut h,
        )
    };
    let s = unsafe { call.run(&mut e) };
    let mut out = Vec::new();
    if s == OK {
        out = ranges_of(h);
        unsafe { f!(mab_ranges_free: fn(H))(h) };
    }
    (s, e.text(), out)
}

/// `mab_skeleton_positions` of a take posed by `rotations` into `out`.
fn skeleton_positions(t: &AbiTake, rotations: &[f32], out: &mut [f32], e: &mut Err) -> Status {
    let call = PositionsCall::new(t.skel.0, rotations, &t.translations, t.info.frames, out);
    unsafe { call.run(e) }
}

fn joint_name(skel: &Skel, j: usize) -> String {
    let name = f!(mab_skeleton_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    string_by_length(|b, l, n| unsafe { name(skel.0, j, b, l, n, null_mut(), 0) })
}

/// The library's forward kinematics on pose arrays gives the points `mab_motion_positions`
/// gives for the same take (there from the file's own poses), on a BVH and an ASF/AMC take.
#[test]
fn skeleton_positions_are_the_takes_points() {
    for file in ["cmu/bvh/08_01_1.bvh", "cmu/subjects/02/02_01.amc"] {
        let t = abi_take(&data().join(file));
        let motion = read_motion(&data().join(file));
        let n = t.info.frames * t.info.points * 3;
        let mut from_file = vec![0f32; n];
        let own = f!(mab_motion_positions: fn(H, *mut f32, usize, *mut c_char, usize) -> Status);
        assert_eq!(
            unsafe { own(motion.0, from_file.as_mut_ptr(), n, null_mut(), 0) },
            OK
        );
        let mut from_arrays = vec![f32::NAN; n];
        let mut e = Err::new();
        let s = skeleton_positions(&t, &t.rotations, &mut from_arrays, &mut e);
        assert_eq!(s, OK, "{file}: {}", e.text());
        let worst = max_abs_diff(&from_file, &from_arrays);
        // float32 quaternions: well under a tenth of a millimetre.
        assert!(worst < 1e-4, "{file}: {worst} m apart");
        // A bad rotation is refused, naming its frame, and the output is left alone.
        let mut bad = t.rotations.clone();
        let at = (7 * t.info.joints + 3) * 4;
        bad[at..at + 4].fill(0.0);
        let mut out = vec![-1f32; n];
        let s = skeleton_positions(&t, &bad, &mut out, &mut e);
        assert_eq!(s, INVALID_VALUE, "{file}");
        assert!(e.text().contains("frame 7"), "{}", e.text());
        assert!(out.iter().all(|v| *v == -1.0));
    }
}

/// `mab_detect_poses` on a take's arrays finds what `mab_motion::detect::detect_take` (what
/// `mab repair --detect` runs) finds on the file's own poses: the same ranges on the same bones.
/// 131_01 has spikes of its own (the right thumb flips).
#[test]
fn detect_poses_is_the_take_detection() {
    let path = data().join("cmu/bvh/131_01.bvh");
    let t = abi_take(&path);
    let (s, e, found) = detect_poses(&t, &t.rotations, None);
    assert_eq!(s, OK, "{e}");
    let (skel, clip) = mab_motion::io::read_motion(&path, None).unwrap();
    let poses = mab_motion::kinematics::poses_from_clip(&skel, &clip).unwrap();
    let opts = mab_motion::detect::DetectOptions::default();
    let expected =
        mab_motion::detect::detect_take(&skel, poses.as_slice(), None, clip.fps, &opts).unwrap();
    assert!(!expected.is_empty(), "131_01 has ranges of its own");
    let got: Vec<(String, usize, usize, u32)> = found
        .iter()
        .map(|r| {
            (
                joint_name(&t.skel, r.point),
                r.first_frame,
                r.last_frame,
                r.kind,
            )
        })
        .collect();
    let want: Vec<(String, usize, usize, u32)> = expected
        .iter()
        .map(|r| {
            (
                skel.joints[r.joint].name.clone(),
                r.first,
                r.last,
                r.kind as u32,
            )
        })
        .collect();
    assert_eq!(got, want);
}

/// A bone turned for two frames is one range on that bone; with the keys of the joint above
/// it missing there, nothing is read there; key values other than 0 and 1 are refused.
#[test]
fn detect_poses_reads_the_keys() {
    let t = abi_take(&data().join("cmu/bvh/08_01_1.bvh"));
    let joints = t.info.joints;
    let arm = (0..joints)
        .find(|&j| joint_name(&t.skel, j) == "LeftArm")
        .unwrap();
    let shoulder = (0..joints)
        .find(|&j| joint_name(&t.skel, j) == "LeftShoulder")
        .unwrap();
    let (s, e, clean) = detect_poses(&t, &t.rotations, None);
    assert_eq!(s, OK, "{e}");
    assert!(clean.is_empty(), "{clean:?}");
    // 20 degrees about x on top of the arm's own rotation, frames 200 and 201.
    let mut turned = t.rotations.clone();
    let (c, sn) = (0.175f32.cos(), 0.175f32.sin());
    for f in [200, 201] {
        let at = (f * joints + arm) * 4;
        let [w, x, y, z] = [turned[at], turned[at + 1], turned[at + 2], turned[at + 3]];
        turned[at..at + 4].copy_from_slice(&[
            c * w - sn * x,
            c * x + sn * w,
            c * y - sn * z,
            c * z + sn * y,
        ]);
    }
    let (s, e, found) = detect_poses(&t, &turned, None);
    assert_eq!(s, OK, "{e}");
    assert!(!found.is_empty());
    assert!(
        found
            .iter()
            .all(|r| r.point == arm && r.first_frame <= 201 && r.last_frame >= 200),
        "{found:?}"
    );
    let mut keyed = vec![1u8; t.info.frames * joints];
    for f in 190..=210 {
        keyed[f * joints + shoulder] = 0;
    }
    let (s, e, unread) = detect_poses(&t, &turned, Some(&keyed));
    assert_eq!(s, OK, "{e}");
    assert!(unread.is_empty(), "{unread:?}");
    keyed[12 * joints + 4] = 2;
    let (s, e, _) = detect_poses(&t, &turned, Some(&keyed));
    assert_eq!(s, INVALID_VALUE);
    assert!(e.contains("keyed value of joint 4 in frame 12 is 2"), "{e}");
}

/// Without a model, the joint names are CMU's 31 (what a NULL model stands for in
/// `mab_skeleton_map` and `mab_repair`).
#[test]
fn model_joint_names_without_a_model_are_cmus() {
    let name = f!(mab_model_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let names: Vec<String> = (0..31)
        .map(|i| string_by_length(|b, l, n| unsafe { name(null_mut(), i, b, l, n, null_mut(), 0) }))
        .collect();
    let cmu: Vec<String> = mab_motion::masks::CMU_JOINTS
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(names, cmu);
    let mut e = Err::new();
    let mut n = 0usize;
    let s = unsafe { name(null_mut(), 31, null_mut(), 0, &mut n, e.p(), e.len()) };
    assert_eq!(s, UNKNOWN_JOINT);
    assert!(e.text().contains("31"), "{}", e.text());
}
