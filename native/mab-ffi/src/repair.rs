//! Repairing a motion: skeleton + rotations + mask → repaired rotations and a bone-length
//! report, through mab-motion's repair (the code `mab repair` runs too).

use crate::fill::{filler, mab_fill_options, settings};
use crate::model::mab_model;
use crate::motion::{mab_skeleton, push_pose_arrays, PoseArrays};
use crate::{
    get, guard, handle, input, item, mab_status, optional_handle, optional_input,
    options_or_default, put_default, put_string, zero_one_mask, Fail, Out, Res, Slot,
};
use ::mab_core::repair::{builtin_map, filler_joints, Repair};
use ::mab_motion::kinematics::{Pose, PoseSource};
use ::mab_motion::repair::{self, BoneReport, JointMap, RepairOptions};
use ::mab_motion::Mask;
use std::ffi::c_char;

/// Options of `mab_repair`; get the defaults from `mab_repair_options_default`.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct mab_repair_options {
    /// How the positions are filled (method, maximum gap, edge policy, frame rate);
    /// `confidence_passes` is not used here.
    pub fill: mab_fill_options,
    /// 1 (default): a masked joint hides every point below it (a wrong forearm rotation moves
    /// the hand too); 0: only the points at the masked bone's end.
    pub mask_descendants: u8,
}

impl Default for mab_repair_options {
    fn default() -> Self {
        mab_repair_options {
            fill: mab_fill_options::default(),
            mask_descendants: 1,
        }
    }
}

/// One bone of the report: how far the filled positions' bone length departs from the clip's
/// own length of that bone, over the frames where one of its ends was filled.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct mab_bone_report {
    /// The filler's joint at the bone's end (a model joint with `MAB_METHOD_MAB`, else a point
    /// of the rig); its name via `mab_repair_result_bone_name`.
    pub joint: usize,
    pub frames_filled: usize,
    /// The bone's length in this clip (median over frames with both ends observed; the rest
    /// length if there are none), millimetres.
    pub reference_mm: f64,
    pub mean_mm: f64,
    pub max_mm: f64,
    pub mean_percent: f64,
    pub max_percent: f64,
}

/// Counts of a repair result.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct mab_repair_counts {
    pub frames: usize,
    pub joints: usize,
    /// Entries of the bone report.
    pub bones: usize,
    /// Rig joints that were masked but that no mapped point pins: left as they were.
    pub unmapped: usize,
    /// (frame, joint) rotations that the repair rewrote.
    pub changed: usize,
    /// Model-space samples that were filled.
    pub filled: usize,
}

/// The outcome of `mab_repair`, immutable: read it from any number of threads. It holds only
/// what its accessors hand out (the rotation and translation arrays, the changed mask and the
/// report), about 0.5 KB per frame of a 31-joint rig.
pub struct mab_repair_result {
    rotations: Vec<f32>,
    translations: Vec<f32>,
    /// `(frames, joints)`, true where the repair rewrote the joint.
    changed: Mask,
    bones: Vec<BoneReport>,
    unmapped: Vec<String>,
    map: JointMap,
    filled_samples: usize,
    frames: usize,
    joints: usize,
}

/// The default options: spline fill, no gap limit, edges filled, 120 fps, descendants masked.
#[no_mangle]
pub unsafe extern "C" fn mab_repair_options_default(out: *mut mab_repair_options) -> mab_status {
    unsafe { put_default(out) }
}

