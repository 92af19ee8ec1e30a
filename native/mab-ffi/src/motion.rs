//! Skeletons and motions: made from caller arrays, or read from ASF/AMC and BVH files.
//!
//! Rotations cross the ABI as unit quaternions `(w, x, y, z)` local to each joint's rest
//! orientation `C_j` (given in the armature's rest space). Inside, a joint's local rotation is
//! kept in the armature's axes, `q_j = C_j · r_j · C_j⁻¹` (what ASF's `axis` means too), so a
//! pose bone's rotation in Blender, which is `r_j`, goes in unchanged.

use crate::mab_status;
use crate::{
    get, guard, handle, input, item, optional_input, optional_text, put_string, some_frames, text,
    texts, Fail, Out, Res, Slot, Value,
};
use ::mab_motion::kinematics::{self, Forward, Pose, PoseSource};
use ::mab_motion::skeleton::{Axis, Channel, Joint, Skeleton, SourceFormat};
use glam::{DQuat, DVec3};
use std::ffi::c_char;
use std::path::Path;

/// A skeleton: joint names, parents, rest offsets and orientations, end points.
pub struct mab_skeleton {
    pub(crate) skel: Skeleton,
}

/// A motion read from a file: its skeleton, one pose per frame, and its frame rate.
pub struct mab_motion {
    pub(crate) skel: Skeleton,
    pub(crate) poses: Vec<Pose>,
    pub(crate) fps: f64,
}

/// Sizes of a motion.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct mab_motion_info {
    pub frames: usize,
    pub joints: usize,
    /// Measured points (joint origins and end points) of its skeleton.
    pub points: usize,
    /// Frames per second (AMC files do not say; CMU's 120 is used).
    pub fps: f64,
}

pub(crate) fn finite(values: &[f32], name: &str) -> Res<()> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(Fail::new(
            mab_status::InvalidValue,
            format!("{name}[{i}] is {}", values[i]),
        ));
    }
    Ok(())
}

/// A unit quaternion from `(w, x, y, z)`; `what` names it in errors.
pub(crate) fn quat(wxyz: &[f32], what: impl Fn() -> String) -> Res<DQuat> {
    let q = DQuat::from_xyzw(
        wxyz[1] as f64,
        wxyz[2] as f64,
        wxyz[3] as f64,
        wxyz[0] as f64,
    );
    let n = q.length();
    if !(n.is_finite() && n > 1e-6) {
        return Err(Fail::new(
            mab_status::InvalidValue,
            format!(
                "{} is not a rotation: ({}, {}, {}, {})",
                what(),
                wxyz[0],
                wxyz[1],
                wxyz[2],
                wxyz[3]
            ),
        ));
    }
    Ok(q / n)
}

/// A parent index as the ABI writes it: -1 for a root.
pub(crate) fn parent_index(parent: Option<usize>) -> i32 {
    parent.map_or(-1, |p| p as i32)
}

fn vec3(v: &[f32]) -> DVec3 {
    DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64)
}

