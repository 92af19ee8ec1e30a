//! Detecting suspicious ranges: in world positions (mab-motion's detectors), or in a take's
//! poses (mab-core's `detect::detect_take`, what `mab repair --detect` runs).

use crate::fill::parents_input;
use crate::motion::{mab_skeleton, PoseArrays};
use crate::{
    get, guard, handle, input, item, mab_status, optional_input, options_or_default, product,
    put_default, some_frames_and_points, zero_one_mask, Fail, Slot,
};
use ::mab_motion::detect::{self, DetectOptions, Kind};
use ::mab_motion::Positions;
use std::ffi::c_char;

/// Kinds of detected range (`mab_range.kind`).
#[repr(u32)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum mab_range_kind {
    /// A jump off the point's smooth path, far beyond the take's own jitter.
    Spike = 0,
    /// The point stands still while all its skeleton neighbours move.
    Frozen = 1,
    /// The distance to the parent point departs from its median over the take.
    BoneLength = 2,
}

/// Thresholds of `mab_detect`; get the defaults from `mab_detect_options_default`.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct mab_detect_options {
    /// 1 = run this detector, 0 = skip it.
    pub spikes: u8,
    pub frozen: u8,
    pub bone_lengths: u8,
    /// Robust z-score, `(r − median) / (1.4826 · MAD)` of the point's distance `r` from the
    /// cubic through the two frames on each side, above which a frame is a spike (when `r` is
    /// also above `spike_min_jump`). Default 12.
    pub spike_threshold: f64,
    /// Metres per second under which a point is still. Default 0.01.
    pub frozen_speed: f64,
    /// Metres per second every neighbour must exceed. Default 0.3.
    pub neighbour_speed: f64,
    /// Shortest still run that counts, frames (at least 2). Default 8.
    pub frozen_min_frames: usize,
    /// A bone is flagged where its length departs from its median by more than this
    /// fraction of it (default 0.1) and by more than `bone_absolute` metres (default 0.01).
    pub bone_relative: f64,
    pub bone_absolute: f64,
    /// A spike must also put the point at least this many metres off its smooth path.
    /// Default 0.02.
    pub spike_min_jump: f64,
}

impl Default for mab_detect_options {
    fn default() -> Self {
        let d = DetectOptions::default();
        mab_detect_options {
            spikes: 1,
            frozen: 1,
            bone_lengths: 1,
            spike_threshold: d.spike_threshold,
            frozen_speed: d.frozen_speed,
            neighbour_speed: d.neighbour_speed,
            frozen_min_frames: d.frozen_min_frames,
            bone_relative: d.bone_relative,
            bone_absolute: d.bone_absolute,
            spike_min_jump: d.spike_min_jump,
        }
    }
}

/// One detected range: `point` in frames `first_frame..=last_frame` (0-based, inclusive).
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct mab_range {
    /// From `mab_detect`: the point. From `mab_detect_poses`: the joint whose rotation moves
    /// the point that looks wrong (the bone to repair).
    pub point: usize,
    pub first_frame: usize,
    pub last_frame: usize,
    /// A `mab_range_kind` value.
    pub kind: u32,
    /// The largest score in the range: the z-score for spikes, the neighbours' mean speed over
    /// the point's for frozen points, the relative length deviation for bones.
    pub score: f64,
}

/// The ranges `mab_detect` found, immutable.
pub struct mab_ranges {
    ranges: Vec<mab_range>,
}

/// The default thresholds (every detector on).
#[no_mangle]
pub unsafe extern "C" fn mab_detect_options_default(out: *mut mab_detect_options) -> mab_status {
    unsafe { put_default(out) }
}

/// Finds suspicious ranges in world positions.
///
/// `positions`: `float[frames][points][3]` metres; `mask`: `uint8_t[frames][points]` (1 =
/// observed; missing entries are not read nor flagged), NULL = all observed; `parents`:
/// `int32_t[points]` (-1 for a root), NULL = the CMU hierarchy when `points` is 31 (otherwise
/// `MAB_STATUS_NULL_ARGUMENT`); `fps` > 0; `options` NULL = defaults. On success `*out`
/// receives the ranges, sorted by point then first frame, which the caller frees with
/// `mab_ranges_free`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_detect(
    positions: *const f32,
    positions_len: usize,
    mask: *const u8,
    mask_len: usize,
    frames: usize,
    points: usize,
    parents: *const i32,
    parents_len: usize,
    fps: f64,
    options: *const mab_detect_options,
    out: *mut *mut mab_ranges,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        some_frames_and_points(frames, points)?;
        let n3 = product(&[frames, points, 3], "positions")?;
        let n = product(&[frames, points], "mask")?;
        let o: mab_detect_options = unsafe { options_or_default(options) }?;
        let p = unsafe { input(positions, positions_len, n3, "positions") }?;
        let m = unsafe { optional_input(mask, mask_len, n, "mask") }?;
        let mut pos = Positions::from_vec(frames, points, p.iter().map(|v| *v as f64).collect())?;
        let mask = match m {
            None => None,
            Some(m) => {
                let mk = zero_one_mask(m, frames, points, "mask", "point")?;
                for (k, _) in mk.data.iter().enumerate().filter(|(_, o)| !**o) {
                    pos.data[3 * k..3 * k + 3].fill(0.0);
                }
                Some(mk)
            }
        };
        let parents = match unsafe { parents_input(parents, parents_len, points) }? {
            Some(p) => p,
            None if points == 31 => ::mab_motion::masks::CMU_PARENTS.to_vec(),
            None => {
                return Err(Fail::new(
                    mab_status::NullArgument,
                    format!(
                        "parents is NULL and {points} points are not the CMU 31; pass the parents"
                    ),
                ))
            }
        };
        let found = detect::detect(&pos, mask.as_ref(), &parents, fps, &detect_options(&o))?;
        let ranges = found
            .iter()
            .map(|r| range(r.point, r.first, r.last, r.kind, r.score))
            .collect();
        slot.put(mab_ranges { ranges });
        Ok(())
    })
}