/// Repairs the masked ranges of a motion.
///
/// - `model`: needed for `MAB_METHOD_MAB` (its joints are the filler's), ignored otherwise.
/// - `skeleton`: the rig (from `mab_skeleton_new` or `mab_motion_skeleton`).
/// - `rotations`: `float[frames][joints][4]` `(w, x, y, z)` local to each joint's rest
///   orientation; `translations`: `float[frames][3]` metres, the root's displacement from its
///   rest offset. `mask`: `uint8_t[frames][joints]`, 1 = trust this joint's rotation in this
///   frame, 0 = occluded (repair it); values under the mask are still read as the starting
///   point but may be anything finite.
/// - `joint_map`: `int32_t[model joints]`, for each of the filler's joints the rig point
///   (`mab_skeleton_point_name` order) that is that joint, or -1; NULL = the built-in rules:
///   with `MAB_METHOD_MAB`, CMU ASF names, both cgspeed BVH naming schemes, CMU bone names on a
///   BVH-style rig, or equal point names (`mab_skeleton_map` returns the map they make); with a
///   classical method the rig's own points (a map, if given, is then read against CMU's 31
///   joints).
/// - `options`: NULL = `mab_repair_options_default`.
///
/// Points that sit on their parent's point at rest (the zeroed offsets of cgspeed files) are
/// treated as never observed and never written back. Unmapped rig joints keep their rotations
/// and are listed in the result. On success `*out` receives a result the caller frees with
/// `mab_repair_result_free`. Everything masked: `MAB_STATUS_NOTHING_OBSERVED`; a map that maps
/// nothing or an out-of-range entry: `MAB_STATUS_UNKNOWN_JOINT`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_repair(
    model: *const mab_model,
    skeleton: *const mab_skeleton,
    rotations: *const f32,
    rotations_len: usize,
    translations: *const f32,
    translations_len: usize,
    mask: *const u8,
    mask_len: usize,
    frames: usize,
    joint_map: *const i32,
    joint_map_len: usize,
    options: *const mab_repair_options,
    out: *mut *mut mab_repair_result,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        let skel = &unsafe { handle(skeleton, "skeleton") }?.skel;
        let model = unsafe { optional_handle(model, "model") }?;
        let opts: mab_repair_options = unsafe { options_or_default(options) }?;
        let s = settings(&opts.fill)?;
        let joints = skel.joints.len();
        let (rot, tr) = ((rotations, rotations_len), (translations, translations_len));
        let source = unsafe { PoseArrays::new(skel, rot, tr, frames) }?;
        let mask = unsafe { input(mask, mask_len, [frames, joints], "mask") }?;
        let trusted = zero_one_mask(mask, frames, joints, "mask", "joint")?;
        source.check_values()?;
        let mut pose = Pose::rest(skel);
        let map = unsafe { optional_input(joint_map, joint_map_len, joint_map_len, "joint_map") }?;
        let filler = filler(model, s.method)?;
        let options = RepairOptions {
            mask_descendants: opts.mask_descendants != 0,
            max_gap: s.max_gap,
            edge: s.edge,
        };
        let repair = Repair::new(skel, &filler, map, options, s.fps)?;
        // The result's arrays are written as the repair hands out its frames, each frame it
        // does not hand out converted from the input on the way. Reserved now, they take no
        // memory until written, which is after the filler has given its arrays back.
        let mut rotations_out: Vec<f32> = Vec::with_capacity(frames * joints * 4);
        let mut translations_out: Vec<f32> = Vec::with_capacity(frames * 3);
        let mut next = 0usize;
        // Frames `*next..to` from the input, converted as a repaired frame is.
        let mut copy_through = |next: &mut usize,
                                to: usize,
                                rotations_out: &mut Vec<f32>,
                                translations_out: &mut Vec<f32>|
         -> ::mab_motion::Result<()> {
            while *next < to {
                source.pose_into(*next, &mut pose)?;
                push_pose_arrays(skel, &pose, rotations_out, translations_out);
                *next += 1;
            }
            Ok(())
        };
        let report = repair.run_with(skel, &source, &trusted, &mut |f, repaired| {
            copy_through(&mut next, f, &mut rotations_out, &mut translations_out)?;
            push_pose_arrays(skel, &repaired, &mut rotations_out, &mut translations_out);
            next = f + 1;
            Ok(())
        })?;
        copy_through(&mut next, frames, &mut rotations_out, &mut translations_out)?;
        if rotations_out.len() != frames * joints * 4 || translations_out.len() != frames * 3 {
            return Err(Fail::new(
                mab_status::Internal,
                "the repair handed its frames out of order",
            ));
        }
        drop(trusted);
        let filled_samples = report.filled.filled.data.iter().filter(|c| **c).count();
        slot.put(mab_repair_result {
            rotations: rotations_out,
            translations: translations_out,
            changed: report.changed,
            bones: report.bones,
            unmapped: report.unmapped,
            map: report.map,
            filled_samples,
            frames,
            joints,
        });
        Ok(())
    })
}

/// How the built-in rules map a rig onto the filler's joints: the map `mab_repair` uses with
/// `MAB_METHOD_MAB` when `joint_map` is NULL, for a caller to show, check or edit and pass
/// back as `joint_map`.
///
/// - `model`: the filler's joints are the model's; NULL = CMU's 31 joints (the order of
///   PROTOCOL.md: root, lhipjoint, lfemur, ...), the joints of the default model.
/// - `skeleton`: the rig.
/// - `out_map`: `int32_t[joints]`, `joints` being the model's joint count (31 for NULL), and
///   `out_map_len` exactly that (else `MAB_STATUS_BAD_SHAPE`). Entry `m` receives the rig
///   point (`mab_skeleton_point_name` order) that stands for joint `m`, or -1 where no rule
///   places it. The rules: an ASF skeleton's points by bone name; on a BVH-style rig, for
///   CMU's joints, the two cgspeed naming schemes and CMU's bone names by position (an ASF
///   bone's end is the next BVH joint's origin, or a leaf's End Site); point names equal to
///   joint names; the rule that maps the most joints wins. A joint whose point sits on its
///   parent's point at rest (the zeroed offsets of cgspeed files) is still mapped here;
///   `mab_repair` treats it as never observed and never writes it back.
///
/// A rig onto which nothing maps: `MAB_STATUS_UNKNOWN_JOINT`, as `mab_repair`. NULL
/// `skeleton` or `out_map`: `MAB_STATUS_NULL_ARGUMENT`. `out_map` is written only on success.
/// Thread-safe; both handles stay the caller's.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_map(
    model: *const mab_model,
    skeleton: *const mab_skeleton,
    out_map: *mut i32,
    out_map_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let skel = &unsafe { handle(skeleton, "skeleton") }?.skel;
        let model = unsafe { optional_handle(model, "model") }?;
        let (names, parents) = filler_joints(model.map(|m| &*m.loaded));
        let out = unsafe { Out::new(out_map, out_map_len, names.len(), "out_map") }?;
        let map = builtin_map(skel, &names, &parents)?;
        out.write(
            map.points
                .iter()
                .map(|p| p.and_then(|p| i32::try_from(p).ok()).unwrap_or(-1)),
        );
        Ok(())
    })
}