pub(crate) fn build_skeleton(
    names: &[String],
    parents: &[i32],
    offsets: &[f32],
    rest: Option<&[f32]>,
    ends: Option<&[f32]>,
) -> Res<Skeleton> {
    let n = names.len();
    if n == 0 {
        return Err(Fail::new(
            mab_status::BadShape,
            "a skeleton needs at least one joint",
        ));
    }
    finite(offsets, "offsets")?;
    if let Some(e) = ends {
        finite(e, "ends")?;
    }
    let mut joints: Vec<Joint> = Vec::with_capacity(n);
    for (i, name) in names.iter().enumerate() {
        if name.is_empty() {
            return Err(Fail::new(
                mab_status::InvalidValue,
                format!("joint {i} has an empty name"),
            ));
        }
        if names[..i].contains(name) {
            return Err(Fail::new(
                mab_status::InvalidValue,
                format!("joint name {name:?} appears twice"),
            ));
        }
        let parent = match parents[i] {
            -1 if i == 0 => None,
            -1 => {
                return Err(Fail::new(
                    mab_status::InvalidValue,
                    format!("joint {i} ({name}) has no parent; only joint 0 may be the root"),
                ))
            }
            p if p >= 0 && (p as usize) < i => Some(p as usize),
            p => {
                return Err(Fail::new(
                    mab_status::InvalidValue,
                    format!("joint {i} ({name}) has parent {p}; parents must come before their children (and joint 0 must have -1)"),
                ))
            }
        };
        let axis = match rest {
            Some(r) => quat(&r[4 * i..4 * i + 4], || {
                format!("rest_orientations of joint {i} ({name})")
            })?,
            None => DQuat::IDENTITY,
        };
        let end = ends
            .map(|e| vec3(&e[3 * i..3 * i + 3]))
            .filter(|e| e.length() > 0.0);
        let mut channels = Vec::new();
        if parent.is_none() {
            channels.extend([Axis::X, Axis::Y, Axis::Z].map(Channel::Translation));
        }
        channels.extend([Axis::Z, Axis::X, Axis::Y].map(Channel::Rotation));
        joints.push(Joint {
            name: name.clone(),
            parent,
            offset: vec3(&offsets[3 * i..3 * i + 3]),
            axis,
            channels,
            end,
        });
    }
    let skel = Skeleton {
        name: "abi".into(),
        joints,
        metres_per_unit: 1.0,
        angles_in_degrees: false,
        source: SourceFormat::Bvh,
    };
    skel.validate()?;
    Ok(skel)
}

/// Frame `f` of the ABI's pose arrays (`float[frames][joints][4]` rotations `(w, x, y, z)`,
/// `float[frames][3]` metres, the root's displacement from its rest offset) into `pose`, a pose of `skel`; the caller
/// has checked that `translations` is finite.
pub(crate) fn pose_from_arrays_into(
    skel: &Skeleton,
    rotations: &[f32],
    translations: &[f32],
    f: usize,
    pose: &mut Pose,
) -> Res<()> {
    let n = skel.joints.len();
    let (Some(rs), Some(ts)) = (
        rotations.get(4 * f * n..4 * (f + 1) * n),
        translations.get(3 * f..3 * f + 3),
    ) else {
        return Err(Fail::new(
            mab_status::BadShape,
            format!("frame {f} is past the end of the arrays"),
        ));
    };
    if pose.rotations.len() != n || pose.offsets.len() != n {
        *pose = Pose::rest(skel);
    }
    for (j, joint) in skel.joints.iter().enumerate() {
        let r = quat(&rs[4 * j..4 * j + 4], || {
            format!("rotation of joint {j} ({}) in frame {f}", joint.name)
        })?;
        pose.rotations[j] = (joint.axis * r * joint.axis.inverse()).normalize();
        pose.offsets[j] = joint.offset;
    }
    pose.root_translation = vec3(ts) / skel.metres_per_unit;
    Ok(())
}

/// The caller's pose arrays (`float[frames][joints][4]` rotations, `float[frames][3]`
/// translations) as poses of `skel`, converted when a frame is read (the input is not copied).
pub(crate) struct PoseArrays<'a> {
    pub skel: &'a Skeleton,
    pub rotations: &'a [f32],
    pub translations: &'a [f32],
    pub frames: usize,
}