fn detect_options(o: &mab_detect_options) -> DetectOptions {
    DetectOptions {
        spikes: o.spikes != 0,
        spike_threshold: o.spike_threshold,
        frozen: o.frozen != 0,
        frozen_speed: o.frozen_speed,
        neighbour_speed: o.neighbour_speed,
        frozen_min_frames: o.frozen_min_frames,
        bone_lengths: o.bone_lengths != 0,
        bone_relative: o.bone_relative,
        bone_absolute: o.bone_absolute,
        spike_min_jump: o.spike_min_jump,
    }
}

fn range(index: usize, first: usize, last: usize, kind: Kind, score: f64) -> mab_range {
    mab_range {
        point: index,
        first_frame: first,
        last_frame: last,
        kind: match kind {
            Kind::Spike => mab_range_kind::Spike,
            Kind::Frozen => mab_range_kind::Frozen,
            Kind::BoneLength => mab_range_kind::BoneLength,
        } as u32,
        score,
    }
}

/// Finds suspicious ranges in a take given as poses, and reports each on the bone to repair:
/// the detection of `mab repair --detect`.
///
/// - `skeleton`: the rig; `rotations`, `translations`: its poses, the arrays of `mab_repair`
///   (`float[frames][joints][4]` `(w, x, y, z)` local to each joint's rest orientation,
///   `float[frames][3]` metres, the root's displacement from its rest offset).
/// - `keyed`: `uint8_t[frames][joints]`, 1 = the joint has its key in that frame, 0 = it does
///   not (the pose there is an interpolation, not data); NULL = every key is there.
/// - `fps` > 0; `options` NULL = `mab_detect_options_default`.
///
/// The skeleton's points (`mab_skeleton_positions`) are judged as by `mab_detect`, with these
/// rules: a point is read only in frames where the joint whose rotation moves it (an end
/// point's own joint, a joint origin's parent) and every joint above that one are keyed; a
/// point that sits on its parent point at rest (the zeroed offsets of cgspeed files) is never
/// read; each range is reported on the joint that moves its point (`mab_range.point` holds
/// that joint's index), and dropped where the same joint or one above it has a range of the
/// same kind over overlapping frames (a wrong forearm moves the whole hand). On success `*out`
/// receives the ranges, sorted by joint then first frame, which the caller frees with
/// `mab_ranges_free`. NULL `skeleton`, `rotations`, `translations` or `out`:
/// `MAB_STATUS_NULL_ARGUMENT`; zero frames or a length other than the shapes above:
/// `MAB_STATUS_BAD_SHAPE`; a `keyed` value other than 0 or 1, a bad rotation or translation, a
/// bad option or `fps`: `MAB_STATUS_INVALID_VALUE`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_detect_poses(
    skeleton: *const mab_skeleton,
    rotations: *const f32,
    rotations_len: usize,
    translations: *const f32,
    translations_len: usize,
    keyed: *const u8,
    keyed_len: usize,
    frames: usize,
    fps: f64,
    options: *const mab_detect_options,
    out: *mut *mut mab_ranges,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        let skel = &unsafe { handle(skeleton, "skeleton") }?.skel;
        let o: mab_detect_options = unsafe { options_or_default(options) }?;
        let (rot, tr) = ((rotations, rotations_len), (translations, translations_len));
        let poses = unsafe { PoseArrays::new(skel, rot, tr, frames) }?;
        poses.check_values()?;
        let joints = skel.joints.len();
        let keys = unsafe { optional_input(keyed, keyed_len, [frames, joints], "keyed") }?
            .map(|k| zero_one_mask(k, frames, joints, "keyed value", "joint"))
            .transpose()?;
        let found =
            ::mab_core::detect::detect_take(skel, &poses, keys.as_ref(), fps, &detect_options(&o))?;
        let ranges = found
            .iter()
            .map(|r| range(r.joint, r.first, r.last, r.kind, r.score))
            .collect();
        slot.put(mab_ranges { ranges });
        Ok(())
    })
}

/// How many ranges were found.
#[no_mangle]
pub unsafe extern "C" fn mab_ranges_count(
    ranges: *const mab_ranges,
    out: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    unsafe { get(ranges, "ranges", out, err, err_len, |r| Ok(r.ranges.len())) }
}

/// Range `index` (0 ≤ index < count); past the end: `MAB_STATUS_BAD_SHAPE`.
#[no_mangle]
pub unsafe extern "C" fn mab_ranges_get(
    ranges: *const mab_ranges,
    index: usize,
    out: *mut mab_range,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    unsafe {
        get(ranges, "ranges", out, err, err_len, |r| {
            item(&r.ranges, index, "range", mab_status::BadShape).copied()
        })
    }
}

/// Frees detected ranges. NULL is ignored.
#[no_mangle]
pub unsafe extern "C" fn mab_ranges_free(ranges: *mut mab_ranges) {
    unsafe { crate::free_handle(ranges) }
}
