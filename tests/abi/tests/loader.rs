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

#[test]
fn skeletons_from_arrays_and_their_misuse() {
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
        let full = SkeletonCall {
            rest_orientations: rots.as_ptr(),
            rest_orientations_len: 12,
            ends: ends.as_ptr(),
            ends_len: 9,
            ..SkeletonCall::new(&name_ptrs, &parents, &offsets, &mut h)
        };
        assert_ok(full.run(&mut e), &e);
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
        let b6 = buf.as_mut_ptr();
        let nul: *mut usize = null_mut();
        assert_eq!(joint_name(skel.0, 1, b6, 6, nul, e.p(), e.len()), OK);
        assert_eq!(CStr::from_ptr(buf.as_ptr()).to_str().unwrap(), "thigh");
        let ln: *mut usize = &mut len;
        for (case, sk, joint, buffer, size, length, want) in [
            ("joint past the end", skel.0, 3, b6, 6, nul, UNKNOWN_JOINT),
            (
                "no buffer, no length",
                skel.0,
                0,
                null_mut(),
                0,
                nul,
                NULL_ARGUMENT,
            ),
            (
                "NULL buffer of size 4",
                skel.0,
                0,
                null_mut(),
                4,
                ln,
                NULL_ARGUMENT,
            ),
            ("NULL skeleton", null_mut(), 0, b6, 6, nul, NULL_ARGUMENT),
        ] {
            let s = joint_name(sk, joint, buffer, size, length, e.p(), e.len());
            assert_eq!(s, want, "{case}: {}", e.text());
        }
        let mut big = [0 as c_char; 32];
        let b32 = big.as_mut_ptr();
        assert_eq!(point_name(skel.0, 3, b32, 32, nul, e.p(), e.len()), OK);
        assert_eq!(CStr::from_ptr(big.as_ptr()).to_str().unwrap(), "shin_end");
        let s = point_name(skel.0, 4, b32, 32, nul, e.p(), e.len());
        assert_eq!(s, UNKNOWN_JOINT, "point past the end");
        let mut jp = [9i32; 3];
        let mut pp = [9i32; 4];
        let (jpp, ppp) = (jp.as_mut_ptr(), pp.as_mut_ptr());
        assert_eq!(parents_of(skel.0, jpp, 3, ppp, 4, e.p(), e.len()), OK);
        assert_eq!(jp, [-1, 0, 1]);
        assert_eq!(pp, [-1, 0, 1, 2]);
        let s = parents_of(skel.0, jpp, 2, null_mut(), 0, e.p(), e.len());
        assert_eq!(s, BAD_SHAPE, "joint parents of length 2");
        let mut o = [0f32; 9];
        let mut r = [0f32; 12];
        let mut en = [0f32; 9];
        let (op, rp, enp) = (o.as_mut_ptr(), r.as_mut_ptr(), en.as_mut_ptr());
        assert_eq!(rest(skel.0, op, 9, rp, 12, enp, 9, e.p(), e.len()), OK);
        assert_eq!(o, offsets);
        assert!(
            (r[4] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6
                && (r[7] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6,
            "normalised rest quaternion {r:?}"
        );
        assert_eq!(en, ends);
        let s = rest(skel.0, op, 8, null_mut(), 0, null_mut(), 0, e.p(), e.len());
        assert_eq!(s, BAD_SHAPE, "offsets of length 8");

        // Misuse of mab_skeleton_new.
        let mut h2: H = null_mut();
        let mut nan = offsets;
        nan[4] = f32::NAN;
        let bad_parents = [-1i32, 2, 0];
        let dup = [c("a"), c("b"), c("a")];
        let dup_ptrs: Vec<*const c_char> = dup.iter().map(|n| n.as_ptr()).collect();
        let with_null = [names[0].as_ptr(), null(), names[2].as_ptr()];
        let zero_q = [0f32; 12];
        #[rustfmt::skip]
        let cases: &[Case<SkeletonCall>] = &[
            ("NULL names", &|a| a.names = null(), NULL_ARGUMENT, "names"),
            ("a name twice", &|a| a.names = dup_ptrs.as_ptr(), INVALID_VALUE, ""),
            ("a NULL name", &|a| a.names = with_null.as_ptr(), NULL_ARGUMENT, "names[1]"),
            ("NULL parents", &|a| a.parents = null(), NULL_ARGUMENT, ""),
            ("2 parents", &|a| a.parents_len = 2, BAD_SHAPE, ""),
            ("parent after child", &|a| a.parents = bad_parents.as_ptr(), INVALID_VALUE, ""),
            ("NULL offsets", &|a| a.offsets = null(), NULL_ARGUMENT, ""),
            ("8 offsets", &|a| a.offsets_len = 8, BAD_SHAPE, ""),
            ("NaN offset", &|a| a.offsets = nan.as_ptr(), INVALID_VALUE, "offsets[4]"),
            ("zero rest rotations", &|a| (a.rest_orientations, a.rest_orientations_len) = (zero_q.as_ptr(), 12), INVALID_VALUE, ""),
            ("NULL out", &|a| a.out = null_mut(), NULL_ARGUMENT, ""),
        ];
        check_cases(
            SkeletonCall::new(&name_ptrs, &parents, &offsets, &mut h2),
            cases,
        );
        assert!(h2.is_null(), "no handle on failure");
        // Freeing NULL is harmless.
        f!(mab_skeleton_free: fn(H))(null_mut());
    }
}
// Motions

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

/// The defaults with the network as the method.
fn network_options() -> FillOptions {
    FillOptions {
        method: 3,
        ..fill_defaults()
    }
}

struct Filled {
    positions: Vec<f32>,
    filled: Vec<u8>,
    confidence: Vec<f32>,
}

fn fill_ok(model: H, p: &[f32], m: &[u8], frames: usize, opts: &FillOptions) -> Filled {
    let mut out = Filled {
        positions: vec![0.0; p.len()],
        filled: vec![0; m.len()],
        confidence: vec![0.0; m.len()],
    };
    let mut e = Err::new();
    let call = FillCall::new(
        model,
        p,
        m,
        frames,
        opts,
        &mut out.positions,
        &mut out.filled,
    )
    .with_confidence(&mut out.confidence);
    let s = unsafe { call.run(&mut e) };
    assert_ok(s, &e);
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
        assert_ok(unsafe { at(i, &mut info, e.p(), e.len()) }, &e);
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
    let frames = 50;
    let p = take(frames);
    let m = gap_mask(frames, 20..30);
    let opts = fill_defaults();
    let mut op = vec![7f32; p.len()];
    let mut of = vec![7u8; m.len()];
    let mut oc = vec![7f32; m.len()];
    let mut e = Err::new();
    let good =
        FillCall::new(null_mut(), &p, &m, frames, &opts, &mut op, &mut of).with_confidence(&mut oc);
    // NULL options mean the defaults.
    let defaults = FillCall {
        options: null(),
        ..good
    };
    assert_ok(unsafe { defaults.run(&mut e) }, &e);
    op.fill(7.0);
    of.fill(7);
    let (pl, ml, opl) = (p.len(), m.len(), op.len());
    // NaN in an observed entry names frame and point.
    let mut nan = p.clone();
    nan[3 * (3 * 31 + 5) + 1] = f32::NAN;
    let mut inf = p.clone();
    inf[0] = f32::INFINITY;
    let none = vec![0u8; ml];
    let mut two = m.clone();
    two[7] = 2;
    let bad_method = FillOptions { method: 9, ..opts };
    let bad_edge = FillOptions { edge: 5, ..opts };
    let bad_fps = FillOptions {
        fps: f64::NAN,
        ..opts
    };
    let mab = FillOptions { method: 3, ..opts };
    let mut bytes = vec![0u8; 4 * opl + 1];
    let odd = unsafe { bytes.as_mut_ptr().add(1) } as *mut f32;
    let short_parents = [-1i32; 30];
    let mut far_parents = [0i32; 31];
    far_parents[0] = -1;
    far_parents[4] = 99;
    #[rustfmt::skip]
    let cases: &[Case<FillCall>] = &[
        ("NULL positions", &|a| a.positions = null(), NULL_ARGUMENT, "positions is NULL"),
        ("short positions", &|a| a.positions_len = pl - 1, BAD_SHAPE, "positions has"),
        ("observed NaN", &|a| a.positions = nan.as_ptr(), INVALID_VALUE, "point 5 in frame 3"),
        ("NULL mask", &|a| a.mask = null(), NULL_ARGUMENT, ""),
        ("long mask", &|a| a.mask_len = ml + 1, BAD_SHAPE, ""),
        ("observed infinity", &|a| a.positions = inf.as_ptr(), INVALID_VALUE, ""),
        ("all missing", &|a| a.mask = none.as_ptr(), NOTHING_OBSERVED, ""),
        ("NULL out", &|a| a.out_positions = null_mut(), NULL_ARGUMENT, ""),
        ("short out", &|a| a.out_positions_len = opl - 3, BAD_SHAPE, ""),
        ("mask value 2", &|a| a.mask = two.as_ptr(), INVALID_VALUE, ""),
        ("misaligned out", &|a| a.out_positions = odd, INVALID_VALUE, ""),
        ("NULL filled", &|a| a.out_filled = null_mut(), NULL_ARGUMENT, ""),
        ("a frame too many", &|a| a.frames = frames + 1, BAD_SHAPE, ""),
        ("no frames", &|a| (a.positions_len, a.mask_len, a.frames, a.out_positions_len, a.out_filled_len) = (0, 0, 0, 0, 0), BAD_SHAPE, ""),
        // The message lists the methods (the registry's, by value).
        ("method 9", &|a| a.options = &bad_method, INVALID_VALUE, "3 mab, 4 blend"),
        ("edge 5", &|a| a.options = &bad_edge, INVALID_VALUE, ""),
        ("NaN fps", &|a| a.options = &bad_fps, INVALID_VALUE, ""),
        ("mab without a model", &|a| a.options = &mab, MODEL_REQUIRED, ""),
        ("30 parents", &|a| (a.parents, a.parents_len) = (short_parents.as_ptr(), 30), BAD_SHAPE, ""),
        ("parent 99", &|a| (a.parents, a.parents_len) = (far_parents.as_ptr(), 31), INVALID_VALUE, ""),
    ];
    unsafe { check_cases(good, cases) };
    assert!(
        op.iter().all(|v| *v == 7.0) && of.iter().all(|v| *v == 7),
        "outputs untouched by failures"
    );
}

// ---------------------------------------------------------------------------------------------
// Repair

struct Result_(H);

impl Drop for Result_ {
    fn drop(&mut self) {
        unsafe { f!(mab_repair_result_free: fn(H))(self.0) };
    }
}

fn pose_take(file: &str) -> AbiTake {
    abi_take(&data().join(file))
}

impl AbiTake {
    /// A joint mask with `joint` missing over `frames`, everything else observed.
    fn gap(&self, joint: usize, frames: std::ops::Range<usize>) -> Vec<u8> {
        let joints = self.info.joints;
        let mut mask = vec![1u8; self.info.frames * joints];
        for f in frames {
            mask[f * joints + joint] = 0;
        }
        mask
    }

    /// `mab_repair` of this take under `mask` (default options), the result into `out`.
    fn repair(&self, model: H, mask: &[u8], out: &mut H) -> RepairCall {
        let (rot, tr, frames) = (&self.rotations, &self.translations, self.info.frames);
        RepairCall::new(model, self.skel.0, rot, tr, mask, frames, out)
    }
}

fn repair_defaults() -> RepairOptions {
    let defaults = f!(mab_repair_options_default: fn(*mut RepairOptions) -> Status);
    let mut opts = RepairOptions::default();
    assert_eq!(unsafe { defaults(&mut opts) }, OK);
    assert_eq!(unsafe { defaults(null_mut()) }, NULL_ARGUMENT);
    opts
}

type ResultArraysFn = unsafe extern "C" fn(
    H,
    *mut f32,
    usize,
    *mut f32,
    usize,
    *mut u8,
    usize,
    *mut c_char,
    usize,
) -> Status;

fn result_arrays_fn() -> ResultArraysFn {
    f!(mab_repair_result_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut u8, usize, *mut c_char, usize) -> Status)
}