impl<'a> PoseArrays<'a> {
    /// The arrays behind `rotations` and `translations`, their lengths checked for `frames`
    /// (at least 1) frames of `skel`; the values are checked by [`PoseArrays::check_values`].
    pub unsafe fn new(
        skel: &'a Skeleton,
        (rotations, rotations_len): (*const f32, usize),
        (translations, translations_len): (*const f32, usize),
        frames: usize,
    ) -> Res<PoseArrays<'a>> {
        some_frames(frames)?;
        let joints = skel.joints.len();
        let rotations =
            unsafe { input(rotations, rotations_len, [frames, joints, 4], "rotations") }?;
        let translations =
            unsafe { input(translations, translations_len, [frames, 3], "translations") }?;
        Ok(PoseArrays {
            skel,
            rotations,
            translations,
            frames,
        })
    }

    /// Finite translations and a rotation in every entry: each frame is converted once now, so
    /// that a bad value fails before any work, naming its frame.
    pub fn check_values(&self) -> Res<()> {
        finite(self.translations, "translations")?;
        let mut pose = Pose::rest(self.skel);
        for f in 0..self.frames {
            pose_from_arrays_into(self.skel, self.rotations, self.translations, f, &mut pose)?;
        }
        Ok(())
    }
}

impl PoseSource for PoseArrays<'_> {
    fn frames(&self) -> usize {
        self.frames
    }

    fn pose_into(&self, f: usize, out: &mut Pose) -> ::mab_motion::Result<()> {
        pose_from_arrays_into(self.skel, self.rotations, self.translations, f, out)
            .map_err(|e| ::mab_motion::Error::Invalid(e.message))
    }
}

/// ABI arrays from poses (the inverse of [`pose_from_arrays_into`]).
pub(crate) fn arrays_from_poses(skel: &Skeleton, poses: &[Pose]) -> (Vec<f32>, Vec<f32>) {
    let mut rotations = Vec::with_capacity(poses.len() * skel.joints.len() * 4);
    let mut translations = Vec::with_capacity(poses.len() * 3);
    for pose in poses {
        push_pose_arrays(skel, pose, &mut rotations, &mut translations);
    }
    (rotations, translations)
}

/// One pose of [`arrays_from_poses`], appended.
pub(crate) fn push_pose_arrays(
    skel: &Skeleton,
    pose: &Pose,
    rotations: &mut Vec<f32>,
    translations: &mut Vec<f32>,
) {
    for (j, joint) in skel.joints.iter().enumerate() {
        let r = (joint.axis.inverse() * pose.rotations[j] * joint.axis).normalize();
        // One hemisphere, so curves written key by key do not flip sign.
        let r = if r.w < 0.0 { -r } else { r };
        rotations.extend([r.w as f32, r.x as f32, r.y as f32, r.z as f32]);
    }
    let t = pose.root_translation * skel.metres_per_unit;
    translations.extend([t.x as f32, t.y as f32, t.z as f32]);
}

/// Makes a skeleton from arrays.
///
/// - `names`: `joints` NUL-terminated UTF-8 names, unique, non-empty (copied).
/// - `parents`: `joints` indices; `-1` for joint 0 (the root), otherwise an index smaller
///   than the joint's own.
/// - `offsets`: `float[joints][3]`, metres: each joint's origin relative to its parent's
///   origin in the armature's rest space (the root's: its rest position).
/// - `rest_orientations`: `float[joints][4]` `(w, x, y, z)`, each joint's rest orientation in
///   the armature's space (Blender: `bone.matrix_local`'s rotation); NULL = identity.
/// - `ends`: `float[joints][3]` metres, a joint's end point relative to its origin in rest
///   space (Blender: tail − head) for joints whose end is measured (leaves); a zero vector = no
///   end; NULL = none.
///
/// The skeleton's measured points are each joint's origin, then (right after it) its end if it
/// has one; see `mab_skeleton_point_name`. On success `*out` receives a new handle the caller
/// frees with `mab_skeleton_free`. NULL `names`, `parents`, `offsets` or `out`:
/// `MAB_STATUS_NULL_ARGUMENT`; a length other than the shapes above: `MAB_STATUS_BAD_SHAPE`;
/// NaN/Inf, a zero quaternion, a bad parent or a repeated name: `MAB_STATUS_INVALID_VALUE`.
/// Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_new(
    names: *const *const c_char,
    joints: usize,
    parents: *const i32,
    parents_len: usize,
    offsets: *const f32,
    offsets_len: usize,
    rest_orientations: *const f32,
    rest_orientations_len: usize,
    ends: *const f32,
    ends_len: usize,
    out: *mut *mut mab_skeleton,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        let names = unsafe { texts(names, joints, "names") }?;
        let parents = unsafe { input(parents, parents_len, joints, "parents") }?;
        let offsets = unsafe { input(offsets, offsets_len, [joints, 3], "offsets") }?;
        let rest = unsafe {
            optional_input(
                rest_orientations,
                rest_orientations_len,
                [joints, 4],
                "rest_orientations",
            )
        }?;
        let ends = unsafe { optional_input(ends, ends_len, [joints, 3], "ends") }?;
        let skel = build_skeleton(&names, parents, offsets, rest, ends)?;
        slot.put(mab_skeleton { skel });
        Ok(())
    })
}