/// Frees a repair result. NULL is ignored.
#[no_mangle]
pub unsafe extern "C" fn mab_repair_result_free(result: *mut mab_repair_result) {
    unsafe { crate::free_handle(result) }
}

/// Frames, joints, report entries, unmapped joints, changed rotations and filled samples.
#[no_mangle]
pub unsafe extern "C" fn mab_repair_result_counts(
    result: *const mab_repair_result,
    out: *mut mab_repair_counts,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    unsafe {
        get(result, "result", out, err, err_len, |r| {
            Ok(mab_repair_counts {
                frames: r.frames,
                joints: r.joints,
                bones: r.bones.len(),
                unmapped: r.unmapped.len(),
                changed: r.changed.data.iter().filter(|c| **c).count(),
                filled: r.filled_samples,
            })
        })
    }
}

/// The repaired motion in `mab_repair`'s input form: `rotations` `float[frames][joints][4]`,
/// `translations` `float[frames][3]`; either may be NULL. Outside the masked ranges the values
/// are the input's (up to the quaternion's sign, which is made `w >= 0`). `changed`
/// (`uint8_t[frames][joints]`, may be NULL): 1 where the rotation (or, for the root, the
/// translation) was rewritten. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_repair_result_pose_arrays(
    result: *const mab_repair_result,
    rotations: *mut f32,
    rotations_len: usize,
    translations: *mut f32,
    translations_len: usize,
    changed: *mut u8,
    changed_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let r = unsafe { handle(result, "result") }?;
        let ro =
            unsafe { Out::optional(rotations, rotations_len, r.rotations.len(), "rotations") }?;
        let to = unsafe {
            Out::optional(
                translations,
                translations_len,
                r.translations.len(),
                "translations",
            )
        }?;
        let co = unsafe { Out::optional(changed, changed_len, r.changed.data.len(), "changed") }?;
        ro.write(r.rotations.iter().copied());
        to.write(r.translations.iter().copied());
        co.write(r.changed.data.iter().map(|c| *c as u8));
        Ok(())
    })
}

fn bone(r: &mab_repair_result, index: usize) -> Res<&BoneReport> {
    item(&r.bones, index, "report entry", mab_status::UnknownJoint)
}

/// Report entry `index` (0 ≤ index < `bones` of `mab_repair_result_counts`). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_repair_result_bone(
    result: *const mab_repair_result,
    index: usize,
    out: *mut mab_bone_report,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    unsafe {
        get(result, "result", out, err, err_len, |r| {
            let b = bone(r, index)?;
            Ok(mab_bone_report {
                joint: b.joint,
                frames_filled: b.frames_filled,
                reference_mm: b.reference_m * 1000.0,
                mean_mm: b.mean_mm,
                max_mm: b.max_mm,
                mean_percent: b.mean_percent,
                max_percent: b.max_percent,
            })
        })
    }
}

/// The name of report entry `index`'s bone (its end joint), by the string convention of
/// `mab_skeleton_joint_name`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_repair_result_bone_name(
    result: *const mab_repair_result,
    index: usize,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let r = unsafe { handle(result, "result") }?;
        let b = bone(r, index)?;
        unsafe { put_string(&b.name, buf, buf_len, out_len, "the bone name") }
    })
}

/// The name of unmapped rig joint `index` (0 ≤ index < `unmapped`), by the string convention
/// of `mab_skeleton_joint_name`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_repair_result_unmapped_name(
    result: *const mab_repair_result,
    index: usize,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let r = unsafe { handle(result, "result") }?;
        let name = item(
            &r.unmapped,
            index,
            "unmapped entry",
            mab_status::UnknownJoint,
        )?;
        unsafe { put_string(name, buf, buf_len, out_len, "the joint name") }
    })
}

/// The whole report as JSON (`bones` with `bone`, `frames_filled`, `reference_mm`,
/// `mean_mm`, `max_mm`, `mean_percent`, `max_percent` and `ranges`, the same per run of
/// filled frames with `frame_start`, `frame_end`; `unmapped`; `joint_map`, the rule that
/// mapped the rig), by the string convention of `mab_skeleton_joint_name`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_repair_result_report_json(
    result: *const mab_repair_result,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let r = unsafe { handle(result, "result") }?;
        let text =
            repair::report_json_of(&r.bones, &r.unmapped, &r.map, r.filled_samples).to_string();
        unsafe { put_string(&text, buf, buf_len, out_len, "the report") }
    })
}
