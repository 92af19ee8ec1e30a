//! A rig's kinematics and detection through the C ABI, as the Blender add-on calls them:
//! `mab_skeleton_positions` (forward kinematics on pose arrays), `mab_detect_poses` (the take
//! detection of `mab repair --detect` on pose arrays and a key mask), and CMU's joint names
//! from `mab_model_joint_name` without a model.

use std::ffi::c_char;
use std::path::Path;
use std::ptr::{null, null_mut};

#[macro_use]
mod common;
use common::*;

/// A take read through the ABI, in `mab_repair`'s arrays, with its skeleton handle.
struct Take {
    motion: H,
    skel: H,
    info: MotionInfo,
    rotations: Vec<f32>,
    translations: Vec<f32>,
}

impl Drop for Take {
    fn drop(&mut self) {
        unsafe {
            f!(mab_skeleton_free: fn(H))(self.skel);
            f!(mab_motion_free: fn(H))(self.motion);
        }
    }
}

fn read_take(path: &Path) -> Take {
    let read =
        f!(mab_motion_read: fn(*const c_char, *const c_char, *mut H, *mut c_char, usize) -> Status);
    let info_of = f!(mab_motion_get_info: fn(H, *mut MotionInfo, *mut c_char, usize) -> Status);
    let arrays = f!(mab_motion_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut c_char, usize) -> Status);
    let skeleton = f!(mab_motion_skeleton: fn(H, *mut H, *mut c_char, usize) -> Status);
    let p = cpath(path);
    let (mut motion, mut skel): (H, H) = (null_mut(), null_mut());
    let mut e = Err::new();
    let mut info = MotionInfo::default();
    unsafe {
        assert_eq!(
            read(p.as_ptr(), null(), &mut motion, e.p(), e.len()),
            OK,
            "{}",
            e.text()
        );
        assert_eq!(info_of(motion, &mut info, null_mut(), 0), OK);
        assert_eq!(skeleton(motion, &mut skel, null_mut(), 0), OK);
    }
    let mut rotations = vec![0f32; info.frames * info.joints * 4];
    let mut translations = vec![0f32; info.frames * 3];
    let s = unsafe {
        arrays(
            motion,
            rotations.as_mut_ptr(),
            rotations.len(),
            translations.as_mut_ptr(),
            translations.len(),
            null_mut(),
            0,
        )
    };
    assert_eq!(s, OK);
    Take {
        motion,
        skel,
        info,
        rotations,
        translations,
    }
}

type PositionsFn = unsafe extern "C" fn(
    H,
    *const f32,
    usize,
    *const f32,
    usize,
    usize,
    *mut f32,
    usize,
    *mut c_char,
    usize,
) -> Status;
type DetectPosesFn = unsafe extern "C" fn(
    H,
    *const f32,
    usize,
    *const f32,
    usize,
    *const u8,
    usize,
    usize,
    f64,
    *const DetectOptions,
    *mut H,
    *mut c_char,
    usize,
) -> Status;

fn positions_fn() -> PositionsFn {
    f!(mab_skeleton_positions: fn(H, *const f32, usize, *const f32, usize, usize, *mut f32, usize, *mut c_char, usize) -> Status)
}

fn detect_poses_fn() -> DetectPosesFn {
    f!(mab_detect_poses: fn(H, *const f32, usize, *const f32, usize, *const u8, usize, usize, f64, *const DetectOptions, *mut H, *mut c_char, usize) -> Status)
}

/// `mab_detect_poses` on a take's arrays: (status, message, ranges as (joint, first, last, kind)).
fn detect_poses(t: &Take, rotations: &[f32], keyed: Option<&[u8]>) -> (Status, String, Vec<Range>) {
    let mut h: H = null_mut();
    let mut e = Err::new();
    let (kp, kl) = keyed.map_or((null(), 0), |k| (k.as_ptr(), k.len()));
    let s = unsafe {
        detect_poses_fn()(
            t.skel,
            rotations.as_ptr(),
            rotations.len(),
            t.translations.as_ptr(),
            t.translations.len(),
            kp,
            kl,
            t.info.frames,
            t.info.fps,
            null(),
            &mut h,
            e.p(),
            e.len(),
        )
    };
    let mut out = Vec::new();
    if s == OK {
        let count = f!(mab_ranges_count: fn(H, *mut usize, *mut c_char, usize) -> Status);
        let get = f!(mab_ranges_get: fn(H, usize, *mut Range, *mut c_char, usize) -> Status);
        let mut n = 0usize;
        unsafe {
            assert_eq!(count(h, &mut n, null_mut(), 0), OK);
            for i in 0..n {
                let mut r = Range::default();
                assert_eq!(get(h, i, &mut r, null_mut(), 0), OK);
                out.push(r);
            }
            f!(mab_ranges_free: fn(H))(h);
        }
    }
    (s, e.text(), out)
}

fn joint_name(skel: H, j: usize) -> String {
    let name = f!(mab_skeleton_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    string_by_length(|b, l, n| unsafe { name(skel, j, b, l, n, null_mut(), 0) })
}

/// The library's forward kinematics on pose arrays gives the points `mab_motion_positions`
/// gives for the same take (there from the file's own poses), on a BVH and an ASF/AMC take.
#[test]
fn skeleton_positions_are_the_takes_points() {
    for file in ["cmu/bvh/08_01_1.bvh", "cmu/subjects/02/02_01.amc"] {
        let t = read_take(&data().join(file));
        let n = t.info.frames * t.info.points * 3;
        let mut from_file = vec![0f32; n];
        let own = f!(mab_motion_positions: fn(H, *mut f32, usize, *mut c_char, usize) -> Status);
        assert_eq!(
            unsafe { own(t.motion, from_file.as_mut_ptr(), n, null_mut(), 0) },
            OK
        );
        let mut from_arrays = vec![f32::NAN; n];
        let mut e = Err::new();
        let s = unsafe {
            positions_fn()(
                t.skel,
                t.rotations.as_ptr(),
                t.rotations.len(),
                t.translations.as_ptr(),
                t.translations.len(),
                t.info.frames,
                from_arrays.as_mut_ptr(),
                n,
                e.p(),
                e.len(),
            )
        };
        assert_eq!(s, OK, "{file}: {}", e.text());
        let worst = from_file
            .iter()
            .zip(&from_arrays)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        // float32 quaternions: well under a tenth of a millimetre.
        assert!(worst < 1e-4, "{file}: {worst} m apart");
        // A bad rotation is refused, naming its frame, and the output is left alone.
        let mut bad = t.rotations.clone();
        let at = (7 * t.info.joints + 3) * 4;
        bad[at..at + 4].fill(0.0);
        let mut out = vec![-1f32; n];
        let s = unsafe {
            positions_fn()(
                t.skel,
                bad.as_ptr(),
                bad.len(),
                t.translations.as_ptr(),
                t.translations.len(),
                t.info.frames,
                out.as_mut_ptr(),
                n,
                e.p(),
                e.len(),
            )
        };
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
    let t = read_take(&path);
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
                joint_name(t.skel, r.point),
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
    let t = read_take(&data().join("cmu/bvh/08_01_1.bvh"));
    let joints = t.info.joints;
    let arm = (0..joints)
        .find(|&j| joint_name(t.skel, j) == "LeftArm")
        .unwrap();
    let shoulder = (0..joints)
        .find(|&j| joint_name(t.skel, j) == "LeftShoulder")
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