/// Frees a skeleton. NULL is ignored. Not to be called while another thread uses the handle.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_free(skeleton: *mut mab_skeleton) {
    unsafe { crate::free_handle(skeleton) }
}

/// The number of joints and of measured points (joint origins plus end points). Either
/// output may be NULL if not wanted. NULL `skeleton`: `MAB_STATUS_NULL_ARGUMENT`.
/// Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_counts(
    skeleton: *const mab_skeleton,
    joints: *mut usize,
    points: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let s = unsafe { handle(skeleton, "skeleton") }?;
        let j = unsafe { Value::optional(joints, "joints") }?;
        let p = unsafe { Value::optional(points, "points") }?;
        if let Some(j) = j {
            j.put(s.skel.joints.len());
        }
        if let Some(p) = p {
            p.put(s.skel.points().len());
        }
        Ok(())
    })
}

/// Copies joint `index`'s name into `buf` (string convention: `buf == NULL && buf_len == 0`
/// only reports the length in `*out_len`; otherwise the name and its NUL must fit in `buf_len`
/// bytes or the call returns `MAB_STATUS_BUFFER_TOO_SMALL` and writes nothing; `*out_len`,
/// if `out_len` is not NULL, receives the length without the NUL). An index past the last
/// joint: `MAB_STATUS_UNKNOWN_JOINT`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_joint_name(
    skeleton: *const mab_skeleton,
    index: usize,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let s = unsafe { handle(skeleton, "skeleton") }?;
        let j = item(&s.skel.joints, index, "joint", mab_status::UnknownJoint)?;
        unsafe { put_string(&j.name, buf, buf_len, out_len, "the joint name") }
    })
}

/// Copies measured point `index`'s name into `buf` (same string convention as
/// `mab_skeleton_joint_name`). A joint origin is named after its joint; an end point is
/// `<joint>_end` (an ASF skeleton's points are its root and its bones' ends, named after the
/// bones). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_point_name(
    skeleton: *const mab_skeleton,
    index: usize,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let s = unsafe { handle(skeleton, "skeleton") }?;
        let points = s.skel.points();
        let p = item(&points, index, "point", mab_status::UnknownJoint)?;
        unsafe { put_string(&p.name, buf, buf_len, out_len, "the point name") }
    })
}

/// Writes each joint's parent index (`-1` for the root) into `parents` (`joints` elements),
/// and each measured point's parent point into `point_parents` (`points` elements); either
/// may be NULL if not wanted. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_parents(
    skeleton: *const mab_skeleton,
    parents: *mut i32,
    parents_len: usize,
    point_parents: *mut i32,
    point_parents_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let s = unsafe { handle(skeleton, "skeleton") }?;
        let points = s.skel.points();
        let a = unsafe { Out::optional(parents, parents_len, s.skel.joints.len(), "parents") }?;
        let b = unsafe {
            Out::optional(
                point_parents,
                point_parents_len,
                points.len(),
                "point_parents",
            )
        }?;
        a.write(s.skel.joints.iter().map(|j| parent_index(j.parent)));
        b.write(points.iter().map(|p| parent_index(p.parent)));
        Ok(())
    })
}

