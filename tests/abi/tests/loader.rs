//! Loads the built `libmab.so` with libloading, as a C caller would, and exercises every
//! exported function: good input on real takes, then NULL for each pointer, wrong lengths,
//! NaN, all-missing masks, a cancelled fine-tune, and one model filling from 8 threads.
//!
//! The library is looked for as `$MAB_LIB`, else next to this test binary's target folder
//! (`target/<profile>/libmab.so` or `.../deps/libmab.so`), which cargo builds first because
//! this crate depends on mab-ffi.

use mab_motion::{cmu, io, kinematics};
use std::ffi::{c_char, c_void, CStr, CString};
use std::path::{Path, PathBuf};
use std::ptr::{null, null_mut};
use std::sync::OnceLock;

#[macro_use]
mod common;
use common::*;

// ---------------------------------------------------------------------------------------------
// Versions and statuses

#[test]
fn versions_and_status_names() {
    let abi = f!(mab_abi_version: fn() -> u32);
    let version = f!(mab_version: fn() -> *const c_char);
    let name = f!(mab_status_name: fn(u32) -> *const c_char);
    unsafe {
        assert_eq!(abi(), 3);
        assert_eq!(
            CStr::from_ptr(version()).to_str().unwrap(),
            env!("CARGO_PKG_VERSION")
        );
        assert_eq!(
            CStr::from_ptr(name(NOTHING_OBSERVED)).to_str().unwrap(),
            "MAB_STATUS_NOTHING_OBSERVED"
        );
        assert_eq!(
            CStr::from_ptr(name(1000)).to_str().unwrap(),
            "MAB_STATUS_UNKNOWN"
        );
    }
}

#[test]
fn thread_count_is_checked() {
    let set = f!(mab_set_threads: fn(usize, *mut c_char, usize) -> Status);
    let mut e = Err::new();
    unsafe {
        assert_eq!(set(0, e.p(), e.len()), INVALID_VALUE);
        assert!(e.text().contains("at least 1"), "{}", e.text());
        // Other tests may already have started the pools: either it takes or it is too late.
        let s = set(2, e.p(), e.len());
        assert!(s == OK || s == TOO_LATE, "{s}");
        // A second setting is always too late.
        assert_eq!(set(2, e.p(), e.len()), TOO_LATE);
        // NULL message buffers are allowed.
        assert_eq!(set(0, null_mut(), 0), INVALID_VALUE);
    }
}

// ---------------------------------------------------------------------------------------------
// Skeletons

struct Skel(H);

impl Drop for Skel {
    fn drop(&mut self) {
        let free = f!(mab_skeleton_free: fn(H));
        unsafe { free(self.0) };
    }
}