/// The result's report, read by the string convention.
fn report_json(r: &Result_) -> String {
    let json = f!(mab_repair_result_report_json: fn(H, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    string_by_length(|buf, size, len| unsafe { json(r.0, buf, size, len, null_mut(), 0) })
}

#[test]
fn repair_through_the_abi() {
    let counts =
        f!(mab_repair_result_counts: fn(H, *mut RepairCounts, *mut c_char, usize) -> Status);
    let arrays = result_arrays_fn();
    let bone =
        f!(mab_repair_result_bone: fn(H, usize, *mut BoneReport, *mut c_char, usize) -> Status);
    let bone_name = f!(mab_repair_result_bone_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let unmapped_name = f!(mab_repair_result_unmapped_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let json = f!(mab_repair_result_report_json: fn(H, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let opts = repair_defaults();
    assert_eq!(opts.mask_descendants, 1);

    for file in [
        "cmu/subjects/02/02_01.amc",
        "cmu/bvh/08_01_1.bvh",
        "cmu/bvh/131_01.bvh",
    ] {
        let take = pose_take(file);
        let (info, rot, tr) = (take.info, &take.rotations, &take.translations);
        let names: Vec<String> = (0..info.joints)
            .map(|j| joint_name(&take.skel, j))
            .collect();
        // The left elbow's bone (ASF lhumerus / BVH LeftArm, LeftShoulder in 3dsMax names).
        let arm = ["lhumerus", "LeftArm", "LeftShoulder"]
            .iter()
            .find_map(|n| names.iter().position(|x| x == n))
            .unwrap();
        let mask = take.gap(arm, 100..140);
        let mut h: H = null_mut();
        let mut e = Err::new();
        let call = RepairCall {
            options: &opts,
            ..take.repair(null_mut(), &mask, &mut h)
        };
        let s = unsafe { call.run(&mut e) };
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
        let (rrp, ttp, chp) = (rr.as_mut_ptr(), tt.as_mut_ptr(), ch.as_mut_ptr());
        let (rl, tl, cl) = (rr.len(), tt.len(), ch.len());
        let s = unsafe { arrays(r.0, rrp, rl, ttp, tl, chp, cl, e.p(), e.len()) };
        assert_eq!(s, OK, "{file}: {}", e.text());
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
        assert_eq!(&tt, tr, "{file}: the root was not masked");
        let mut b = BoneReport::default();
        assert_eq!(unsafe { bone(r.0, 0, &mut b, e.p(), e.len()) }, OK);
        assert!(
            b.frames_filled > 0 && b.max_mm >= b.mean_mm && b.reference_mm > 0.0,
            "{b:?}"
        );
        let mut buf = [0 as c_char; 64];
        let b64 = buf.as_mut_ptr();
        let s = unsafe { bone_name(r.0, 0, b64, 64, null_mut(), e.p(), e.len()) };
        assert_eq!(s, OK, "{file}: {}", e.text());
        let report = report_json(&r);
        assert!(
            report.contains("\"bones\"") && report.contains("\"joint_map\":\"rig-points\""),
            "{report}"
        );
        // Past the end, NULL handles and short buffers.
        let mut len = 0usize;
        for (case, s, want) in unsafe {
            [
                (
                    "bone past the end",
                    bone(r.0, cn.bones, &mut b, e.p(), e.len()),
                    UNKNOWN_JOINT,
                ),
                (
                    "unmapped past the end",
                    unmapped_name(r.0, cn.unmapped, b64, 64, null_mut(), e.p(), e.len()),
                    UNKNOWN_JOINT,
                ),
                (
                    "counts of NULL",
                    counts(null_mut(), &mut cn, e.p(), e.len()),
                    NULL_ARGUMENT,
                ),
                (
                    "counts into NULL",
                    counts(r.0, null_mut(), e.p(), e.len()),
                    NULL_ARGUMENT,
                ),
                (
                    "arrays of NULL",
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
                    ),
                    NULL_ARGUMENT,
                ),
                (
                    "rotations of length 3",
                    arrays(r.0, rrp, 3, null_mut(), 0, null_mut(), 0, e.p(), e.len()),
                    BAD_SHAPE,
                ),
                (
                    "bone of NULL",
                    bone(null_mut(), 0, &mut b, e.p(), e.len()),
                    NULL_ARGUMENT,
                ),
                (
                    "json of NULL",
                    json(null_mut(), null_mut(), 0, &mut len, e.p(), e.len()),
                    NULL_ARGUMENT,
                ),
            ]
        } {
            assert_eq!(s, want, "{file}: {case}");
        }
    }
}

/// The name of joint or point `j` of `s` by `get` (`mab_skeleton_joint_name` or `_point_name`).
fn skeleton_name(get: &str, s: &Skel, j: usize) -> String {
    type NameFn = unsafe extern "C" fn(
        H,
        usize,
        *mut c_char,
        usize,
        *mut usize,
        *mut c_char,
        usize,
    ) -> Status;
    let name: NameFn = sym(&format!("{get}\0"));
    let mut buf = [0 as c_char; 128];
    assert_eq!(
        unsafe { name(s.0, j, buf.as_mut_ptr(), 128, null_mut(), null_mut(), 0) },
        OK,
        "{get} {j}"
    );
    unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_str()
        .unwrap()
        .to_string()
}

fn joint_name(s: &Skel, j: usize) -> String {
    skeleton_name("mab_skeleton_joint_name", s, j)
}

fn point_name(s: &Skel, p: usize) -> String {
    skeleton_name("mab_skeleton_point_name", s, p)
}

#[test]
fn repair_misuse() {
    let take = pose_take("cmu/subjects/02/02_01.amc");
    let mask = take.gap(0, 0..0);
    let mut e = Err::new();
    let mut h: H = null_mut();
    let good = take.repair(null_mut(), &mask, &mut h);
    // Nothing masked: nothing changes.
    assert_ok(unsafe { good.run(&mut e) }, &e);
    let r = Result_(h);
    let counts =
        f!(mab_repair_result_counts: fn(H, *mut RepairCounts, *mut c_char, usize) -> Status);
    let mut cn = RepairCounts::default();
    assert_eq!(unsafe { counts(r.0, &mut cn, null_mut(), 0) }, OK);
    assert_eq!((cn.changed, cn.filled, cn.bones), (0, 0, 0));
    let mut h2: H = null_mut();
    let good = RepairCall {
        out: &mut h2,
        ..good
    };
    let (rl, tl, ml) = (take.rotations.len(), take.translations.len(), mask.len());
    let mut nan = take.rotations.clone();
    nan[4 * 5 + 2] = f32::NAN;
    let zero = vec![0u8; ml];
    let gap = take.gap(19, 10..20);
    // A caller map against CMU's 31 joints: wrong length, out of range.
    let short = [0i32; 30];
    let mut far: Vec<i32> = (0..31).collect();
    far[3] = 500;
    let mab = RepairOptions {
        fill: network_options(),
        mask_descendants: 1,
    };
    #[rustfmt::skip]
    let cases: &[Case<RepairCall>] = &[
        ("NULL skeleton", &|a| a.skeleton = null_mut(), NULL_ARGUMENT, ""),
        ("NULL rotations", &|a| a.rotations = null(), NULL_ARGUMENT, ""),
        ("NULL translations", &|a| a.translations = null(), NULL_ARGUMENT, ""),
        ("NULL mask", &|a| a.mask = null(), NULL_ARGUMENT, ""),
        ("NULL out", &|a| a.out = null_mut(), NULL_ARGUMENT, ""),
        ("short rotations", &|a| a.rotations_len = rl - 4, BAD_SHAPE, ""),
        ("long translations", &|a| a.translations_len = tl + 3, BAD_SHAPE, ""),
        ("short mask", &|a| a.mask_len = ml - 1, BAD_SHAPE, ""),
        ("NaN rotation", &|a| a.rotations = nan.as_ptr(), INVALID_VALUE, "frame 0"),
        ("nothing observed", &|a| a.mask = zero.as_ptr(), NOTHING_OBSERVED, ""),
        ("joint map of 30", &|a| (a.mask, a.joint_map, a.joint_map_len) = (gap.as_ptr(), short.as_ptr(), 30), BAD_SHAPE, ""),
        ("joint map to point 500", &|a| (a.mask, a.joint_map, a.joint_map_len) = (gap.as_ptr(), far.as_ptr(), 31), UNKNOWN_JOINT, ""),
        ("mab without a model", &|a| (a.mask, a.options) = (gap.as_ptr(), &mab), MODEL_REQUIRED, ""),
    ];
    unsafe { check_cases(good, cases) };
    assert!(h2.is_null(), "no result on failure");
    // An identity map (the ASF points are CMU's joints) works.
    let id: Vec<i32> = (0..31).collect();
    let mapped = RepairCall {
        mask: gap.as_ptr(),
        joint_map: id.as_ptr(),
        joint_map_len: 31,
        ..good
    };
    assert_ok(unsafe { mapped.run(&mut e) }, &e);
    drop(Result_(h2));
    unsafe { f!(mab_repair_result_free: fn(H))(null_mut()) };
}

// ---------------------------------------------------------------------------------------------
// Joint maps

type SkeletonMapFn = unsafe extern "C" fn(H, H, *mut i32, usize, *mut c_char, usize) -> Status;

fn skeleton_map_fn() -> SkeletonMapFn {
    f!(mab_skeleton_map: fn(H, H, *mut i32, usize, *mut c_char, usize) -> Status)
}

/// The built-in map of `skel` onto `model`'s joints (NULL = CMU's 31), as rig point names.
fn mapped_names(model: H, skel: &Skel) -> (Vec<i32>, Vec<Option<String>>) {
    let map = skeleton_map_fn();
    let mut out = vec![-7i32; 31];
    let mut e = Err::new();
    let s = unsafe { map(model, skel.0, out.as_mut_ptr(), out.len(), e.p(), e.len()) };
    assert_ok(s, &e);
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
    let arrays = result_arrays_fn();
    let mut opts = repair_defaults();
    opts.fill.method = 3;
    for (file, bone) in [
        ("cmu/subjects/02/02_01.amc", "lhumerus"),
        ("cmu/bvh/08_01_1.bvh", "LeftArm"),
        ("cmu/bvh/131_01.bvh", "LeftShoulder"),
    ] {
        let take = pose_take(file);
        let arm = (0..take.info.joints)
            .find(|&j| joint_name(&take.skel, j) == bone)
            .unwrap();
        let mask = take.gap(arm, 60..100);
        let (map, _) = mapped_names(model.0, &take.skel);
        let run = |joint_map: Option<&[i32]>| -> (Vec<f32>, String) {
            let mut h: H = null_mut();
            let mut e = Err::new();
            let (jm, jl) = joint_map.map_or((null(), 0), |m| (m.as_ptr(), m.len()));
            let call = RepairCall {
                options: &opts,
                joint_map: jm,
                joint_map_len: jl,
                ..take.repair(model.0, &mask, &mut h)
            };
            let s = unsafe { call.run(&mut e) };
            assert_eq!(s, OK, "{file}: {}", e.text());
            let r = Result_(h);
            let mut out = vec![0f32; take.rotations.len()];
            let (op, ol) = (out.as_mut_ptr(), out.len());
            let s = unsafe { arrays(r.0, op, ol, null_mut(), 0, null_mut(), 0, e.p(), e.len()) };
            assert_eq!(s, OK, "{file}: {}", e.text());
            (out, report_json(&r))
        };
        let (builtin, report) = run(None);
        let (caller, caller_report) = run(Some(&map));
        assert!(
            caller_report.contains("\"joint_map\":\"caller\""),
            "{caller_report}"
        );
        assert!(!report.contains("\"joint_map\":\"caller\""), "{report}");
        assert_eq!(
            bits(&builtin),
            bits(&caller),
            "{file}: the built-in map and mab_skeleton_map's differ"
        );
        assert_ne!(builtin, take.rotations, "{file}: nothing was repaired");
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
        let s = SkeletonCall::new(&ptrs, &parents, &offsets, &mut h).run(&mut e);
        assert_ok(s, &e);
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
        let s = DetectCall::new(&p, frames, &o, &mut h).run(&mut e);
        assert_ok(s, &e);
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
        let bad = DetectOptions {
            spike_threshold: f64::NAN,
            ..o
        };
        // A NaN under the mask is not read; an observed one is an error.
        let mut nan = p.clone();
        nan[3 * (50 * 31 + 7)] = f32::NAN;
        let good = DetectCall::new(&p, frames, &o, &mut h2);
        #[rustfmt::skip]
        let cases: &[Case<DetectCall>] = &[
            ("NULL positions", &|a| (a.positions, a.positions_len) = (null(), 0), NULL_ARGUMENT, ""),
            ("NULL out", &|a| a.out = null_mut(), NULL_ARGUMENT, ""),
            ("short positions", &|a| a.positions_len -= 1, BAD_SHAPE, ""),
            ("30 points need parents", &|a| (a.positions_len, a.points) = (30 * 3 * frames, 30), NULL_ARGUMENT, ""),
            ("fps 0", &|a| a.fps = 0.0, INVALID_VALUE, ""),
            ("NaN spike threshold", &|a| a.options = &bad, INVALID_VALUE, ""),
            ("observed NaN", &|a| a.positions = nan.as_ptr(), INVALID_VALUE, ""),
        ];
        check_cases(good, cases);
        let mut mask = vec![1u8; frames * 31];
        mask[50 * 31 + 7] = 0;
        let masked = DetectCall {
            positions: nan.as_ptr(),
            mask: mask.as_ptr(),
            mask_len: mask.len(),
            ..good
        };
        assert_ok(masked.run(&mut e), &e);
        free(h2);
        let none = vec![0u8; frames * 31];
        let nothing = DetectCall {
            mask: none.as_ptr(),
            ..masked
        };
        let s = nothing.run(&mut e);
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
    assert_ok(unsafe { load(p.as_ptr(), &mut h, e.p(), e.len()) }, &e);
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
        assert_ok(save(m.0, outc.as_ptr(), e.p(), e.len()), &e);
        let bytes = std::fs::read(&out).unwrap();
        let mut h2: H = null_mut();
        assert_ok(
            load_bytes(bytes.as_ptr(), bytes.len(), &mut h2, e.p(), e.len()),
            &e,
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

/// The tiny model, the first `frames` frames of the long take with [`gap_mask`]'s gaps (the arm
/// over `gap`), and the fill options of the network.
fn network_case(
    frames: usize,
    gap: std::ops::Range<usize>,
) -> (Model, Vec<f32>, Vec<u8>, FillOptions) {
    let model = load_model(tiny_model_file());
    (
        model,
        take(frames),
        gap_mask(frames, gap),
        network_options(),
    )
}

#[test]
fn network_fill_and_eight_threads_agree() {
    let frames = 300;
    let (m, p, mask, opts) = network_case(frames, 100..140);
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
        assert_eq!(bits(&r.positions), bits(&single.positions));
        assert_eq!(r.confidence, single.confidence);
        assert_eq!(r.filled, single.filled);
    }
    // The wrong joint count for the model.
    let mut e = Err::new();
    let mut out = vec![0f32; frames * 30 * 3];
    let mut of = vec![0u8; frames * 30];
    let thirty = FillCall::new(
        m.0,
        &p[..frames * 90],
        &mask[..frames * 30],
        frames,
        &opts,
        &mut out,
        &mut of,
    );
    assert_eq!(thirty.points, 30);
    let s = unsafe { thirty.run(&mut e) };
    assert_eq!(s, BAD_SHAPE, "{}", e.text());
    let bad = FillOptions {
        confidence_passes: 1,
        ..opts
    };
    let one_pass = FillCall {
        positions_len: p.len(),
        mask_len: mask.len(),
        points: 31,
        out_positions_len: p.len().min(out.len()),
        options: &bad,
        ..thirty
    };
    let s = unsafe { one_pass.run(&mut e) };
    assert!(
        s == INVALID_VALUE || s == BAD_SHAPE,
        "one confidence pass: {s}"
    );
    // Repair with the network maps the ASF rig by name.
    let take = pose_take("cmu/subjects/02/02_01.amc");
    let jm = take.gap(19, 50..80);
    let ro = RepairOptions {
        fill: opts,
        mask_descendants: 1,
    };
    let mut h: H = null_mut();
    let call = RepairCall {
        options: &ro,
        ..take.repair(m.0, &jm, &mut h)
    };
    let s = unsafe { call.run(&mut e) };
    assert_ok(s, &e);
    drop(Result_(h));
}

/// The network's confidence comes from seeded dropout passes: asking for it leaves the fill
/// as it is, the same passes give the same numbers, other pass counts other numbers, and a
/// model without dropout cannot give it.
#[test]
fn network_confidence_from_dropout_passes() {
    let frames = 200;
    let (m, p, mask, opts) = network_case(frames, 80..130);
    assert_eq!(opts.confidence_passes, 8);
    let with = fill_ok(m.0, &p, &mask, frames, &opts);
    let again = fill_ok(m.0, &p, &mask, frames, &opts);
    assert_eq!(with.confidence, again.confidence);
    // Without the confidence output: the same positions, bit for bit.
    let mut plain = vec![0f32; p.len()];
    let mut filled = vec![0u8; mask.len()];
    let mut e = Err::new();
    let plain_call = FillCall::new(m.0, &p, &mask, frames, &opts, &mut plain, &mut filled);
    let s = unsafe { plain_call.run(&mut e) };
    assert_ok(s, &e);
    assert_eq!(bits(&plain), bits(&with.positions));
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
    let rigid_call = FillCall::new(rigid.0, &p, &mask, frames, &opts, &mut out, &mut filled);
    let s = unsafe { rigid_call.with_confidence(&mut conf).run(&mut e) };
    assert_eq!(s, INVALID_VALUE, "{}", e.text());
    assert!(e.text().contains("no dropout"), "{}", e.text());
    assert!(out.iter().all(|v| *v == 0.0), "written on failure");
    let s = unsafe { rigid_call.run(&mut e) };
    assert_ok(s, &e);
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

/// `mab_trainer_run` with `progress` told each step, and the steps it saw.
fn run_trainer(t: H, progress: Progress, out: &mut H, e: &mut Err) -> (Status, Vec<(usize, f64)>) {
    let mut seen: Vec<(usize, f64)> = Vec::new();
    let user = &mut seen as *mut _ as *mut c_void;
    let s = unsafe { run_fn()(t, progress, user, out, e.p(), e.len()) };
    (s, seen)
}

#[test]
fn fine_tuning_cancel_and_finish() {
    let run = run_fn();
    let info = f!(mab_trainer_get_info: fn(H, *mut TrainerInfo, *mut c_char, usize) -> Status);
    let free = f!(mab_trainer_free: fn(H));
    let defaults = f!(mab_train_options_default: fn(*mut TrainOptions) -> Status);
    let mut o = TrainOptions::default();
    assert_eq!(unsafe { defaults(&mut o) }, OK);
    assert_eq!((o.epochs, o.batch), (1, 96));
    o.batch = 4;
    o.max_steps_per_epoch = 3;
    let frames = 400;
    let (source, p, test_mask, fill_opts) = network_case(frames, 200..230);
    let before = fill_ok(source.0, &p, &test_mask, frames, &fill_opts);

    let mut e = Err::new();
    let mut t: H = null_mut();
    unsafe {
        let s = TrainerCall::new(source.0, &o, &mut t).run(&mut e);
        assert_ok(s, &e);
        // A clip with a few invalid frames: the runs around them are used.
        let mut valid = vec![1u8; frames * 31];
        for j in 0..31 {
            valid[150 * 31 + j] = 0;
        }
        let clip = AddClipCall::new(t, &p, &valid, frames);
        assert_ok(clip.run(&mut e), &e);
        let mut ti = TrainerInfo::default();
        assert_eq!(info(t, &mut ti, e.p(), e.len()), OK);
        assert_eq!(
            (ti.clips, ti.frames_given, ti.frames_used, ti.new_joint_set),
            (2, 400, 399, 0)
        );
        // Cancelled at the second step: no model, the source unchanged.
        let mut out: H = null_mut();
        let (s, seen) = run_trainer(t, Some(stop_at_second_step), &mut out, &mut e);
        assert_eq!(s, CANCELLED, "{}", e.text());
        assert!(out.is_null());
        assert_eq!(seen.len(), 2);
        assert!(seen.iter().all(|(_, l)| l.is_finite()));
        let after = fill_ok(source.0, &p, &test_mask, frames, &fill_opts);
        assert_eq!(bits(&after.positions), bits(&before.positions));
        // A full run gives a model that fills and saves.
        let (s, seen) = run_trainer(t, Some(count_steps), &mut out, &mut e);
        assert_ok(s, &e);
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
        let mut nan = p.clone();
        nan[9] = f32::NAN;
        let none = vec![0u8; frames * 31];
        #[rustfmt::skip]
        let cases: &[Case<AddClipCall>] = &[
            ("short positions", &|a| a.positions_len -= 1, BAD_SHAPE, ""),
            ("NaN position", &|a| a.positions = nan.as_ptr(), INVALID_VALUE, ""),
            ("nothing valid", &|a| a.mask = none.as_ptr(), NOTHING_OBSERVED, ""),
            ("fps 0", &|a| a.fps = 0.0, INVALID_VALUE, ""),
            ("NULL trainer", &|a| a.trainer = null_mut(), NULL_ARGUMENT, ""),
            ("NULL positions", &|a| a.positions = null(), NULL_ARGUMENT, ""),
        ];
        check_cases(clip, cases);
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
        let empty = TrainerCall::new(source.0, &o, &mut t2);
        assert_ok(empty.run(&mut e), &e);
        assert_eq!(
            run(t2, None, null_mut(), &mut out2, e.p(), e.len()),
            NOTHING_OBSERVED
        );
        free(t2);
        let batch_0 = TrainOptions { batch: 0, ..o };
        let nan_rate = TrainOptions {
            learning_rate: f64::NAN,
            ..o
        };
        #[rustfmt::skip]
        let cases: &[Case<TrainerCall>] = &[
            ("batch 0", &|a| a.options = &batch_0, INVALID_VALUE, ""),
            ("NaN learning rate", &|a| a.options = &nan_rate, INVALID_VALUE, ""),
            ("NULL source", &|a| a.model = null_mut(), NULL_ARGUMENT, ""),
            ("NULL out", &|a| a.out = null_mut(), NULL_ARGUMENT, ""),
        ];
        check_cases(empty, cases);
    }
}

/// Another joint set (CMU without fingers and thumbs, 25 joints): new first and last layers,
/// statistics from the clips, and the layout names checked.
#[test]
fn fine_tuning_a_new_joint_set() {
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
    let names6 = [
        c("root"),
        c("lclavicle"),
        c("rclavicle"),
        c("head"),
        c("ltibia"),
        c("rtibia"),
    ];
    let layout = layout_names(&names6);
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
        let tuning = TrainerCall {
            joint_names: ptrs.as_ptr(),
            joints: keep.len(),
            parents: parents.as_ptr(),
            parents_len: parents.len(),
            ..TrainerCall::new(source.0, &o, &mut t)
        };
        let lthumb = c("lthumb");
        let wrong = LayoutNames {
            head: names6[4].as_ptr(),
            left_shoulder: lthumb.as_ptr(),
            ..layout
        };
        #[rustfmt::skip]
        let cases: &[Case<TrainerCall>] = &[
            ("a new set needs its layout", &|_| {}, NULL_ARGUMENT, ""),
            ("a layout of unknown joints", &|a| a.layout = &wrong, UNKNOWN_JOINT, ""),
        ];
        check_cases(tuning, cases);
        let with_layout = TrainerCall {
            layout: &layout,
            ..tuning
        };
        assert_ok(with_layout.run(&mut e), &e);
        let clip = AddClipCall::new(t, &p, &valid, frames);
        assert_ok(clip.run(&mut e), &e);
        let mut ti = TrainerInfo::default();
        assert_eq!(info(t, &mut ti, e.p(), e.len()), OK);
        assert_eq!((ti.joints, ti.new_joint_set), (25, 1));
        let mut out: H = null_mut();
        assert_ok(run(t, None, null_mut(), &mut out, e.p(), e.len()), &e);
        let tuned = Model(out);
        let mut mi = ModelInfo::default();
        assert_eq!(model_info(tuned.0, &mut mi, e.p(), e.len()), OK);
        assert_eq!(mi.joints, 25);
        // It fills clips of its own joint set.
        let mut mask = valid.clone();
        for f in 100..120 {
            mask[f * 25 + 17] = 0;
        }
        let mut op = vec![0f32; p.len()];
        let mut of = vec![0u8; mask.len()];
        let fo = network_options();
        let s = FillCall::new(tuned.0, &p, &mask, frames, &fo, &mut op, &mut of).run(&mut e);
        assert_ok(s, &e);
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
    let mut e = Err::new();
    // Seconds per `mab_fill` of the clip by `model` with `o`, over `n` runs.
    let time_fill = |model: H, o: &FillOptions, confidence: bool, n: usize| -> f64 {
        let mut op = vec![0f32; p.len()];
        let mut of = vec![0u8; mask.len()];
        let mut oc = vec![0f32; mask.len()];
        let mut call = FillCall::new(model, &p, &mask, frames, o, &mut op, &mut of);
        if confidence {
            call = call.with_confidence(&mut oc);
        }
        let mut e = Err::new();
        let t0 = std::time::Instant::now();
        for _ in 0..n {
            assert_ok(unsafe { call.run(&mut e) }, &e);
        }
        t0.elapsed().as_secs_f64() / n as f64
    };
    for (name, method) in [("spline", 0u32), ("linear", 1), ("pca", 2)] {
        let o = FillOptions {
            method,
            ..fill_defaults()
        };
        for confidence in [false, true] {
            let dt = time_fill(null_mut(), &o, confidence, 10);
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
        // Each confidence pass is a whole fill: fewer repeats keep the run short.
        let dt = time_fill(m.0, &o, passes > 0, if passes > 0 { 2 } else { 5 });
        println!(
            "fill mab ({}, confidence passes {passes}): {:.0} frames/s ({:.1} ms per 1000-frame clip)",
            path.display(),
            frames as f64 / dt,
            dt * 1e3
        );
    }
    // One fine-tune epoch over 36,000 frames (five minutes at 120 fps) of training clips, in
    // batches of the paper's 96 windows, the other settings the defaults.
    let o = TrainOptions {
        epochs: 1,
        batch: 96,
        ..defaults("mab_train_options_default")
    };
    let mut t: H = null_mut();
    let mut total = 0;
    unsafe {
        let s = TrainerCall::new(m.0, &o, &mut t).run(&mut e);
        assert_ok(s, &e);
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
            let s = AddClipCall::new(t, &v, &valid, n).run(&mut e);
            assert_eq!(s, OK, "{clip}: {}", e.text());
            total += n;
        }
        let mut out: H = null_mut();
        let t0 = std::time::Instant::now();
        let (s, steps) = run_trainer(t, Some(count_steps), &mut out, &mut e);
        assert_ok(s, &e);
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
    // `compiler` in `standard` with every warning an error, against the committed header.
    let strict = |compiler: &str, standard: &str| {
        let mut cmd = std::process::Command::new(compiler);
        cmd.args([standard, "-Wall", "-Wextra", "-Werror", "-pedantic", "-I"])
            .arg(root.join("cbindings"));
        cmd
    };
    for (compiler, standard, file, text) in [
        (
            "cc",
            "-std=c11",
            "probe.c",
            "#include \"mab.h\"\nint main(void) { return (int)mab_abi_version() - MAB_ABI_VERSION; }\n",
        ),
        (
            "c++",
            "-std=c++17",
            "probe.cpp",
            "#include \"mab.h\"\nint main() { mab_status s = MAB_STATUS_OK; return static_cast<int>(s); }\n",
        ),
    ] {
        let probe = dir.join(file);
        std::fs::write(&probe, text).unwrap();
        run(strict(compiler, standard).arg("-fsyntax-only").arg(&probe));
    }
    let exe = dir.join("example");
    run(strict("cc", "-std=c11")
        .args(["-O1", "-g"])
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