/// The rest description in the form `mab_skeleton_new` takes: `offsets` `float[joints][3]`
/// metres, `rest_orientations` `float[joints][4]` `(w, x, y, z)`, `ends` `float[joints][3]`
/// metres (zero where a joint has no end). Each may be NULL if not wanted. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_rest(
    skeleton: *const mab_skeleton,
    offsets: *mut f32,
    offsets_len: usize,
    rest_orientations: *mut f32,
    rest_orientations_len: usize,
    ends: *mut f32,
    ends_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let s = unsafe { handle(skeleton, "skeleton") }?;
        let n = s.skel.joints.len();
        let m = s.skel.metres_per_unit;
        let o = unsafe { Out::optional(offsets, offsets_len, 3 * n, "offsets") }?;
        let r = unsafe {
            Out::optional(
                rest_orientations,
                rest_orientations_len,
                4 * n,
                "rest_orientations",
            )
        }?;
        let e = unsafe { Out::optional(ends, ends_len, 3 * n, "ends") }?;
        let joints = &s.skel.joints;
        let metres = |v: DVec3| (v * m).to_array().map(|v| v as f32);
        o.write(joints.iter().flat_map(|j| metres(j.offset)));
        r.write(
            joints
                .iter()
                .flat_map(|j| [j.axis.w, j.axis.x, j.axis.y, j.axis.z].map(|v| v as f32)),
        );
        e.write(
            joints
                .iter()
                .flat_map(|j| metres(j.end.unwrap_or(DVec3::ZERO))),
        );
        Ok(())
    })
}

/// Reads a take: a `.bvh` file on its own (`asf_path` NULL), or an `.amc` file with its
/// skeleton `asf_path` (NULL = `NN.asf` beside `NN_MM.amc`). Paths are UTF-8. Lengths come
/// out in metres (CMU and cgspeed files are in ASF units, 0.0254/0.45 m; other BVH units are
/// guessed from the skeleton's height). On success `*out` receives a handle the caller frees
/// with `mab_motion_free`. A missing file: `MAB_STATUS_IO`; a malformed one:
/// `MAB_STATUS_PARSE` with file and line in the message. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_motion_read(
    path: *const c_char,
    asf_path: *const c_char,
    out: *mut *mut mab_motion,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        let path = unsafe { text(path, "path") }?;
        let asf = unsafe { optional_text(asf_path, "asf_path") }?;
        let (skel, clip) = ::mab_motion::io::read_motion(Path::new(path), asf.map(Path::new))?;
        let poses = kinematics::poses_from_clip(&skel, &clip)?;
        slot.put(mab_motion {
            skel,
            poses,
            fps: clip.fps,
        });
        Ok(())
    })
}

/// Frees a motion. NULL is ignored.
#[no_mangle]
pub unsafe extern "C" fn mab_motion_free(motion: *mut mab_motion) {
    unsafe { crate::free_handle(motion) }
}

/// Frames, joints, points and frame rate of a motion. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_motion_get_info(
    motion: *const mab_motion,
    out: *mut mab_motion_info,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    unsafe {
        get(motion, "motion", out, err, err_len, |m| {
            Ok(mab_motion_info {
                frames: m.poses.len(),
                joints: m.skel.joints.len(),
                points: m.skel.points().len(),
                fps: m.fps,
            })
        })
    }
}

/// A new handle to a copy of the motion's skeleton (the caller frees it with
/// `mab_skeleton_free`). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_motion_skeleton(
    motion: *const mab_motion,
    out: *mut *mut mab_skeleton,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let m = unsafe { handle(motion, "motion") }?;
        let slot = unsafe { Slot::new(out, "out") }?;
        slot.put(mab_skeleton {
            skel: m.skel.clone(),
        });
        Ok(())
    })
}