#[test]
fn skeletons_from_arrays_and_their_misuse() {
    let new = skeleton_new();
    let counts =
        f!(mab_skeleton_counts: fn(H, *mut usize, *mut usize, *mut c_char, usize) -> Status);
    let joint_name = f!(mab_skeleton_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let point_name = f!(mab_skeleton_point_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let parents_of = f!(mab_skeleton_parents: fn(H, *mut i32, usize, *mut i32, usize, *mut c_char, usize) -> Status);
    let rest = f!(mab_skeleton_rest: fn(H, *mut f32, usize, *mut f32, usize, *mut f32, usize, *mut c_char, usize) -> Status);
    let names = [c("hips"), c("thigh"), c("shin")];
    let name_ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
    let parents = [-1i32, 0, 1];
    let offsets = [0.0f32, 1.0, 0.0, 0.1, 0.0, 0.0, 0.0, -0.4, 0.0];
    let rots = [
        1.0f32, 0.0, 0.0, 0.0, 0.6, 0.0, 0.0, 0.6, 1.0, 0.0, 0.0, 0.0,
    ];
    let ends = [0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.4, 0.0];
    let mut e = Err::new();
    let mut h: H = null_mut();
    unsafe {
        let s = new(
            name_ptrs.as_ptr(),
            3,
            parents.as_ptr(),
            3,
            offsets.as_ptr(),
            9,
            rots.as_ptr(),
            12,
            ends.as_ptr(),
            9,
            &mut h,
            e.p(),
            e.len(),
        );
        assert_eq!(s, OK, "{}", e.text());
        let skel = Skel(h);
        let (mut j, mut p) = (0usize, 0usize);
        assert_eq!(counts(skel.0, &mut j, &mut p, e.p(), e.len()), OK);
        assert_eq!((j, p), (3, 4), "three origins and the shin's end");
        assert_eq!(counts(skel.0, null_mut(), null_mut(), e.p(), e.len()), OK);
        assert_eq!(
            counts(null_mut(), &mut j, &mut p, e.p(), e.len()),
            NULL_ARGUMENT
        );
        // String convention: length query, too small, exact fit.
        let mut len = 0usize;
        assert_eq!(
            joint_name(skel.0, 1, null_mut(), 0, &mut len, e.p(), e.len()),
            OK
        );
        assert_eq!(len, 5);
        let mut buf = [0x7f as c_char; 5];
        assert_eq!(
            joint_name(skel.0, 1, buf.as_mut_ptr(), 5, &mut len, e.p(), e.len()),
            BUFFER_TOO_SMALL
        );
        assert!(e.text().contains("needs 6 bytes"), "{}", e.text());
        assert!(buf.iter().all(|b| *b == 0x7f), "nothing written on failure");
        let mut buf = [0 as c_char; 6];
        assert_eq!(
            joint_name(skel.0, 1, buf.as_mut_ptr(), 6, null_mut(), e.p(), e.len()),
            OK
        );
        assert_eq!(CStr::from_ptr(buf.as_ptr()).to_str().unwrap(), "thigh");
        assert_eq!(
            joint_name(skel.0, 3, buf.as_mut_ptr(), 6, null_mut(), e.p(), e.len()),
            UNKNOWN_JOINT
        );
        assert_eq!(
            joint_name(skel.0, 0, null_mut(), 0, null_mut(), e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert_eq!(
            joint_name(skel.0, 0, null_mut(), 4, &mut len, e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert_eq!(
            joint_name(
                null_mut(),
                0,
                buf.as_mut_ptr(),
                6,
                null_mut(),
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT
        );
        let mut big = [0 as c_char; 32];
        assert_eq!(
            point_name(skel.0, 3, big.as_mut_ptr(), 32, null_mut(), e.p(), e.len()),
            OK
        );
        assert_eq!(CStr::from_ptr(big.as_ptr()).to_str().unwrap(), "shin_end");
        assert_eq!(
            point_name(skel.0, 4, big.as_mut_ptr(), 32, null_mut(), e.p(), e.len()),
            UNKNOWN_JOINT
        );
        let mut jp = [9i32; 3];
        let mut pp = [9i32; 4];
        assert_eq!(
            parents_of(
                skel.0,
                jp.as_mut_ptr(),
                3,
                pp.as_mut_ptr(),
                4,
                e.p(),
                e.len()
            ),
            OK
        );
        assert_eq!(jp, [-1, 0, 1]);
        assert_eq!(pp, [-1, 0, 1, 2]);
        assert_eq!(
            parents_of(skel.0, jp.as_mut_ptr(), 2, null_mut(), 0, e.p(), e.len()),
            BAD_SHAPE
        );
        let mut o = [0f32; 9];
        let mut r = [0f32; 12];
        let mut en = [0f32; 9];
        assert_eq!(
            rest(
                skel.0,
                o.as_mut_ptr(),
                9,
                r.as_mut_ptr(),
                12,
                en.as_mut_ptr(),
                9,
                e.p(),
                e.len()
            ),
            OK
        );
        assert_eq!(o, offsets);
        assert!(
            (r[4] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6
                && (r[7] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6,
            "normalised rest quaternion {r:?}"
        );
        assert_eq!(en, ends);
        assert_eq!(
            rest(
                skel.0,
                o.as_mut_ptr(),
                8,
                null_mut(),
                0,
                null_mut(),
                0,
                e.p(),
                e.len()
            ),
            BAD_SHAPE
        );

        // Misuse of mab_skeleton_new.
        let mut h2: H = null_mut();
        let call = |names: *const *const c_char,
                    parents: *const i32,
                    pl: usize,
                    offsets: *const f32,
                    ol: usize,
                    out: *mut H,
                    e: &mut Err| {
            new(
                names,
                3,
                parents,
                pl,
                offsets,
                ol,
                null(),
                0,
                null(),
                0,
                out,
                e.p(),
                e.len(),
            )
        };
        assert_eq!(
            call(
                null(),
                parents.as_ptr(),
                3,
                offsets.as_ptr(),
                9,
                &mut h2,
                &mut e
            ),
            NULL_ARGUMENT
        );
        assert!(e.text().contains("names"), "{}", e.text());
        assert_eq!(
            call(
                name_ptrs.as_ptr(),
                null(),
                3,
                offsets.as_ptr(),
                9,
                &mut h2,
                &mut e
            ),
            NULL_ARGUMENT
        );
        assert_eq!(
            call(
                name_ptrs.as_ptr(),
                parents.as_ptr(),
                3,
                null(),
                9,
                &mut h2,
                &mut e
            ),
            NULL_ARGUMENT
        );
        assert_eq!(
            call(
                name_ptrs.as_ptr(),
                parents.as_ptr(),
                3,
                offsets.as_ptr(),
                9,
                null_mut(),
                &mut e
            ),
            NULL_ARGUMENT
        );
        assert_eq!(
            call(
                name_ptrs.as_ptr(),
                parents.as_ptr(),
                2,
                offsets.as_ptr(),
                9,
                &mut h2,
                &mut e
            ),
            BAD_SHAPE
        );
        assert_eq!(
            call(
                name_ptrs.as_ptr(),
                parents.as_ptr(),
                3,
                offsets.as_ptr(),
                8,
                &mut h2,
                &mut e
            ),
            BAD_SHAPE
        );
        let mut nan = offsets;
        nan[4] = f32::NAN;
        assert_eq!(
            call(
                name_ptrs.as_ptr(),
                parents.as_ptr(),
                3,
                nan.as_ptr(),
                9,
                &mut h2,
                &mut e
            ),
            INVALID_VALUE
        );
        assert!(e.text().contains("offsets[4]"), "{}", e.text());
        let bad_parents = [-1i32, 2, 0];
        assert_eq!(
            call(
                name_ptrs.as_ptr(),
                bad_parents.as_ptr(),
                3,
                offsets.as_ptr(),
                9,
                &mut h2,
                &mut e
            ),
            INVALID_VALUE
        );
        let dup = [c("a"), c("b"), c("a")];
        let dup_ptrs: Vec<*const c_char> = dup.iter().map(|n| n.as_ptr()).collect();
        assert_eq!(
            call(
                dup_ptrs.as_ptr(),
                parents.as_ptr(),
                3,
                offsets.as_ptr(),
                9,
                &mut h2,
                &mut e
            ),
            INVALID_VALUE
        );
        let with_null = [names[0].as_ptr(), null(), names[2].as_ptr()];
        assert_eq!(
            call(
                with_null.as_ptr(),
                parents.as_ptr(),
                3,
                offsets.as_ptr(),
                9,
                &mut h2,
                &mut e
            ),
            NULL_ARGUMENT
        );
        assert!(e.text().contains("names[1]"), "{}", e.text());
        let zero_q = [0f32; 12];
        let s = new(
            name_ptrs.as_ptr(),
            3,
            parents.as_ptr(),
            3,
            offsets.as_ptr(),
            9,
            zero_q.as_ptr(),
            12,
            null(),
            0,
            &mut h2,
            e.p(),
            e.len(),
        );
        assert_eq!(s, INVALID_VALUE);
        assert!(h2.is_null(), "no handle on failure");
        // Freeing NULL is harmless.
        f!(mab_skeleton_free: fn(H))(null_mut());
    }
}

// ---------------------------------------------------------------------------------------------
// Motions

struct Motion(H);

impl Drop for Motion {
    fn drop(&mut self) {
        unsafe { f!(mab_motion_free: fn(H))(self.0) };
    }
}

fn read_motion(path: &Path) -> Motion {
    let read =
        f!(mab_motion_read: fn(*const c_char, *const c_char, *mut H, *mut c_char, usize) -> Status);
    let p = c(path.to_str().unwrap());
    let mut h: H = null_mut();
    let mut e = Err::new();
    let s = unsafe { read(p.as_ptr(), null(), &mut h, e.p(), e.len()) };
    assert_eq!(s, OK, "{}", e.text());
    Motion(h)
}

fn motion_info(m: &Motion) -> MotionInfo {
    let get = f!(mab_motion_get_info: fn(H, *mut MotionInfo, *mut c_char, usize) -> Status);
    let mut info = MotionInfo::default();
    assert_eq!(unsafe { get(m.0, &mut info, null_mut(), 0) }, OK);
    info
}

fn motion_skeleton(m: &Motion) -> Skel {
    let sk = f!(mab_motion_skeleton: fn(H, *mut H, *mut c_char, usize) -> Status);
    let mut h: H = null_mut();
    assert_eq!(unsafe { sk(m.0, &mut h, null_mut(), 0) }, OK);
    Skel(h)
}

fn pose_arrays(m: &Motion, info: &MotionInfo) -> (Vec<f32>, Vec<f32>) {
    let arrays = f!(mab_motion_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut c_char, usize) -> Status);
    let mut r = vec![0f32; info.frames * info.joints * 4];
    let mut t = vec![0f32; info.frames * 3];
    let mut e = Err::new();
    let s = unsafe {
        arrays(
            m.0,
            r.as_mut_ptr(),
            r.len(),
            t.as_mut_ptr(),
            t.len(),
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK, "{}", e.text());
    (r, t)
}

fn motion_positions(m: &Motion, info: &MotionInfo) -> Vec<f32> {
    let pos = f!(mab_motion_positions: fn(H, *mut f32, usize, *mut c_char, usize) -> Status);
    let mut p = vec![0f32; info.frames * info.points * 3];
    assert_eq!(
        unsafe { pos(m.0, p.as_mut_ptr(), p.len(), null_mut(), 0) },
        OK
    );
    p
}

#[test]
fn reading_takes_and_bad_files() {
    let read =
        f!(mab_motion_read: fn(*const c_char, *const c_char, *mut H, *mut c_char, usize) -> Status);
    let d = data();
    let m = read_motion(&d.join("cmu/subjects/02/02_01.amc"));
    let info = motion_info(&m);
    assert_eq!((info.joints, info.points, info.fps), (31, 31, 120.0));
    // The positions agree with mab-motion's own reading of the take.
    let (skel, clip) = io::read_motion(&d.join("cmu/subjects/02/02_01.amc"), None).unwrap();
    let truth = kinematics::forward(&skel, &clip).unwrap();
    assert_eq!(info.frames, truth.frames);
    let p = motion_positions(&m, &info);
    let worst = p
        .iter()
        .zip(&truth.data)
        .map(|(a, b)| (*a as f64 - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-5, "{worst}");
    let b = read_motion(&d.join("cmu/bvh/131_01.bvh"));
    let bi = motion_info(&b);
    assert_eq!((bi.joints, bi.points), (31, 38));

    let mut e = Err::new();
    let mut h: H = null_mut();
    unsafe {
        let missing = c(d.join("cmu/subjects/02/02_99.amc").to_str().unwrap());
        assert_eq!(read(missing.as_ptr(), null(), &mut h, e.p(), e.len()), IO);
        assert!(e.text().contains("02_99.amc"), "{}", e.text());
        let dir = std::env::temp_dir().join(format!("mab-abi-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bad = dir.join("broken.bvh");
        std::fs::write(&bad, "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 zero\n").unwrap();
        let badc = c(bad.to_str().unwrap());
        assert_eq!(read(badc.as_ptr(), null(), &mut h, e.p(), e.len()), PARSE);
        assert!(e.text().contains("broken.bvh:4"), "{}", e.text());
        assert_eq!(read(null(), null(), &mut h, e.p(), e.len()), NULL_ARGUMENT);
        assert_eq!(
            read(badc.as_ptr(), null(), null_mut(), e.p(), e.len()),
            NULL_ARGUMENT
        );
        let not_utf8 = [0xffu8 as c_char, 0xfe_u8 as c_char, 0];
        assert_eq!(
            read(not_utf8.as_ptr(), null(), &mut h, e.p(), e.len()),
            INVALID_VALUE
        );
        assert!(h.is_null());
        let get = f!(mab_motion_get_info: fn(H, *mut MotionInfo, *mut c_char, usize) -> Status);
        assert_eq!(
            get(null_mut(), &mut MotionInfo::default(), e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert_eq!(get(m.0, null_mut(), e.p(), e.len()), NULL_ARGUMENT);
        let sk = f!(mab_motion_skeleton: fn(H, *mut H, *mut c_char, usize) -> Status);
        assert_eq!(sk(null_mut(), &mut h, e.p(), e.len()), NULL_ARGUMENT);
        assert_eq!(sk(m.0, null_mut(), e.p(), e.len()), NULL_ARGUMENT);
        let arrays = f!(mab_motion_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut c_char, usize) -> Status);
        let mut r = vec![0f32; 4];
        assert_eq!(
            arrays(m.0, r.as_mut_ptr(), 4, null_mut(), 0, e.p(), e.len()),
            BAD_SHAPE
        );
        assert_eq!(
            arrays(null_mut(), null_mut(), 0, null_mut(), 0, e.p(), e.len()),
            NULL_ARGUMENT
        );
        let pos = f!(mab_motion_positions: fn(H, *mut f32, usize, *mut c_char, usize) -> Status);
        assert_eq!(pos(m.0, null_mut(), 0, e.p(), e.len()), NULL_ARGUMENT);
        assert_eq!(pos(m.0, r.as_mut_ptr(), 4, e.p(), e.len()), BAD_SHAPE);
        f!(mab_motion_free: fn(H))(null_mut());
    }
}

// ---------------------------------------------------------------------------------------------
// Filling positions

fn fill_defaults() -> FillOptions {
    let d = f!(mab_fill_options_default: fn(*mut FillOptions) -> Status);
    let mut o = FillOptions::default();
    assert_eq!(unsafe { d(&mut o) }, OK);
    assert_eq!(unsafe { d(null_mut()) }, NULL_ARGUMENT);
    o
}

/// The first `frames` frames of a long CMU take as positions `(frames, 31, 3)`.
fn take(frames: usize) -> Vec<f32> {
    let (skel, clip) = io::read_motion(&data().join("cmu/subjects/14/14_06.amc"), None).unwrap();
    let p = kinematics::forward(&skel, &clip).unwrap();
    assert!(p.frames >= frames);
    p.data[..frames * 31 * 3]
        .iter()
        .map(|v| *v as f32)
        .collect()
}

/// A mask with a gap in the left arm (points 18..=20) over `gap` and the head over frames 0..10.
fn gap_mask(frames: usize, gap: std::ops::Range<usize>) -> Vec<u8> {
    let mut m = vec![1u8; frames * 31];
    for f in gap {
        for j in 18..=20 {
            m[f * 31 + j] = 0;
        }
    }
    for f in 0..10 {
        m[f * 31 + 16] = 0;
    }
    m
}

struct Filled {
    positions: Vec<f32>,
    filled: Vec<u8>,
    confidence: Vec<f32>,
}

fn fill_ok(model: H, p: &[f32], m: &[u8], frames: usize, opts: &FillOptions) -> Filled {
    let fill = fill_fn();
    let mut out = Filled {
        positions: vec![0.0; p.len()],
        filled: vec![0; m.len()],
        confidence: vec![0.0; m.len()],
    };
    let mut e = Err::new();
    let s = unsafe {
        fill(
            model,
            p.as_ptr(),
            p.len(),
            m.as_ptr(),
            m.len(),
            frames,
            31,
            null(),
            0,
            opts,
            out.positions.as_mut_ptr(),
            out.positions.len(),
            out.filled.as_mut_ptr(),
            out.filled.len(),
            out.confidence.as_mut_ptr(),
            out.confidence.len(),
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK, "{}", e.text());
    out
}

#[test]
fn the_method_listing_is_the_registry_and_the_header() {
    let count = f!(mab_method_count: fn() -> usize);
    let at = f!(mab_method_at: fn(usize, *mut MethodInfo, *mut c_char, usize) -> Status);
    let header = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../cbindings/mab.h"),
    )
    .unwrap();
    let text = |p: *const c_char| unsafe { CStr::from_ptr(p) }.to_str().unwrap().to_string();
    let n = unsafe { count() };
    assert_eq!(n, mab_model::methods::METHODS.len());
    let mut listed = Vec::new();
    for (i, want) in mab_model::methods::METHODS.iter().enumerate() {
        let mut info = MethodInfo {
            value: 99,
            needs_model: 9,
            ..MethodInfo::default()
        };
        let mut e = Err::new();
        assert_eq!(
            unsafe { at(i, &mut info, e.p(), e.len()) },
            OK,
            "{}",
            e.text()
        );
        let name = text(info.name);
        assert_eq!(
            (name.as_str(), text(info.label).as_str(), info.value),
            (want.name, want.label, want.abi)
        );
        assert_eq!(text(info.description), want.description);
        assert_eq!(info.needs_model == 1, want.needs_model());
        assert!(info.needs_model <= 1);
        // The header's constant for it has its value.
        let constant = format!("MAB_METHOD_{} = {},", name.to_uppercase(), info.value);
        assert!(header.contains(&constant), "mab.h lacks {constant}");
        listed.push(format!("MAB_METHOD_{}", name.to_uppercase()));
    }
    // ... and the header has no constant the listing lacks.
    let in_header: Vec<&str> = header
        .lines()
        .filter_map(|l| l.trim().strip_prefix("MAB_METHOD_"))
        .filter_map(|l| l.split(' ').next())
        .collect();
    assert_eq!(in_header.len(), n, "{in_header:?}");
    for c in in_header {
        assert!(
            listed.contains(&format!("MAB_METHOD_{c}")),
            "{c} is not listed"
        );
    }
    let mut info = MethodInfo::default();
    let mut e = Err::new();
    assert_eq!(unsafe { at(n, &mut info, e.p(), e.len()) }, INVALID_VALUE);
    assert!(e.text().contains("past the end"), "{}", e.text());
    assert!(info.name.is_null(), "nothing written on failure");
    assert_eq!(unsafe { at(0, null_mut(), e.p(), e.len()) }, NULL_ARGUMENT);
}

#[test]
fn classical_fills_through_the_abi() {
    let frames = 1000;
    let truth = take(frames);
    let mask = gap_mask(frames, 400..440);
    // Garbage under the mask must not matter.
    let mut p = truth.clone();
    for (k, m) in mask.iter().enumerate() {
        if *m == 0 {
            p[3 * k..3 * k + 3].fill(f32::NAN);
        }
    }
    let opts = fill_defaults();
    assert_eq!(opts.method, 0);
    assert_eq!(opts.fps, 120.0);
    // spline, linear, pca, blend
    for method in [0, 1, 2, 4u32] {
        let o = FillOptions { method, ..opts };
        let r = fill_ok(null_mut(), &p, &mask, frames, &o);
        for (k, m) in mask.iter().enumerate() {
            assert_eq!(
                r.filled[k],
                1 - m,
                "filled marks exactly the missing entries"
            );
            if *m == 1 {
                assert_eq!(
                    r.positions[3 * k..3 * k + 3],
                    truth[3 * k..3 * k + 3],
                    "observed copied bit for bit"
                );
                assert_eq!(r.confidence[k], 1.0);
            } else {
                assert!(r.confidence[k] > 0.0 && r.confidence[k] <= 1.0);
            }
        }
        let worst = (400..440)
            .flat_map(|f| (18..=20).map(move |j| f * 31 + j))
            .map(|k| {
                let d: f32 = (0..3)
                    .map(|a| (r.positions[3 * k + a] - truth[3 * k + a]).powi(2))
                    .sum();
                d.sqrt()
            })
            .fold(0.0f32, f32::max);
        assert!(
            worst < 0.25,
            "method {method}: worst error {worst} m over a 40-frame arm gap"
        );
    }
    // max_gap: the 40-frame gap stays open (NaN, unmarked), the 10-frame head gap is filled.
    let o = FillOptions {
        max_gap: 20,
        ..opts
    };
    let r = fill_ok(null_mut(), &p, &mask, frames, &o);
    assert_eq!(r.filled[420 * 31 + 18], 0);
    assert!(r.positions[3 * (420 * 31 + 18)].is_nan());
    assert_eq!(r.confidence[420 * 31 + 18], 0.0);
    assert_eq!(r.filled[5 * 31 + 16], 1);
    // Edge policy "leave": the head gap at the start stays open, the arm gap is filled.
    let o = FillOptions { edge: 1, ..opts };
    let r = fill_ok(null_mut(), &p, &mask, frames, &o);
    assert_eq!(r.filled[5 * 31 + 16], 0);
    assert_eq!(r.filled[420 * 31 + 18], 1);
}

#[test]
fn fill_misuse() {
    let fill = fill_fn();
    let frames = 50;
    let p = take(frames);
    let m = gap_mask(frames, 20..30);
    let opts = fill_defaults();
    let mut op = vec![7f32; p.len()];
    let mut of = vec![7u8; m.len()];
    let mut oc = vec![7f32; m.len()];
    let mut e = Err::new();
    let mut call = |p: *const f32,
                    pl: usize,
                    m: *const u8,
                    ml: usize,
                    frames: usize,
                    o: *const FillOptions,
                    op_: *mut f32,
                    opl: usize,
                    of_: *mut u8,
                    ofl: usize,
                    e: &mut Err| unsafe {
        fill(
            null_mut(),
            p,
            pl,
            m,
            ml,
            frames,
            31,
            null(),
            0,
            o,
            op_,
            opl,
            of_,
            ofl,
            oc.as_mut_ptr(),
            oc.len(),
            e.p(),
            e.len(),
        )
    };
    let (pp, pl, mp, ml) = (p.as_ptr(), p.len(), m.as_ptr(), m.len());
    let (opp, opl, ofp, ofl) = (op.as_mut_ptr(), op.len(), of.as_mut_ptr(), of.len());
    assert_eq!(
        call(
            null(),
            pl,
            mp,
            ml,
            frames,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        NULL_ARGUMENT
    );
    assert!(e.text().contains("positions is NULL"), "{}", e.text());
    assert_eq!(
        call(
            pp,
            pl,
            null(),
            ml,
            frames,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        NULL_ARGUMENT
    );
    assert_eq!(
        call(
            pp,
            pl,
            mp,
            ml,
            frames,
            &opts,
            null_mut(),
            opl,
            ofp,
            ofl,
            &mut e
        ),
        NULL_ARGUMENT
    );
    assert_eq!(
        call(
            pp,
            pl,
            mp,
            ml,
            frames,
            &opts,
            opp,
            opl,
            null_mut(),
            ofl,
            &mut e
        ),
        NULL_ARGUMENT
    );
    // NULL options mean the defaults.
    assert_eq!(
        call(pp, pl, mp, ml, frames, null(), opp, opl, ofp, ofl, &mut e),
        OK,
        "{}",
        e.text()
    );
    op.fill(7.0);
    of.fill(7);
    let (opp, ofp) = (op.as_mut_ptr(), of.as_mut_ptr());
    assert_eq!(
        call(
            pp,
            pl - 1,
            mp,
            ml,
            frames,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        BAD_SHAPE
    );
    assert!(e.text().contains("positions has"), "{}", e.text());
    assert_eq!(
        call(
            pp,
            pl,
            mp,
            ml + 1,
            frames,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        BAD_SHAPE
    );
    assert_eq!(
        call(
            pp,
            pl,
            mp,
            ml,
            frames,
            &opts,
            opp,
            opl - 3,
            ofp,
            ofl,
            &mut e
        ),
        BAD_SHAPE
    );
    assert_eq!(
        call(
            pp,
            pl,
            mp,
            ml,
            frames + 1,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        BAD_SHAPE
    );
    assert_eq!(
        call(pp, 0, mp, 0, 0, &opts, opp, 0, ofp, 0, &mut e),
        BAD_SHAPE
    );
    // NaN in an observed entry names frame and point.
    let mut nan = p.clone();
    nan[3 * (3 * 31 + 5) + 1] = f32::NAN;
    assert_eq!(
        call(
            nan.as_ptr(),
            pl,
            mp,
            ml,
            frames,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        INVALID_VALUE
    );
    assert!(e.text().contains("point 5 in frame 3"), "{}", e.text());
    let mut inf = p.clone();
    inf[0] = f32::INFINITY;
    assert_eq!(
        call(
            inf.as_ptr(),
            pl,
            mp,
            ml,
            frames,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        INVALID_VALUE
    );
    // All missing.
    let none = vec![0u8; m.len()];
    assert_eq!(
        call(
            pp,
            pl,
            none.as_ptr(),
            ml,
            frames,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        NOTHING_OBSERVED
    );
    let mut two = m.clone();
    two[7] = 2;
    assert_eq!(
        call(
            pp,
            pl,
            two.as_ptr(),
            ml,
            frames,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        INVALID_VALUE
    );
    let bad_method = FillOptions { method: 9, ..opts };
    assert_eq!(
        call(
            pp,
            pl,
            mp,
            ml,
            frames,
            &bad_method,
            opp,
            opl,
            ofp,
            ofl,
            &mut e
        ),
        INVALID_VALUE
    );
    // The message lists the methods (the registry's, by value).
    assert!(e.text().contains("3 mab, 4 blend"), "{}", e.text());
    let bad_edge = FillOptions { edge: 5, ..opts };
    assert_eq!(
        call(pp, pl, mp, ml, frames, &bad_edge, opp, opl, ofp, ofl, &mut e),
        INVALID_VALUE
    );
    let bad_fps = FillOptions {
        fps: f64::NAN,
        ..opts
    };
    assert_eq!(
        call(pp, pl, mp, ml, frames, &bad_fps, opp, opl, ofp, ofl, &mut e),
        INVALID_VALUE
    );
    let mab = FillOptions { method: 3, ..opts };
    assert_eq!(
        call(pp, pl, mp, ml, frames, &mab, opp, opl, ofp, ofl, &mut e),
        MODEL_REQUIRED
    );
    assert!(
        op.iter().all(|v| *v == 7.0) && of.iter().all(|v| *v == 7),
        "outputs untouched by failures"
    );
    // Misaligned output.
    let mut bytes = vec![0u8; 4 * opl + 1];
    let odd = unsafe { bytes.as_mut_ptr().add(1) } as *mut f32;
    assert_eq!(
        call(pp, pl, mp, ml, frames, &opts, odd, opl, ofp, ofl, &mut e),
        INVALID_VALUE
    );
    // Parents: wrong length, out of range.
    let parents = [-1i32; 30];
    let s = unsafe {
        fill(
            null_mut(),
            pp,
            pl,
            mp,
            ml,
            frames,
            31,
            parents.as_ptr(),
            30,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            null_mut(),
            0,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, BAD_SHAPE);
    let mut parents = [0i32; 31];
    parents[0] = -1;
    parents[4] = 99;
    let s = unsafe {
        fill(
            null_mut(),
            pp,
            pl,
            mp,
            ml,
            frames,
            31,
            parents.as_ptr(),
            31,
            &opts,
            opp,
            opl,
            ofp,
            ofl,
            null_mut(),
            0,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, INVALID_VALUE);
}

// ---------------------------------------------------------------------------------------------
// Repair

struct Result_(H);

impl Drop for Result_ {
    fn drop(&mut self) {
        unsafe { f!(mab_repair_result_free: fn(H))(self.0) };
    }
}

#[test]
fn repair_through_the_abi() {
    let repair = repair_fn();
    let counts =
        f!(mab_repair_result_counts: fn(H, *mut RepairCounts, *mut c_char, usize) -> Status);
    let arrays = f!(mab_repair_result_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut u8, usize, *mut c_char, usize) -> Status);
    let bone =
        f!(mab_repair_result_bone: fn(H, usize, *mut BoneReport, *mut c_char, usize) -> Status);
    let bone_name = f!(mab_repair_result_bone_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let unmapped_name = f!(mab_repair_result_unmapped_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let json = f!(mab_repair_result_report_json: fn(H, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let defaults = f!(mab_repair_options_default: fn(*mut RepairOptions) -> Status);
    let mut opts = RepairOptions::default();
    assert_eq!(unsafe { defaults(&mut opts) }, OK);
    assert_eq!(opts.mask_descendants, 1);
    assert_eq!(unsafe { defaults(null_mut()) }, NULL_ARGUMENT);

    for file in [
        "cmu/subjects/02/02_01.amc",
        "cmu/bvh/08_01_1.bvh",
        "cmu/bvh/131_01.bvh",
    ] {
        let m = read_motion(&data().join(file));
        let info = motion_info(&m);
        let skel = motion_skeleton(&m);
        let (rot, tr) = pose_arrays(&m, &info);
        let names: Vec<String> = (0..info.joints).map(|j| joint_name(&skel, j)).collect();
        // The left elbow's bone (ASF lhumerus / BVH LeftArm, LeftShoulder in 3dsMax names).
        let arm = ["lhumerus", "LeftArm", "LeftShoulder"]
            .iter()
            .find_map(|n| names.iter().position(|x| x == n))
            .unwrap();
        let mut mask = vec![1u8; info.frames * info.joints];
        for f in 100..140 {
            mask[f * info.joints + arm] = 0;
        }
        let mut h: H = null_mut();
        let mut e = Err::new();
        let s = unsafe {
            repair(
                null_mut(),
                skel.0,
                rot.as_ptr(),
                rot.len(),
                tr.as_ptr(),
                tr.len(),
                mask.as_ptr(),
                mask.len(),
                info.frames,
                null(),
                0,
                &opts,
                &mut h,
                e.p(),
                e.len(),
            )
        };
        assert_eq!(s, OK, "{file}: {}", e.text());
        let r = Result_(h);
        let mut cn = RepairCounts::default();
        assert_eq!(unsafe { counts(r.0, &mut cn, e.p(), e.len()) }, OK);
        assert_eq!((cn.frames, cn.joints), (info.frames, info.joints));
        assert!(
            cn.changed > 0 && cn.filled > 0 && cn.bones > 0,
            "{file}: {cn:?}"
        );
        let mut rr = vec![0f32; rot.len()];
        let mut tt = vec![0f32; tr.len()];
        let mut ch = vec![0u8; mask.len()];
        assert_eq!(
            unsafe {
                arrays(
                    r.0,
                    rr.as_mut_ptr(),
                    rr.len(),
                    tt.as_mut_ptr(),
                    tt.len(),
                    ch.as_mut_ptr(),
                    ch.len(),
                    e.p(),
                    e.len(),
                )
            },
            OK
        );
        for f in 0..info.frames {
            for j in 0..info.joints {
                let k = f * info.joints + j;
                if ch[k] == 1 {
                    assert!(
                        (100..140).contains(&f),
                        "{file}: frame {f} joint {j} changed outside the gap"
                    );
                } else {
                    let q = &rot[4 * k..4 * k + 4];
                    let g = &rr[4 * k..4 * k + 4];
                    let dot: f32 = q.iter().zip(g).map(|(a, b)| a * b).sum();
                    assert!(
                        dot.abs() > 1.0 - 1e-5,
                        "{file}: unchanged rotation differs at {f},{j}"
                    );
                }
            }
        }
        assert!((100..140).any(|f| ch[f * info.joints + arm] == 1));
        assert_eq!(tt, tr, "{file}: the root was not masked");
        let mut b = BoneReport::default();
        assert_eq!(unsafe { bone(r.0, 0, &mut b, e.p(), e.len()) }, OK);
        assert!(
            b.frames_filled > 0 && b.max_mm >= b.mean_mm && b.reference_mm > 0.0,
            "{b:?}"
        );
        assert_eq!(
            unsafe { bone(r.0, cn.bones, &mut b, e.p(), e.len()) },
            UNKNOWN_JOINT
        );
        let mut buf = [0 as c_char; 64];
        assert_eq!(
            unsafe { bone_name(r.0, 0, buf.as_mut_ptr(), 64, null_mut(), e.p(), e.len()) },
            OK
        );
        assert_eq!(
            unsafe {
                unmapped_name(
                    r.0,
                    cn.unmapped,
                    buf.as_mut_ptr(),
                    64,
                    null_mut(),
                    e.p(),
                    e.len(),
                )
            },
            UNKNOWN_JOINT
        );
        let mut len = 0usize;
        assert_eq!(
            unsafe { json(r.0, null_mut(), 0, &mut len, e.p(), e.len()) },
            OK
        );
        let mut text = vec![0 as c_char; len + 1];
        assert_eq!(
            unsafe {
                json(
                    r.0,
                    text.as_mut_ptr(),
                    text.len(),
                    null_mut(),
                    e.p(),
                    e.len(),
                )
            },
            OK
        );
        let report = unsafe { CStr::from_ptr(text.as_ptr()) }
            .to_str()
            .unwrap()
            .to_string();
        assert!(
            report.contains("\"bones\"") && report.contains("\"joint_map\":\"rig-points\""),
            "{report}"
        );
        // NULL handles.
        assert_eq!(
            unsafe { counts(null_mut(), &mut cn, e.p(), e.len()) },
            NULL_ARGUMENT
        );
        assert_eq!(
            unsafe { counts(r.0, null_mut(), e.p(), e.len()) },
            NULL_ARGUMENT
        );
        assert_eq!(
            unsafe {
                arrays(
                    null_mut(),
                    null_mut(),
                    0,
                    null_mut(),
                    0,
                    null_mut(),
                    0,
                    e.p(),
                    e.len(),
                )
            },
            NULL_ARGUMENT
        );
        assert_eq!(
            unsafe {
                arrays(
                    r.0,
                    rr.as_mut_ptr(),
                    3,
                    null_mut(),
                    0,
                    null_mut(),
                    0,
                    e.p(),
                    e.len(),
                )
            },
            BAD_SHAPE
        );
        assert_eq!(
            unsafe { bone(null_mut(), 0, &mut b, e.p(), e.len()) },
            NULL_ARGUMENT
        );
        assert_eq!(
            unsafe { json(null_mut(), null_mut(), 0, &mut len, e.p(), e.len()) },
            NULL_ARGUMENT
        );
    }
}

fn joint_name(s: &Skel, j: usize) -> String {
    let name = f!(mab_skeleton_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let mut buf = [0 as c_char; 128];
    assert_eq!(
        unsafe { name(s.0, j, buf.as_mut_ptr(), 128, null_mut(), null_mut(), 0) },
        OK
    );
    unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_str()
        .unwrap()
        .to_string()
}

#[test]
fn repair_misuse() {
    let repair = repair_fn();
    let m = read_motion(&data().join("cmu/subjects/02/02_01.amc"));
    let info = motion_info(&m);
    let skel = motion_skeleton(&m);
    let (rot, tr) = pose_arrays(&m, &info);
    let mask = vec![1u8; info.frames * info.joints];
    let mut e = Err::new();
    let mut h: H = null_mut();
    let call = |sk: H,
                r: *const f32,
                rl: usize,
                t: *const f32,
                tl: usize,
                mk: *const u8,
                ml: usize,
                map: *const i32,
                mapl: usize,
                o: *const RepairOptions,
                out: *mut H,
                e: &mut Err| unsafe {
        repair(
            null_mut(),
            sk,
            r,
            rl,
            t,
            tl,
            mk,
            ml,
            info.frames,
            map,
            mapl,
            o,
            out,
            e.p(),
            e.len(),
        )
    };
    let (rp, rl, tp, tl, mp, ml) = (
        rot.as_ptr(),
        rot.len(),
        tr.as_ptr(),
        tr.len(),
        mask.as_ptr(),
        mask.len(),
    );
    // Nothing masked: nothing changes.
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            mp,
            ml,
            null(),
            0,
            null(),
            &mut h,
            &mut e
        ),
        OK,
        "{}",
        e.text()
    );
    let r = Result_(h);
    let counts =
        f!(mab_repair_result_counts: fn(H, *mut RepairCounts, *mut c_char, usize) -> Status);
    let mut cn = RepairCounts::default();
    assert_eq!(unsafe { counts(r.0, &mut cn, null_mut(), 0) }, OK);
    assert_eq!((cn.changed, cn.filled, cn.bones), (0, 0, 0));
    let mut h2: H = null_mut();
    assert_eq!(
        call(
            null_mut(),
            rp,
            rl,
            tp,
            tl,
            mp,
            ml,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        NULL_ARGUMENT
    );
    assert_eq!(
        call(
            skel.0,
            null(),
            rl,
            tp,
            tl,
            mp,
            ml,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        NULL_ARGUMENT
    );
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            null(),
            tl,
            mp,
            ml,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        NULL_ARGUMENT
    );
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            null(),
            ml,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        NULL_ARGUMENT
    );
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            mp,
            ml,
            null(),
            0,
            null(),
            null_mut(),
            &mut e
        ),
        NULL_ARGUMENT
    );
    assert_eq!(
        call(
            skel.0,
            rp,
            rl - 4,
            tp,
            tl,
            mp,
            ml,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        BAD_SHAPE
    );
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl + 3,
            mp,
            ml,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        BAD_SHAPE
    );
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            mp,
            ml - 1,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        BAD_SHAPE
    );
    let mut nan = rot.clone();
    nan[4 * 5 + 2] = f32::NAN;
    assert_eq!(
        call(
            skel.0,
            nan.as_ptr(),
            rl,
            tp,
            tl,
            mp,
            ml,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        INVALID_VALUE
    );
    assert!(e.text().contains("frame 0"), "{}", e.text());
    let zero = vec![0u8; ml];
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            zero.as_ptr(),
            ml,
            null(),
            0,
            null(),
            &mut h2,
            &mut e
        ),
        NOTHING_OBSERVED,
        "{}",
        e.text()
    );
    let mut gap = mask.clone();
    for f in 10..20 {
        gap[f * info.joints + 19] = 0;
    }
    // A caller map against CMU's 31 joints: wrong length, out of range.
    let short = [0i32; 30];
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            gap.as_ptr(),
            ml,
            short.as_ptr(),
            30,
            null(),
            &mut h2,
            &mut e
        ),
        BAD_SHAPE
    );
    let mut far: Vec<i32> = (0..31).collect();
    far[3] = 500;
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            gap.as_ptr(),
            ml,
            far.as_ptr(),
            31,
            null(),
            &mut h2,
            &mut e
        ),
        UNKNOWN_JOINT
    );
    // An identity map (the ASF points are CMU's joints) works.
    let id: Vec<i32> = (0..31).collect();
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            gap.as_ptr(),
            ml,
            id.as_ptr(),
            31,
            null(),
            &mut h2,
            &mut e
        ),
        OK,
        "{}",
        e.text()
    );
    let r2 = Result_(h2);
    drop(r2);
    let mab = RepairOptions {
        fill: FillOptions {
            method: 3,
            ..fill_defaults()
        },
        mask_descendants: 1,
    };
    let mut h3: H = null_mut();
    assert_eq!(
        call(
            skel.0,
            rp,
            rl,
            tp,
            tl,
            gap.as_ptr(),
            ml,
            null(),
            0,
            &mab,
            &mut h3,
            &mut e
        ),
        MODEL_REQUIRED
    );
    assert!(h3.is_null());
    unsafe { f!(mab_repair_result_free: fn(H))(null_mut()) };
}

// ---------------------------------------------------------------------------------------------
// Joint maps

type SkeletonMapFn = unsafe extern "C" fn(H, H, *mut i32, usize, *mut c_char, usize) -> Status;

fn skeleton_map_fn() -> SkeletonMapFn {
    f!(mab_skeleton_map: fn(H, H, *mut i32, usize, *mut c_char, usize) -> Status)
}

fn point_name(s: &Skel, p: usize) -> String {
    let name = f!(mab_skeleton_point_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let mut buf = [0 as c_char; 128];
    assert_eq!(
        unsafe { name(s.0, p, buf.as_mut_ptr(), 128, null_mut(), null_mut(), 0) },
        OK
    );
    unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_str()
        .unwrap()
        .to_string()
}

/// The built-in map of `skel` onto `model`'s joints (NULL = CMU's 31), as rig point names.
fn mapped_names(model: H, skel: &Skel) -> (Vec<i32>, Vec<Option<String>>) {
    let map = skeleton_map_fn();
    let mut out = vec![-7i32; 31];
    let mut e = Err::new();
    let s = unsafe { map(model, skel.0, out.as_mut_ptr(), out.len(), e.p(), e.len()) };
    assert_eq!(s, OK, "{}", e.text());
    let names = out
        .iter()
        .map(|&p| (p >= 0).then(|| point_name(skel, p as usize)))
        .collect();
    (out, names)
}

#[test]
fn skeleton_map_on_asf_and_both_cgspeed_namings() {
    let cmu = mab_motion::masks::CMU_JOINTS;
    let at = |name: &str| cmu.iter().position(|n| *n == name).unwrap();
    // An ASF skeleton: its points are the bones' ends, named by bone.
    let asf = read_motion(&data().join("cmu/subjects/02/02_01.amc"));
    let asf_skel = motion_skeleton(&asf);
    let (_, names) = mapped_names(null_mut(), &asf_skel);
    for (m, n) in names.iter().enumerate() {
        assert_eq!(n.as_deref(), Some(cmu[m]), "ASF joint {m}");
    }
    // cgspeed, both namings: an ASF bone's end is the next BVH joint's origin, a leaf bone's
    // end its End Site.
    let cases: [(&str, [(&str, &str); 6]); 2] = [
        (
            "cmu/bvh/08_01_1.bvh",
            [
                ("root", "Hips"),
                ("lfemur", "LeftLeg"),
                ("ltibia", "LeftFoot"),
                ("ltoes", "LeftToeBase_end"),
                ("rhumerus", "RightForeArm"),
                ("head", "Head_end"),
            ],
        ),
        (
            "cmu/bvh/131_01.bvh",
            [
                ("root", "Hips"),
                ("lfemur", "LeftKnee"),
                ("ltibia", "LeftAnkle"),
                ("ltoes", "LeftToe_end"),
                ("rhumerus", "RightElbow"),
                ("head", "Head_end"),
            ],
        ),
    ];
    let model = load_model(tiny_model_file());
    for (file, expected) in cases {
        let m = read_motion(&data().join(file));
        let skel = motion_skeleton(&m);
        let (map, names) = mapped_names(null_mut(), &skel);
        assert!(map.iter().all(|p| *p >= 0), "{file}: {names:?}");
        for (joint, point) in expected {
            assert_eq!(names[at(joint)].as_deref(), Some(point), "{file}: {joint}");
        }
        // Distinct joints get distinct points.
        let mut sorted = map.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), 31, "{file}: {names:?}");
        // A model of CMU's joints maps the same way as NULL.
        assert_eq!(mapped_names(model.0, &skel).0, map, "{file}");
    }
}

/// `mab_repair` with no joint map and with the map `mab_skeleton_map` returns gives the same
/// repair, bit for bit: the two use one rule.
#[test]
fn skeleton_map_is_the_map_repair_uses() {
    let model = load_model(tiny_model_file());
    let arrays = f!(mab_repair_result_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut u8, usize, *mut c_char, usize) -> Status);
    let json = f!(mab_repair_result_report_json: fn(H, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let mut opts = RepairOptions::default();
    assert_eq!(
        unsafe { f!(mab_repair_options_default: fn(*mut RepairOptions) -> Status)(&mut opts) },
        OK
    );
    opts.fill.method = 3;
    for (file, bone) in [
        ("cmu/subjects/02/02_01.amc", "lhumerus"),
        ("cmu/bvh/08_01_1.bvh", "LeftArm"),
        ("cmu/bvh/131_01.bvh", "LeftShoulder"),
    ] {
        let m = read_motion(&data().join(file));
        let info = motion_info(&m);
        let skel = motion_skeleton(&m);
        let (rot, tr) = pose_arrays(&m, &info);
        let arm = (0..info.joints)
            .find(|&j| joint_name(&skel, j) == bone)
            .unwrap();
        let mut mask = vec![1u8; info.frames * info.joints];
        for f in 60..100 {
            mask[f * info.joints + arm] = 0;
        }
        let (map, _) = mapped_names(model.0, &skel);
        let run = |joint_map: Option<&[i32]>| -> (Vec<f32>, String) {
            let mut h: H = null_mut();
            let mut e = Err::new();
            let (jm, jl) = joint_map.map_or((null(), 0), |m| (m.as_ptr(), m.len()));
            let s = unsafe {
                repair_fn()(
                    model.0,
                    skel.0,
                    rot.as_ptr(),
                    rot.len(),
                    tr.as_ptr(),
                    tr.len(),
                    mask.as_ptr(),
                    mask.len(),
                    info.frames,
                    jm,
                    jl,
                    &opts,
                    &mut h,
                    e.p(),
                    e.len(),
                )
            };
            assert_eq!(s, OK, "{file}: {}", e.text());
            let r = Result_(h);
            let mut out = vec![0f32; rot.len()];
            let s = unsafe {
                arrays(
                    r.0,
                    out.as_mut_ptr(),
                    out.len(),
                    null_mut(),
                    0,
                    null_mut(),
                    0,
                    e.p(),
                    e.len(),
                )
            };
            assert_eq!(s, OK);
            let mut len = 0usize;
            assert_eq!(
                unsafe { json(r.0, null_mut(), 0, &mut len, null_mut(), 0) },
                OK
            );
            let mut text = vec![0 as c_char; len + 1];
            assert_eq!(
                unsafe {
                    json(
                        r.0,
                        text.as_mut_ptr(),
                        text.len(),
                        null_mut(),
                        null_mut(),
                        0,
                    )
                },
                OK
            );
            let text = unsafe { CStr::from_ptr(text.as_ptr()) }
                .to_string_lossy()
                .into_owned();
            (out, text)
        };
        let (builtin, report) = run(None);
        let (caller, caller_report) = run(Some(&map));
        assert!(
            caller_report.contains("\"joint_map\":\"caller\""),
            "{caller_report}"
        );
        assert!(!report.contains("\"joint_map\":\"caller\""), "{report}");
        assert_eq!(
            builtin.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            caller.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            "{file}: the built-in map and mab_skeleton_map's differ"
        );
        assert_ne!(builtin, rot, "{file}: nothing was repaired");
    }
}

#[test]
fn skeleton_map_misuse() {
    let map = skeleton_map_fn();
    let m = read_motion(&data().join("cmu/bvh/08_01_1.bvh"));
    let skel = motion_skeleton(&m);
    let model = load_model(tiny_model_file());
    let mut e = Err::new();
    let mut out = vec![-7i32; 32];
    unsafe {
        for len in [30, 32, 0] {
            assert_eq!(
                map(null_mut(), skel.0, out.as_mut_ptr(), len, e.p(), e.len()),
                BAD_SHAPE
            );
            assert!(e.text().contains("31"), "{}", e.text());
            assert_eq!(
                map(model.0, skel.0, out.as_mut_ptr(), len, e.p(), e.len()),
                BAD_SHAPE
            );
        }
        assert_eq!(
            map(null_mut(), null_mut(), out.as_mut_ptr(), 31, e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert_eq!(
            map(null_mut(), skel.0, null_mut(), 31, e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert!(out.iter().all(|v| *v == -7), "written on failure");
        // A rig whose names and layout no rule knows maps nothing.
        let names = [c("pelvis"), c("knee")];
        let ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
        let parents = [-1i32, 0];
        let offsets = [0.0f32, 1.0, 0.0, 0.0, -0.5, 0.0];
        let mut h: H = null_mut();
        let s = skeleton_new()(
            ptrs.as_ptr(),
            2,
            parents.as_ptr(),
            2,
            offsets.as_ptr(),
            6,
            null(),
            0,
            null(),
            0,
            &mut h,
            e.p(),
            e.len(),
        );
        assert_eq!(s, OK, "{}", e.text());
        let foreign = Skel(h);
        for model in [null_mut(), model.0] {
            assert_eq!(
                map(model, foreign.0, out.as_mut_ptr(), 31, e.p(), e.len()),
                UNKNOWN_JOINT
            );
            assert!(e.text().contains("pass a joint map"), "{}", e.text());
        }
        assert!(out.iter().all(|v| *v == -7), "written on failure");
        // NULL message buffers are allowed.
        assert_eq!(
            map(null_mut(), foreign.0, out.as_mut_ptr(), 31, null_mut(), 0),
            UNKNOWN_JOINT
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Detect

#[test]
fn detect_through_the_abi() {
    let detect = f!(mab_detect: fn(*const f32, usize, *const u8, usize, usize, usize, *const i32, usize, f64, *const DetectOptions, *mut H, *mut c_char, usize) -> Status);
    let count = f!(mab_ranges_count: fn(H, *mut usize, *mut c_char, usize) -> Status);
    let get = f!(mab_ranges_get: fn(H, usize, *mut Range, *mut c_char, usize) -> Status);
    let free = f!(mab_ranges_free: fn(H));
    let defaults = f!(mab_detect_options_default: fn(*mut DetectOptions) -> Status);
    let mut o = DetectOptions::default();
    assert_eq!(unsafe { defaults(&mut o) }, OK);
    assert_eq!((o.spikes, o.frozen, o.bone_lengths), (1, 1, 1));
    let frames = 600;
    let mut p = take(frames);
    // A 6 cm jump of the left wrist (point 20) at frame 300.
    p[3 * (300 * 31 + 20)] += 0.06;
    let mut h: H = null_mut();
    let mut e = Err::new();
    unsafe {
        let s = detect(
            p.as_ptr(),
            p.len(),
            null(),
            0,
            frames,
            31,
            null(),
            0,
            120.0,
            &o,
            &mut h,
            e.p(),
            e.len(),
        );
        assert_eq!(s, OK, "{}", e.text());
        let mut n = 0usize;
        assert_eq!(count(h, &mut n, e.p(), e.len()), OK);
        let ranges: Vec<Range> = (0..n)
            .map(|i| {
                let mut r = Range::default();
                assert_eq!(get(h, i, &mut r, e.p(), e.len()), OK);
                r
            })
            .collect();
        assert!(
            ranges.iter().any(|r| r.kind == 0
                && r.point == 20
                && r.first_frame <= 300
                && r.last_frame >= 300),
            "{ranges:?}"
        );
        let mut r = Range::default();
        assert_eq!(get(h, n, &mut r, e.p(), e.len()), BAD_SHAPE);
        assert_eq!(get(h, 0, null_mut(), e.p(), e.len()), NULL_ARGUMENT);
        assert_eq!(count(null_mut(), &mut n, e.p(), e.len()), NULL_ARGUMENT);
        free(h);
        free(null_mut());
        let mut h2: H = null_mut();
        assert_eq!(
            detect(
                null(),
                0,
                null(),
                0,
                frames,
                31,
                null(),
                0,
                120.0,
                &o,
                &mut h2,
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT
        );
        assert_eq!(
            detect(
                p.as_ptr(),
                p.len(),
                null(),
                0,
                frames,
                31,
                null(),
                0,
                120.0,
                &o,
                null_mut(),
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT
        );
        assert_eq!(
            detect(
                p.as_ptr(),
                p.len() - 1,
                null(),
                0,
                frames,
                31,
                null(),
                0,
                120.0,
                &o,
                &mut h2,
                e.p(),
                e.len()
            ),
            BAD_SHAPE
        );
        assert_eq!(
            detect(
                p.as_ptr(),
                30 * 3 * frames,
                null(),
                0,
                frames,
                30,
                null(),
                0,
                120.0,
                &o,
                &mut h2,
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT,
            "30 points need parents"
        );
        assert_eq!(
            detect(
                p.as_ptr(),
                p.len(),
                null(),
                0,
                frames,
                31,
                null(),
                0,
                0.0,
                &o,
                &mut h2,
                e.p(),
                e.len()
            ),
            INVALID_VALUE
        );
        let bad = DetectOptions {
            spike_threshold: f64::NAN,
            ..o
        };
        assert_eq!(
            detect(
                p.as_ptr(),
                p.len(),
                null(),
                0,
                frames,
                31,
                null(),
                0,
                120.0,
                &bad,
                &mut h2,
                e.p(),
                e.len()
            ),
            INVALID_VALUE
        );
        // A NaN under the mask is not read; an observed one is an error.
        let mut nan = p.clone();
        nan[3 * (50 * 31 + 7)] = f32::NAN;
        assert_eq!(
            detect(
                nan.as_ptr(),
                p.len(),
                null(),
                0,
                frames,
                31,
                null(),
                0,
                120.0,
                &o,
                &mut h2,
                e.p(),
                e.len()
            ),
            INVALID_VALUE
        );
        let mut mask = vec![1u8; frames * 31];
        mask[50 * 31 + 7] = 0;
        let s = detect(
            nan.as_ptr(),
            p.len(),
            mask.as_ptr(),
            mask.len(),
            frames,
            31,
            null(),
            0,
            120.0,
            &o,
            &mut h2,
            e.p(),
            e.len(),
        );
        assert_eq!(s, OK, "{}", e.text());
        free(h2);
        let none = vec![0u8; frames * 31];
        let s = detect(
            nan.as_ptr(),
            p.len(),
            none.as_ptr(),
            none.len(),
            frames,
            31,
            null(),
            0,
            120.0,
            &o,
            &mut h2,
            e.p(),
            e.len(),
        );
        assert_eq!(s, OK, "an all-missing take has nothing suspicious");
        let mut n = 9usize;
        assert_eq!(count(h2, &mut n, e.p(), e.len()), OK);
        assert_eq!(n, 0);
        free(h2);
    }
}

// ---------------------------------------------------------------------------------------------
// Models

struct Model(H);

impl Drop for Model {
    fn drop(&mut self) {
        unsafe { f!(mab_model_free: fn(H))(self.0) };
    }
}

/// A small seeded (untrained) model of CMU's 31 joints with real normalisation statistics:
/// it exercises every model call without waiting for the trained default.
fn tiny_model_file() -> &'static Path {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| small_model_file(None, "tiny"))
}

/// [`tiny_model_file`]'s network, with another dropout when given.
fn small_model_file(dropout: Option<f32>, tag: &str) -> PathBuf {
    let path =
        std::env::temp_dir().join(format!("mab-abi-{tag}-{}.safetensors", std::process::id()));
    std::fs::write(&path, small_model_bytes(dropout)).unwrap();
    path
}

fn load_model(path: &Path) -> Model {
    let load = f!(mab_model_load_file: fn(*const c_char, *mut H, *mut c_char, usize) -> Status);
    let p = c(path.to_str().unwrap());
    let mut h: H = null_mut();
    let mut e = Err::new();
    assert_eq!(
        unsafe { load(p.as_ptr(), &mut h, e.p(), e.len()) },
        OK,
        "{}",
        e.text()
    );
    Model(h)
}

#[test]
fn models_load_describe_save() {
    let load_default = f!(mab_model_load_default: fn(*mut H, *mut c_char, usize) -> Status);
    let load_file =
        f!(mab_model_load_file: fn(*const c_char, *mut H, *mut c_char, usize) -> Status);
    let load_bytes =
        f!(mab_model_load_bytes: fn(*const u8, usize, *mut H, *mut c_char, usize) -> Status);
    let info = f!(mab_model_get_info: fn(H, *mut ModelInfo, *mut c_char, usize) -> Status);
    let name = f!(mab_model_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let parents = f!(mab_model_parents: fn(H, *mut i32, usize, *mut c_char, usize) -> Status);
    let training = f!(mab_model_training_json: fn(H, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let save = f!(mab_model_save: fn(H, *const c_char, *mut c_char, usize) -> Status);
    let mut e = Err::new();
    let mut h: H = null_mut();
    unsafe {
        // The default: either embedded, or the documented status with a message.
        match load_default(&mut h, e.p(), e.len()) {
            OK => drop(Model(h)),
            NO_DEFAULT_MODEL => {
                assert!(h.is_null());
                assert!(e.text().contains("embeds no default model"), "{}", e.text());
            }
            s => panic!("mab_model_load_default: {s} {}", e.text()),
        }
        assert_eq!(load_default(null_mut(), e.p(), e.len()), NULL_ARGUMENT);

        let path = tiny_model_file();
        let m = load_model(path);
        let mut i = ModelInfo::default();
        assert_eq!(info(m.0, &mut i, e.p(), e.len()), OK);
        assert_eq!((i.joints, i.window, i.fps), (31, 32, 120.0));
        assert!(i.parameters > 10_000, "{i:?}");
        let mut buf = [0 as c_char; 32];
        assert_eq!(
            name(m.0, 18, buf.as_mut_ptr(), 32, null_mut(), e.p(), e.len()),
            OK
        );
        assert_eq!(CStr::from_ptr(buf.as_ptr()).to_str().unwrap(), "lhumerus");
        assert_eq!(
            name(m.0, 31, buf.as_mut_ptr(), 32, null_mut(), e.p(), e.len()),
            UNKNOWN_JOINT
        );
        let mut pr = [0i32; 31];
        assert_eq!(parents(m.0, pr.as_mut_ptr(), 31, e.p(), e.len()), OK);
        assert_eq!((pr[0], pr[18], pr[23]), (-1, 17, 20));
        assert_eq!(parents(m.0, pr.as_mut_ptr(), 30, e.p(), e.len()), BAD_SHAPE);
        let mut len = 0;
        assert_eq!(training(m.0, null_mut(), 0, &mut len, e.p(), e.len()), OK);
        assert!(len >= 4);

        // Save, then load the bytes back: the same description.
        let out =
            std::env::temp_dir().join(format!("mab-abi-saved-{}.safetensors", std::process::id()));
        let outc = c(out.to_str().unwrap());
        assert_eq!(save(m.0, outc.as_ptr(), e.p(), e.len()), OK, "{}", e.text());
        let bytes = std::fs::read(&out).unwrap();
        let mut h2: H = null_mut();
        assert_eq!(
            load_bytes(bytes.as_ptr(), bytes.len(), &mut h2, e.p(), e.len()),
            OK,
            "{}",
            e.text()
        );
        let m2 = Model(h2);
        let mut i2 = ModelInfo::default();
        assert_eq!(info(m2.0, &mut i2, e.p(), e.len()), OK);
        assert_eq!(
            (i2.joints, i2.window, i2.parameters),
            (i.joints, i.window, i.parameters)
        );
        let bad_dir = c("/nonexistent-dir/x.safetensors");
        assert_eq!(save(m.0, bad_dir.as_ptr(), e.p(), e.len()), IO);
        assert_eq!(save(m.0, null(), e.p(), e.len()), NULL_ARGUMENT);
        assert_eq!(
            save(null_mut(), outc.as_ptr(), e.p(), e.len()),
            NULL_ARGUMENT
        );

        // Corrupt input: a flipped byte, a truncated file, garbage, nothing.
        let mut flipped = bytes.clone();
        let at = flipped.len() - 100;
        flipped[at] ^= 0x40;
        let mut h3: H = null_mut();
        assert_eq!(
            load_bytes(flipped.as_ptr(), flipped.len(), &mut h3, e.p(), e.len()),
            CORRUPT_MODEL,
            "{}",
            e.text()
        );
        assert_eq!(
            load_bytes(bytes.as_ptr(), bytes.len() / 2, &mut h3, e.p(), e.len()),
            CORRUPT_MODEL
        );
        let junk = b"not a model";
        assert_eq!(
            load_bytes(junk.as_ptr(), junk.len(), &mut h3, e.p(), e.len()),
            CORRUPT_MODEL
        );
        assert_eq!(
            load_bytes(null(), 10, &mut h3, e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert_eq!(
            load_bytes(bytes.as_ptr(), bytes.len(), null_mut(), e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert!(h3.is_null());
        let missing = c("/nonexistent-dir/none.safetensors");
        assert_eq!(load_file(missing.as_ptr(), &mut h3, e.p(), e.len()), IO);
        assert_eq!(load_file(null(), &mut h3, e.p(), e.len()), NULL_ARGUMENT);
        assert_eq!(info(null_mut(), &mut i, e.p(), e.len()), NULL_ARGUMENT);
        assert_eq!(info(m.0, null_mut(), e.p(), e.len()), NULL_ARGUMENT);
        f!(mab_model_free: fn(H))(null_mut());
        std::fs::remove_file(&out).ok();
    }
}

#[test]
fn network_fill_and_eight_threads_agree() {
    let m = load_model(tiny_model_file());
    let frames = 300;
    let p = take(frames);
    let mask = gap_mask(frames, 100..140);
    let opts = FillOptions {
        method: 3,
        ..fill_defaults()
    };
    let single = fill_ok(m.0, &p, &mask, frames, &opts);
    for (k, o) in mask.iter().enumerate() {
        assert_eq!(single.filled[k], 1 - o);
        if *o == 1 {
            assert_eq!(single.positions[3 * k..3 * k + 3], p[3 * k..3 * k + 3]);
        } else {
            assert!(single.positions[3 * k..3 * k + 3]
                .iter()
                .all(|v| v.is_finite()));
            assert!(single.confidence[k] > 0.0 && single.confidence[k] <= 1.0);
        }
    }
    let handle = m.0 as usize;
    let results: Vec<Filled> = std::thread::scope(|s| {
        let jobs: Vec<_> = (0..8)
            .map(|_| {
                let (p, mask) = (&p, &mask);
                s.spawn(move || fill_ok(handle as H, p, mask, frames, &opts))
            })
            .collect();
        jobs.into_iter().map(|j| j.join().unwrap()).collect()
    });
    for r in &results {
        assert_eq!(
            r.positions.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            single
                .positions
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        );
        assert_eq!(r.confidence, single.confidence);
        assert_eq!(r.filled, single.filled);
    }
    // The wrong joint count for the model.
    let fill = fill_fn();
    let mut e = Err::new();
    let mut out = vec![0f32; frames * 30 * 3];
    let mut of = vec![0u8; frames * 30];
    let s = unsafe {
        fill(
            m.0,
            p.as_ptr(),
            frames * 30 * 3,
            mask.as_ptr(),
            frames * 30,
            frames,
            30,
            null(),
            0,
            &opts,
            out.as_mut_ptr(),
            out.len(),
            of.as_mut_ptr(),
            of.len(),
            null_mut(),
            0,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, BAD_SHAPE, "{}", e.text());
    let bad = FillOptions {
        confidence_passes: 1,
        ..opts
    };
    let s = unsafe {
        fill(
            m.0,
            p.as_ptr(),
            p.len(),
            mask.as_ptr(),
            mask.len(),
            frames,
            31,
            null(),
            0,
            &bad,
            out.as_mut_ptr(),
            p.len().min(out.len()),
            of.as_mut_ptr(),
            of.len(),
            null_mut(),
            0,
            e.p(),
            e.len(),
        )
    };
    assert!(s == INVALID_VALUE || s == BAD_SHAPE);
    // Repair with the network maps the ASF rig by name.
    let motion = read_motion(&data().join("cmu/subjects/02/02_01.amc"));
    let info = motion_info(&motion);
    let skel = motion_skeleton(&motion);
    let (rot, tr) = pose_arrays(&motion, &info);
    let mut jm = vec![1u8; info.frames * info.joints];
    for f in 50..80 {
        jm[f * info.joints + 19] = 0;
    }
    let ro = RepairOptions {
        fill: opts,
        mask_descendants: 1,
    };
    let mut h: H = null_mut();
    let s = unsafe {
        repair_fn()(
            m.0,
            skel.0,
            rot.as_ptr(),
            rot.len(),
            tr.as_ptr(),
            tr.len(),
            jm.as_ptr(),
            jm.len(),
            info.frames,
            null(),
            0,
            &ro,
            &mut h,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK, "{}", e.text());
    drop(Result_(h));
}

/// The network's confidence comes from seeded dropout passes: asking for it leaves the fill
/// as it is, the same passes give the same numbers, other pass counts other numbers, and a
/// model without dropout cannot give it.
#[test]
fn network_confidence_from_dropout_passes() {
    let m = load_model(tiny_model_file());
    let frames = 200;
    let p = take(frames);
    let mask = gap_mask(frames, 80..130);
    let opts = FillOptions {
        method: 3,
        ..fill_defaults()
    };
    assert_eq!(opts.confidence_passes, 8);
    let with = fill_ok(m.0, &p, &mask, frames, &opts);
    let again = fill_ok(m.0, &p, &mask, frames, &opts);
    assert_eq!(with.confidence, again.confidence);
    // Without the confidence output: the same positions, bit for bit.
    let fill = fill_fn();
    let mut plain = vec![0f32; p.len()];
    let mut filled = vec![0u8; mask.len()];
    let mut e = Err::new();
    let s = unsafe {
        fill(
            m.0,
            p.as_ptr(),
            p.len(),
            mask.as_ptr(),
            mask.len(),
            frames,
            31,
            null(),
            0,
            &opts,
            plain.as_mut_ptr(),
            plain.len(),
            filled.as_mut_ptr(),
            filled.len(),
            null_mut(),
            0,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK, "{}", e.text());
    assert_eq!(
        plain.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        with.positions
            .iter()
            .map(|v| v.to_bits())
            .collect::<Vec<_>>()
    );
    let mut gap = Vec::new();
    for (k, o) in mask.iter().enumerate() {
        if *o == 1 {
            assert_eq!(with.confidence[k], 1.0);
        } else {
            let c = with.confidence[k];
            assert!(c > 0.0 && c < 1.0, "sample {k}: {c}");
            gap.push(c);
        }
    }
    // An untrained network is unsure: its dropout moves the filled points by millimetres at
    // least, so no filled sample is near certainty.
    assert!(gap.iter().all(|c| *c < 0.999), "{gap:?}");
    let fewer = fill_ok(
        m.0,
        &p,
        &mask,
        frames,
        &FillOptions {
            confidence_passes: 3,
            ..opts
        },
    );
    assert_eq!(fewer.positions, with.positions);
    assert_ne!(fewer.confidence, with.confidence);
    // No dropout, no confidence; the fill alone still works.
    let rigid = load_model(&small_model_file(Some(0.0), "nodropout"));
    let mut out = vec![0f32; p.len()];
    let mut conf = vec![0f32; mask.len()];
    let s = unsafe {
        fill(
            rigid.0,
            p.as_ptr(),
            p.len(),
            mask.as_ptr(),
            mask.len(),
            frames,
            31,
            null(),
            0,
            &opts,
            out.as_mut_ptr(),
            out.len(),
            filled.as_mut_ptr(),
            filled.len(),
            conf.as_mut_ptr(),
            conf.len(),
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, INVALID_VALUE, "{}", e.text());
    assert!(e.text().contains("no dropout"), "{}", e.text());
    assert!(out.iter().all(|v| *v == 0.0), "written on failure");
    let s = unsafe {
        fill(
            rigid.0,
            p.as_ptr(),
            p.len(),
            mask.as_ptr(),
            mask.len(),
            frames,
            31,
            null(),
            0,
            &opts,
            out.as_mut_ptr(),
            out.len(),
            filled.as_mut_ptr(),
            filled.len(),
            null_mut(),
            0,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK, "{}", e.text());
    assert!(out.iter().all(|v| v.is_finite()));
}

// ---------------------------------------------------------------------------------------------
// Fine-tuning

unsafe extern "C" fn stop_at_second_step(
    user: *mut c_void,
    _epoch: usize,
    step: usize,
    loss: f64,
) -> bool {
    let seen = unsafe { &mut *(user as *mut Vec<(usize, f64)>) };
    seen.push((step, loss));
    step < 2
}

unsafe extern "C" fn count_steps(user: *mut c_void, _epoch: usize, step: usize, loss: f64) -> bool {
    let seen = unsafe { &mut *(user as *mut Vec<(usize, f64)>) };
    seen.push((step, loss));
    true
}

#[test]
fn fine_tuning_cancel_and_finish() {
    let new = trainer_new_fn();
    let add = add_clip_fn();
    let run = run_fn();
    let info = f!(mab_trainer_get_info: fn(H, *mut TrainerInfo, *mut c_char, usize) -> Status);
    let free = f!(mab_trainer_free: fn(H));
    let defaults = f!(mab_train_options_default: fn(*mut TrainOptions) -> Status);
    let mut o = TrainOptions::default();
    assert_eq!(unsafe { defaults(&mut o) }, OK);
    assert_eq!((o.epochs, o.batch), (1, 96));
    o.batch = 4;
    o.max_steps_per_epoch = 3;
    let source = load_model(tiny_model_file());
    let frames = 400;
    let p = take(frames);
    let test_mask = gap_mask(frames, 200..230);
    let fill_opts = FillOptions {
        method: 3,
        ..fill_defaults()
    };
    let before = fill_ok(source.0, &p, &test_mask, frames, &fill_opts);

    let mut e = Err::new();
    let mut t: H = null_mut();
    unsafe {
        assert_eq!(
            new(
                source.0,
                null(),
                0,
                null(),
                0,
                null(),
                &o,
                &mut t,
                e.p(),
                e.len()
            ),
            OK,
            "{}",
            e.text()
        );
        // A clip with a few invalid frames: the runs around them are used.
        let mut valid = vec![1u8; frames * 31];
        for j in 0..31 {
            valid[150 * 31 + j] = 0;
        }
        assert_eq!(
            add(
                t,
                p.as_ptr(),
                p.len(),
                valid.as_ptr(),
                valid.len(),
                frames,
                120.0,
                e.p(),
                e.len()
            ),
            OK,
            "{}",
            e.text()
        );
        let mut ti = TrainerInfo::default();
        assert_eq!(info(t, &mut ti, e.p(), e.len()), OK);
        assert_eq!(
            (ti.clips, ti.frames_given, ti.frames_used, ti.new_joint_set),
            (2, 400, 399, 0)
        );
        // Cancelled at the second step: no model, the source unchanged.
        let mut seen: Vec<(usize, f64)> = Vec::new();
        let mut out: H = null_mut();
        let s = run(
            t,
            Some(stop_at_second_step),
            &mut seen as *mut _ as *mut c_void,
            &mut out,
            e.p(),
            e.len(),
        );
        assert_eq!(s, CANCELLED, "{}", e.text());
        assert!(out.is_null());
        assert_eq!(seen.len(), 2);
        assert!(seen.iter().all(|(_, l)| l.is_finite()));
        let after = fill_ok(source.0, &p, &test_mask, frames, &fill_opts);
        assert_eq!(
            after
                .positions
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            before
                .positions
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        );
        // A full run gives a model that fills and saves.
        let mut seen: Vec<(usize, f64)> = Vec::new();
        let s = run(
            t,
            Some(count_steps),
            &mut seen as *mut _ as *mut c_void,
            &mut out,
            e.p(),
            e.len(),
        );
        assert_eq!(s, OK, "{}", e.text());
        assert_eq!(seen.iter().map(|s| s.0).collect::<Vec<_>>(), vec![1, 2, 3]);
        let tuned = Model(out);
        let changed = fill_ok(tuned.0, &p, &test_mask, frames, &fill_opts);
        assert_ne!(
            changed.positions, before.positions,
            "training moved the weights"
        );
        let mut out2: H = null_mut();
        assert_eq!(
            run(t, None, null_mut(), &mut out2, e.p(), e.len()),
            OK,
            "no callback is fine"
        );
        drop(Model(out2));
        // Misuse.
        assert_eq!(
            add(
                t,
                p.as_ptr(),
                p.len() - 1,
                valid.as_ptr(),
                valid.len(),
                frames,
                120.0,
                e.p(),
                e.len()
            ),
            BAD_SHAPE
        );
        let mut nan = p.clone();
        nan[9] = f32::NAN;
        assert_eq!(
            add(
                t,
                nan.as_ptr(),
                p.len(),
                valid.as_ptr(),
                valid.len(),
                frames,
                120.0,
                e.p(),
                e.len()
            ),
            INVALID_VALUE
        );
        let none = vec![0u8; frames * 31];
        assert_eq!(
            add(
                t,
                p.as_ptr(),
                p.len(),
                none.as_ptr(),
                none.len(),
                frames,
                120.0,
                e.p(),
                e.len()
            ),
            NOTHING_OBSERVED
        );
        assert_eq!(
            add(
                t,
                p.as_ptr(),
                p.len(),
                valid.as_ptr(),
                valid.len(),
                frames,
                0.0,
                e.p(),
                e.len()
            ),
            INVALID_VALUE
        );
        assert_eq!(
            add(
                null_mut(),
                p.as_ptr(),
                p.len(),
                valid.as_ptr(),
                valid.len(),
                frames,
                120.0,
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT
        );
        assert_eq!(
            add(
                t,
                null(),
                p.len(),
                valid.as_ptr(),
                valid.len(),
                frames,
                120.0,
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT
        );
        assert_eq!(
            run(null_mut(), None, null_mut(), &mut out2, e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert_eq!(
            run(t, None, null_mut(), null_mut(), e.p(), e.len()),
            NULL_ARGUMENT
        );
        assert_eq!(info(null_mut(), &mut ti, e.p(), e.len()), NULL_ARGUMENT);
        free(t);
        free(null_mut());

        // An empty trainer has nothing to train on.
        let mut t2: H = null_mut();
        assert_eq!(
            new(
                source.0,
                null(),
                0,
                null(),
                0,
                null(),
                &o,
                &mut t2,
                e.p(),
                e.len()
            ),
            OK
        );
        assert_eq!(
            run(t2, None, null_mut(), &mut out2, e.p(), e.len()),
            NOTHING_OBSERVED
        );
        free(t2);
        let bad = TrainOptions { batch: 0, ..o };
        assert_eq!(
            new(
                source.0,
                null(),
                0,
                null(),
                0,
                null(),
                &bad,
                &mut t2,
                e.p(),
                e.len()
            ),
            INVALID_VALUE
        );
        let bad = TrainOptions {
            learning_rate: f64::NAN,
            ..o
        };
        assert_eq!(
            new(
                source.0,
                null(),
                0,
                null(),
                0,
                null(),
                &bad,
                &mut t2,
                e.p(),
                e.len()
            ),
            INVALID_VALUE
        );
        assert_eq!(
            new(
                null_mut(),
                null(),
                0,
                null(),
                0,
                null(),
                &o,
                &mut t2,
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT
        );
        assert_eq!(
            new(
                source.0,
                null(),
                0,
                null(),
                0,
                null(),
                &o,
                null_mut(),
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT
        );
    }
}

/// Another joint set (CMU without fingers and thumbs, 25 joints): new first and last layers,
/// statistics from the clips, and the layout names checked.
#[test]
fn fine_tuning_a_new_joint_set() {
    let new = trainer_new_fn();
    let add = add_clip_fn();
    let run = run_fn();
    let info = f!(mab_trainer_get_info: fn(H, *mut TrainerInfo, *mut c_char, usize) -> Status);
    let free = f!(mab_trainer_free: fn(H));
    let model_info = f!(mab_model_get_info: fn(H, *mut ModelInfo, *mut c_char, usize) -> Status);
    let keep: Vec<usize> = (0..31)
        .filter(|j| ![21, 22, 23, 28, 29, 30].contains(j))
        .collect();
    let names: Vec<CString> = keep
        .iter()
        .map(|&j| c(mab_motion::masks::CMU_JOINTS[j]))
        .collect();
    let ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
    let parents: Vec<i32> = keep
        .iter()
        .map(|&j| {
            mab_motion::masks::CMU_PARENTS[j]
                .map_or(-1, |p| keep.iter().position(|k| *k == p).unwrap() as i32)
        })
        .collect();
    let (root, ls, rs, head, lf, rf) = (
        c("root"),
        c("lclavicle"),
        c("rclavicle"),
        c("head"),
        c("ltibia"),
        c("rtibia"),
    );
    let layout = LayoutNames {
        root: root.as_ptr(),
        left_shoulder: ls.as_ptr(),
        right_shoulder: rs.as_ptr(),
        head: head.as_ptr(),
        left_foot: lf.as_ptr(),
        right_foot: rf.as_ptr(),
    };
    let o = TrainOptions {
        epochs: 1,
        batch: 4,
        learning_rate: 1e-4,
        lambda: 0.95,
        seed: 3,
        max_steps_per_epoch: 2,
        mask_variants: 0,
    };
    let source = load_model(tiny_model_file());
    let frames = 300;
    let full = take(frames);
    let p: Vec<f32> = (0..frames)
        .flat_map(|f| {
            keep.iter()
                .flat_map(move |&j| (0..3).map(move |a| (f, j, a)))
        })
        .map(|(f, j, a)| full[3 * (f * 31 + j) + a])
        .collect();
    let valid = vec![1u8; frames * keep.len()];
    let mut e = Err::new();
    let mut t: H = null_mut();
    unsafe {
        assert_eq!(
            new(
                source.0,
                ptrs.as_ptr(),
                keep.len(),
                parents.as_ptr(),
                parents.len(),
                null(),
                &o,
                &mut t,
                e.p(),
                e.len()
            ),
            NULL_ARGUMENT,
            "a new set needs its layout"
        );
        let wrong = LayoutNames {
            head: lf.as_ptr(),
            left_shoulder: c("lthumb").into_raw(),
            ..layout
        };
        assert_eq!(
            new(
                source.0,
                ptrs.as_ptr(),
                keep.len(),
                parents.as_ptr(),
                parents.len(),
                &wrong,
                &o,
                &mut t,
                e.p(),
                e.len()
            ),
            UNKNOWN_JOINT
        );
        drop(CString::from_raw(wrong.left_shoulder as *mut c_char));
        assert_eq!(
            new(
                source.0,
                ptrs.as_ptr(),
                keep.len(),
                parents.as_ptr(),
                parents.len(),
                &layout,
                &o,
                &mut t,
                e.p(),
                e.len()
            ),
            OK,
            "{}",
            e.text()
        );
        assert_eq!(
            add(
                t,
                p.as_ptr(),
                p.len(),
                valid.as_ptr(),
                valid.len(),
                frames,
                120.0,
                e.p(),
                e.len()
            ),
            OK,
            "{}",
            e.text()
        );
        let mut ti = TrainerInfo::default();
        assert_eq!(info(t, &mut ti, e.p(), e.len()), OK);
        assert_eq!((ti.joints, ti.new_joint_set), (25, 1));
        let mut out: H = null_mut();
        assert_eq!(
            run(t, None, null_mut(), &mut out, e.p(), e.len()),
            OK,
            "{}",
            e.text()
        );
        let tuned = Model(out);
        let mut mi = ModelInfo::default();
        assert_eq!(model_info(tuned.0, &mut mi, e.p(), e.len()), OK);
        assert_eq!(mi.joints, 25);
        // It fills clips of its own joint set.
        let mut mask = valid.clone();
        for f in 100..120 {
            mask[f * 25 + 17] = 0;
        }
        let fill = fill_fn();
        let mut op = vec![0f32; p.len()];
        let mut of = vec![0u8; mask.len()];
        let fo = FillOptions {
            method: 3,
            ..fill_defaults()
        };
        let s = fill(
            tuned.0,
            p.as_ptr(),
            p.len(),
            mask.as_ptr(),
            mask.len(),
            frames,
            25,
            null(),
            0,
            &fo,
            op.as_mut_ptr(),
            op.len(),
            of.as_mut_ptr(),
            of.len(),
            null_mut(),
            0,
            e.p(),
            e.len(),
        );
        assert_eq!(s, OK, "{}", e.text());
        assert_eq!(of.iter().filter(|v| **v == 1).count(), 20);
        free(t);
    }
}

/// Throughput of fills through the ABI on a 1,000-frame clip (printed; run with
/// `--ignored --nocapture`), and one fine-tune epoch of the default network over 36,000 frames.
#[test]
#[ignore]
fn measure_throughput() {
    let frames = 1000;
    let p = take(frames);
    let mask = gap_mask(frames, 400..460);
    let fill = fill_fn();
    for (name, method) in [("spline", 0u32), ("linear", 1), ("pca", 2)] {
        let o = FillOptions {
            method,
            ..fill_defaults()
        };
        for confidence in [false, true] {
            let mut op = vec![0f32; p.len()];
            let mut of = vec![0u8; mask.len()];
            let mut oc = vec![0f32; mask.len()];
            let (cp, cl) = if confidence {
                (oc.as_mut_ptr(), oc.len())
            } else {
                (null_mut(), 0)
            };
            let n = 10;
            let t0 = std::time::Instant::now();
            for _ in 0..n {
                let s = unsafe {
                    fill(
                        null_mut(),
                        p.as_ptr(),
                        p.len(),
                        mask.as_ptr(),
                        mask.len(),
                        frames,
                        31,
                        null(),
                        0,
                        &o,
                        op.as_mut_ptr(),
                        op.len(),
                        of.as_mut_ptr(),
                        of.len(),
                        cp,
                        cl,
                        null_mut(),
                        0,
                    )
                };
                assert_eq!(s, OK);
            }
            let dt = t0.elapsed().as_secs_f64() / n as f64;
            println!("fill {name} (confidence {confidence}): {:.0} frames/s ({:.1} ms per 1000-frame clip)", frames as f64 / dt, dt * 1e3);
        }
    }
    // The network: $MAB_MODEL, else a seeded model of the default configuration (untrained:
    // the same arithmetic per frame as the trained one, so the same speed).
    let path = match std::env::var_os("MAB_MODEL") {
        Some(p) => PathBuf::from(p),
        None => default_config_model_file(),
    };
    let m = load_model(&path);
    for passes in [0u32, 8] {
        let o = FillOptions {
            method: 3,
            confidence_passes: passes.max(2),
            ..fill_defaults()
        };
        let mut op = vec![0f32; p.len()];
        let mut of = vec![0u8; mask.len()];
        let mut oc = vec![0f32; mask.len()];
        let (cp, cl) = if passes > 0 {
            (oc.as_mut_ptr(), oc.len())
        } else {
            (null_mut(), 0)
        };
        // Each confidence pass is a whole fill: fewer repeats keep the run short.
        let n = if passes > 0 { 2 } else { 5 };
        let t0 = std::time::Instant::now();
        for _ in 0..n {
            let s = unsafe {
                fill(
                    m.0,
                    p.as_ptr(),
                    p.len(),
                    mask.as_ptr(),
                    mask.len(),
                    frames,
                    31,
                    null(),
                    0,
                    &o,
                    op.as_mut_ptr(),
                    op.len(),
                    of.as_mut_ptr(),
                    of.len(),
                    cp,
                    cl,
                    null_mut(),
                    0,
                )
            };
            assert_eq!(s, OK);
        }
        let dt = t0.elapsed().as_secs_f64() / n as f64;
        println!(
            "fill mab ({}, confidence passes {passes}): {:.0} frames/s ({:.1} ms per 1000-frame clip)",
            path.display(),
            frames as f64 / dt,
            dt * 1e3
        );
    }
    // One fine-tune epoch over 36,000 frames (five minutes at 120 fps) of training clips.
    let new = trainer_new_fn();
    let add = add_clip_fn();
    let run = run_fn();
    let o = TrainOptions {
        epochs: 1,
        batch: 96,
        learning_rate: 1e-4,
        lambda: 0.95,
        seed: 0,
        max_steps_per_epoch: 0,
        mask_variants: 0,
    };
    let mut t: H = null_mut();
    let mut e = Err::new();
    let mut total = 0;
    unsafe {
        assert_eq!(
            new(
                m.0,
                null(),
                0,
                null(),
                0,
                null(),
                &o,
                &mut t,
                e.p(),
                e.len()
            ),
            OK,
            "{}",
            e.text()
        );
        let clips = cmu::all_clips(&data()).unwrap();
        for clip in clips.iter().filter(|c| !cmu::is_test_clip(c)) {
            if total >= 36_000 {
                break;
            }
            let (asf, amc) = cmu::clip_paths(&data(), clip.as_str());
            let Ok(skel) = mab_motion::asf::read_asf(&asf) else {
                continue;
            };
            let Ok(c) = mab_motion::amc::read_amc(&amc, &skel) else {
                continue;
            };
            let pos = kinematics::forward(&skel, &c.without_blank_frames()).unwrap();
            let n = pos.frames.min(36_000 - total);
            let v: Vec<f32> = pos.data[..n * 93].iter().map(|x| *x as f32).collect();
            let valid = vec![1u8; n * 31];
            assert_eq!(
                add(
                    t,
                    v.as_ptr(),
                    v.len(),
                    valid.as_ptr(),
                    valid.len(),
                    n,
                    120.0,
                    e.p(),
                    e.len()
                ),
                OK,
                "{}",
                e.text()
            );
            total += n;
        }
        let mut steps: Vec<(usize, f64)> = Vec::new();
        let mut out: H = null_mut();
        let t0 = std::time::Instant::now();
        let s = run(
            t,
            Some(count_steps),
            &mut steps as *mut _ as *mut c_void,
            &mut out,
            e.p(),
            e.len(),
        );
        assert_eq!(s, OK, "{}", e.text());
        println!(
            "fine-tune: one epoch over {total} frames, {} steps of batch 96: {:.1} s",
            steps.len(),
            t0.elapsed().as_secs_f64()
        );
        drop(Model(out));
        f!(mab_trainer_free: fn(H))(t);
    }
}

/// A seeded model of the default configuration (about 3.5 M parameters), for timings.
fn default_config_model_file() -> PathBuf {
    let path = std::env::temp_dir().join(format!(
        "mab-abi-default-config-{}.safetensors",
        std::process::id()
    ));
    let bytes = seeded_model_bytes(mab_model::config::Config::default(), 5);
    std::fs::write(&path, bytes).unwrap();
    path
}

// ---------------------------------------------------------------------------------------------
// The other two distances: the Python ctypes suite and the C example, against the same library.

/// tests/abi/test_ctypes.py with this library.
#[test]
fn ctypes_suite_passes() {
    let out = std::process::Command::new("python3")
        .arg(repo().join("tests/abi/test_ctypes.py"))
        .env("MAB_LIB", library_path())
        .env("MAB_DATA", data())
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "ctypes suite failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// cbindings/example.c built with `-Wall -Wextra -Werror` against the committed header, run on
/// a real take, then under valgrind (no errors, no leaks), as `make -C cbindings check` does.
/// The header alone must compile as C11 and as C++17.
#[test]
fn c_example_and_header() {
    let root = repo();
    let dir = std::env::temp_dir().join(format!("mab-c-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lib = library_path();
    let libdir = lib.parent().unwrap();
    let run = |cmd: &mut std::process::Command| {
        let out = cmd.output().expect("spawn");
        assert!(
            out.status.success(),
            "{cmd:?} failed:\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let c_probe = dir.join("probe.c");
    std::fs::write(
        &c_probe,
        "#include \"mab.h\"\nint main(void) { return (int)mab_abi_version() - MAB_ABI_VERSION; }\n",
    )
    .unwrap();
    run(std::process::Command::new("cc")
        .args([
            "-std=c11",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-fsyntax-only",
            "-I",
        ])
        .arg(root.join("cbindings"))
        .arg(&c_probe));
    let cpp_probe = dir.join("probe.cpp");
    std::fs::write(&cpp_probe, "#include \"mab.h\"\nint main() { mab_status s = MAB_STATUS_OK; return static_cast<int>(s); }\n").unwrap();
    run(std::process::Command::new("c++")
        .args([
            "-std=c++17",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-fsyntax-only",
            "-I",
        ])
        .arg(root.join("cbindings"))
        .arg(&cpp_probe));
    let exe = dir.join("example");
    run(std::process::Command::new("cc")
        .args([
            "-std=c11",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-O1",
            "-g",
            "-I",
        ])
        .arg(root.join("cbindings"))
        .arg(root.join("cbindings/example.c"))
        .arg("-o")
        .arg(&exe)
        .arg(format!("-L{}", libdir.display()))
        .arg("-lmab")
        .arg(format!("-Wl,-rpath,{}", libdir.display())));
    let take = data().join("cmu/subjects/02/02_01.amc");
    let text = run(std::process::Command::new(&exe)
        .arg(&take)
        .env_remove("MAB_MODEL"));
    assert!(
        text.contains("masked lhumerus over frames 100..159"),
        "{text}"
    );
    assert!(
        text.contains("lradius") && text.contains("mean mm"),
        "{text}"
    );
    if std::env::var_os("MAB_SKIP_VALGRIND").is_some() {
        eprintln!("MAB_SKIP_VALGRIND is set: the valgrind run is skipped");
        return;
    }
    // With the tiny model too, so the network's code runs under valgrind.
    for model in [None, Some(tiny_model_file())] {
        let mut cmd = std::process::Command::new("valgrind");
        cmd.args([
            "--quiet",
            "--error-exitcode=1",
            "--leak-check=full",
            "--show-leak-kinds=definite,indirect,possible",
            "--errors-for-leak-kinds=definite,indirect,possible",
        ])
        .arg(format!(
            "--suppressions={}",
            root.join("cbindings/valgrind.supp").display()
        ))
        .arg(&exe)
        .arg(&take);
        match model {
            Some(m) => cmd.env("MAB_MODEL", m),
            None => cmd.env_remove("MAB_MODEL"),
        };
        run(&mut cmd);
    }
}