/// The motion in the form `mab_repair` takes: `rotations` `float[frames][joints][4]`
/// `(w, x, y, z)` local to each joint's rest orientation, and `translations` `float[frames][3]`
/// metres, the root's displacement from its rest offset. Either may be NULL if not wanted.
/// Translation channels of non-root joints are not carried (such joints keep their rest
/// offsets in the ABI). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_motion_pose_arrays(
    motion: *const mab_motion,
    rotations: *mut f32,
    rotations_len: usize,
    translations: *mut f32,
    translations_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let m = unsafe { handle(motion, "motion") }?;
        let (frames, joints) = (m.poses.len(), m.skel.joints.len());
        let r =
            unsafe { Out::optional(rotations, rotations_len, [frames, joints, 4], "rotations") }?;
        let t =
            unsafe { Out::optional(translations, translations_len, [frames, 3], "translations") }?;
        let (rv, tv) = arrays_from_poses(&m.skel, &m.poses);
        r.write(rv);
        t.write(tv);
        Ok(())
    })
}

/// World positions of the motion's measured points, `float[frames][points][3]`, metres, y up
/// (the file's axes). Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_motion_positions(
    motion: *const mab_motion,
    positions: *mut f32,
    positions_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let m = unsafe { handle(motion, "motion") }?;
        let points = m.skel.points().len();
        let o = unsafe {
            Out::new(
                positions,
                positions_len,
                [m.poses.len(), points, 3],
                "positions",
            )
        }?;
        let p = kinematics::forward_poses(&m.skel, &m.poses)?;
        o.write(p.data.iter().map(|v| *v as f32));
        Ok(())
    })
}

/// World positions of the skeleton's measured points for poses given as arrays: the forward
/// kinematics `mab_repair` and `mab_detect_poses` run, for a caller that needs the points
/// themselves (to draw them, or to train on them).
///
/// - `rotations`: `float[frames][joints][4]` `(w, x, y, z)` local to each joint's rest
///   orientation; `translations`: `float[frames][3]` metres, the root's displacement from its
///   rest offset (the arrays of `mab_repair` and `mab_motion_pose_arrays`).
/// - `out_positions`: `float[frames][points][3]`, metres, in the skeleton's rest space
///   (`mab_skeleton_point_name` order of points).
///
/// NULL `skeleton`, `rotations`, `translations` or `out_positions`: `MAB_STATUS_NULL_ARGUMENT`;
/// zero frames or a length other than those shapes: `MAB_STATUS_BAD_SHAPE`; a translation that
/// is NaN/Inf or a rotation that is not one (zero, NaN): `MAB_STATUS_INVALID_VALUE`, naming
/// the frame. `out_positions` is written only on success. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_skeleton_positions(
    skeleton: *const mab_skeleton,
    rotations: *const f32,
    rotations_len: usize,
    translations: *const f32,
    translations_len: usize,
    frames: usize,
    out_positions: *mut f32,
    out_positions_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let skel = &unsafe { handle(skeleton, "skeleton") }?.skel;
        let (rot, tr) = ((rotations, rotations_len), (translations, translations_len));
        let poses = unsafe { PoseArrays::new(skel, rot, tr, frames) }?;
        poses.check_values()?;
        let mut fk = Forward::new(skel)?;
        let out = unsafe {
            Out::new(
                out_positions,
                out_positions_len,
                [frames, fk.points(), 3],
                "out_positions",
            )
        }?;
        let mut values = Vec::with_capacity(out_positions_len);
        let mut frame = vec![0.0; 3 * fk.points()];
        let mut pose = Pose::rest(skel);
        for f in 0..frames {
            poses.pose_into(f, &mut pose)?;
            fk.points_into(&pose, &mut frame)?;
            values.extend(frame.iter().map(|v| *v as f32));
        }
        out.write(values);
        Ok(())
    })
}
