//! Forward and inverse kinematics: channel values ↔ poses ↔ world positions of points.
//!
//! A [`Pose`] is one frame in rotation form: the root translation and every joint's local
//! rotation `axis * R(channels) * axis⁻¹`, as quaternions (so it is independent of the channel
//! layout and of Euler singularities). Forward kinematics composes, parent first:
//!
//! ```text
//! W_j      = W_parent * local_j
//! origin_j = origin_parent + W_parent * offset_j      (root: offset_0 + root translation)
//! end_j    = origin_j + W_j * end_j
//! ```
//!
//! and answers the [`Skeleton::points`] in metres, y up (the file's own axes).
//!
//! Inverse kinematics ([`inverse`]) goes the other way with the skeleton's fixed lengths: each
//! joint, parent first, starts from a reference rotation (which carries the twist about a bone
//! that positions cannot tell) and turns by the smallest rotation that points its bone(s) at
//! the target points. [`interpolate_reference`] builds that reference inside gaps from the
//! frames around them, and [`repair_poses`] is the whole repair step of DESIGN.md ("filled
//! positions + original poses outside the gap → repaired poses inside it"). Rotations from
//! [`inverse`] are free; [`inverse_within_dofs`] keeps each joint to its own channels (an ASF
//! knee has one), so that the result writes back to the file exactly; [`pose_to_frame`] and
//! [`clip_from_poses`] do the writing.
//!
//! Translation channels replace the matching component of the joint's offset (the reading of
//! [`Joint::local_origin`](crate::skeleton::Joint::local_origin), of Blender's BVH importer, and of BVH files
//! that give every joint six channels: their position values are the offsets). For the root a
//! pose keeps the displacement from the rest offset in [`Pose::root_translation`] (with CMU's
//! zero root offsets that is the channel values themselves); for other joints it keeps the
//! per-frame offsets in [`Pose::offsets`].

use crate::linalg::{cholesky, cholesky_solve};
use crate::rotation::decompose_outer_first;
use crate::skeleton::{Axis, Channel, Clip, PointKind, Skeleton};
use crate::{Error, Mask, Positions, Result};
use glam::{DQuat, DVec3};

mod inverse;
mod reference;
mod repair_step;
mod to_channels;
mod within_dofs;

pub use inverse::inverse;
use inverse::inverse_labelled;
pub use reference::{interpolate_reference, GapReference, PoseCache, PoseSource};
pub use repair_step::{known_joints, repair_poses, repair_poses_at};
pub use to_channels::{clip_from_poses, pose_to_frame, pose_to_frame_near};
pub use within_dofs::inverse_within_dofs;
use within_dofs::ChannelFit;

/// One frame in rotation form (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Pose {
    /// The root's displacement from its rest offset, file units: the root origin is
    /// `offsets[0] + root_translation`. (The root's translation channels hold its position;
    /// CMU roots rest at the origin, so there the two are the same numbers.)
    pub root_translation: DVec3,
    /// Per joint, the local rotation `axis * R(channels) * axis⁻¹`.
    pub rotations: Vec<DQuat>,
    /// Per joint, its origin relative to its parent's origin in the parent's frame, file units:
    /// the skeleton's offset, except where non-root translation channels move it. The root's
    /// entry is the root offset (its translation is `root_translation`).
    pub offsets: Vec<DVec3>,
}

impl Pose {
    /// The rest pose: no rotation, no translation.
    pub fn rest(skel: &Skeleton) -> Pose {
        Pose {
            root_translation: DVec3::ZERO,
            rotations: vec![DQuat::IDENTITY; skel.joints.len()],
            offsets: skel.joints.iter().map(|j| j.offset).collect(),
        }
    }

    /// A pose from each joint's rotation in its own rest frame (`R(channels)`, what a Blender
    /// pose bone and the C ABI hold) and the root's displacement from its rest offset.
    pub fn from_rest_frame_rotations(
        skel: &Skeleton,
        root_translation: DVec3,
        rotations: &[DQuat],
    ) -> Result<Pose> {
        let mut pose = Pose::rest(skel);
        if rotations.len() != skel.joints.len() {
            return Err(Error::Shape(format!(
                "{} rotations for skeleton {:?} of {} joints",
                rotations.len(),
                skel.name,
                skel.joints.len()
            )));
        }
        for (j, (joint, q)) in skel.joints.iter().zip(rotations).enumerate() {
            if !(q.is_finite() && q.length_squared() > 0.0) {
                return Err(Error::Invalid(format!(
                    "rotation of joint {:?} is not a rotation: {q:?}",
                    joint.name
                )));
            }
            pose.rotations[j] = (joint.axis * q.normalize() * joint.axis.inverse()).normalize();
        }
        pose.root_translation = root_translation;
        Ok(pose)
    }

    /// Each joint's rotation in its own rest frame, `axis⁻¹ * local * axis` (= `R(channels)`).
    pub fn rest_frame_rotations(&self, skel: &Skeleton) -> Result<Vec<DQuat>> {
        self.check(skel)?;
        Ok(skel
            .joints
            .iter()
            .zip(&self.rotations)
            .map(|(j, q)| (j.axis.inverse() * *q * j.axis).normalize())
            .collect())
    }

    fn check(&self, skel: &Skeleton) -> Result<()> {
        let n = skel.joints.len();
        if self.rotations.len() != n || self.offsets.len() != n {
            return Err(Error::Shape(format!(
                "pose has {} rotations and {} offsets, skeleton {:?} has {n} joints",
                self.rotations.len(),
                self.offsets.len(),
                skel.name
            )));
        }
        Ok(())
    }
}

/// What the solvers need to know about a skeleton, worked out once per call.
struct Rig<'a> {
    skel: &'a Skeleton,
    /// Per point: its joint and kind.
    points: Vec<(usize, PointKind)>,
    /// Per joint: the point at its origin / at its end, if it has one.
    origin_point: Vec<Option<usize>>,
    end_point: Vec<Option<usize>>,
    children: Vec<Vec<usize>>,
    rotation_channels: Vec<usize>,
    /// Lengths below this (file units) count as zero: the bone gives no direction.
    tiny: f64,
}

impl<'a> Rig<'a> {
    fn new(skel: &'a Skeleton) -> Result<Rig<'a>> {
        skel.validate()?;
        let n = skel.joints.len();
        let mut origin_point = vec![None; n];
        let mut end_point = vec![None; n];
        let mut points = Vec::new();
        for (i, p) in skel.points().iter().enumerate() {
            if p.joint >= n {
                return Err(Error::Invalid(format!(
                    "point {:?} names joint {} of {n}",
                    p.name, p.joint
                )));
            }
            match p.kind {
                PointKind::Origin => origin_point[p.joint] = Some(i),
                PointKind::End => end_point[p.joint] = Some(i),
            }
            points.push((p.joint, p.kind));
        }
        let mut children = vec![Vec::new(); n];
        for (i, j) in skel.joints.iter().enumerate() {
            if let Some(p) = j.parent {
                children[p].push(i);
            }
        }
        let rotation_channels = skel
            .joints
            .iter()
            .map(|j| {
                j.channels
                    .iter()
                    .filter(|c| matches!(c, Channel::Rotation(_)))
                    .count()
            })
            .collect();
        let scale = skel
            .joints
            .iter()
            .flat_map(|j| [j.offset.length(), j.end.map_or(0.0, |e| e.length())])
            .fold(0.0, f64::max);
        Ok(Rig {
            skel,
            points,
            origin_point,
            end_point,
            children,
            rotation_channels,
            tiny: 1e-9 * scale.max(1e-300),
        })
    }

    /// World origins (file units) and world rotations of every joint.
    fn world(&self, pose: &Pose, origins: &mut Vec<DVec3>, worlds: &mut Vec<DQuat>) {
        origins.clear();
        worlds.clear();
        for (i, joint) in self.skel.joints.iter().enumerate() {
            // `validate` put every parent before its child, so these indices exist.
            let (o, w) = match joint.parent {
                None => (pose.offsets[i] + pose.root_translation, pose.rotations[i]),
                Some(p) => (
                    origins[p] + worlds[p] * pose.offsets[i],
                    worlds[p] * pose.rotations[i],
                ),
            };
            origins.push(o);
            worlds.push(w);
        }
    }

    /// Point positions in metres, written into `out` (`points * 3` values).
    fn points_into(&self, origins: &[DVec3], worlds: &[DQuat], out: &mut [f64]) {
        let m = self.skel.metres_per_unit;
        for (k, &(j, kind)) in self.points.iter().enumerate() {
            let p = match kind {
                PointKind::Origin => origins[j],
                PointKind::End => {
                    origins[j] + worlds[j] * self.skel.joints[j].end.unwrap_or(DVec3::ZERO)
                }
            };
            out[3 * k] = p.x * m;
            out[3 * k + 1] = p.y * m;
            out[3 * k + 2] = p.z * m;
        }
    }

    /// The points whose position, relative to joint `j`'s origin, is `W_j * v` for a fixed
    /// `v` (in `j`'s frame): its end, its children's origins, and what hangs from children that
    /// cannot rotate. These are what pin down `j`'s rotation. Pushes `(v, point)`.
    fn pinning(&self, pose: &Pose, j: usize, out: &mut Vec<(DVec3, usize)>, stack: &mut Vec<Walk>) {
        out.clear();
        stack.clear();
        if let (Some(e), Some(p)) = (self.skel.joints[j].end, self.end_point[j]) {
            out.push((e, p));
        }
        for &c in &self.children[j] {
            stack.push(Walk {
                joint: c,
                turn: DQuat::IDENTITY,
                base: DVec3::ZERO,
            });
        }
        while let Some(w) = stack.pop() {
            let o = w.base + w.turn * pose.offsets[w.joint];
            if let Some(p) = self.origin_point[w.joint] {
                out.push((o, p));
            }
            if self.rotation_channels[w.joint] == 0 {
                let turn = w.turn * pose.rotations[w.joint];
                if let (Some(e), Some(p)) = (self.skel.joints[w.joint].end, self.end_point[w.joint])
                {
                    out.push((o + turn * e, p));
                }
                for &g in &self.children[w.joint] {
                    stack.push(Walk {
                        joint: g,
                        turn,
                        base: o,
                    });
                }
            }
        }
    }
}

struct Walk {
    joint: usize,
    turn: DQuat,
    base: DVec3,
}

fn angle_scale(skel: &Skeleton) -> f64 {
    if skel.angles_in_degrees {
        std::f64::consts::PI / 180.0
    } else {
        1.0
    }
}

fn component(v: DVec3, axis: Axis) -> f64 {
    match axis {
        Axis::X => v.x,
        Axis::Y => v.y,
        Axis::Z => v.z,
    }
}

/// One frame's channel values (in the skeleton's layout and units) as a [`Pose`].
///
/// Rotation channels compose per [`Skeleton::rotation_listed_outer_first`], in degrees or
/// radians per [`Skeleton::angles_in_degrees`]; translation channels are described in the
/// module docs.
pub fn pose_from_frame(skel: &Skeleton, values: &[f64]) -> Result<Pose> {
    if values.len() != skel.channel_count() {
        return Err(Error::Shape(format!(
            "{} channel values for skeleton {:?}, which has {} channels",
            values.len(),
            skel.name,
            skel.channel_count()
        )));
    }
    let scale = angle_scale(skel);
    let outer_first = skel.rotation_listed_outer_first();
    let mut pose = Pose::rest(skel);
    let mut rest = values;
    for (i, joint) in skel.joints.iter().enumerate() {
        // The length check above makes every joint's slice exist.
        let (mine, after) = rest.split_at(joint.channels.len().min(rest.len()));
        rest = after;
        let origin = joint.local_origin(mine);
        if i == 0 {
            pose.root_translation = origin - joint.offset;
        } else {
            pose.offsets[i] = origin;
        }
        let mut r = DQuat::IDENTITY;
        for (channel, v) in joint.channels.iter().zip(mine) {
            if let Channel::Rotation(axis) = *channel {
                let f = DQuat::from_axis_angle(axis.unit(), v * scale);
                r = if outer_first { r * f } else { f * r };
            }
        }
        pose.rotations[i] = (joint.axis * r * joint.axis.inverse()).normalize();
    }
    Ok(pose)
}

/// Every frame of `clip` as a [`Pose`].
pub fn poses_from_clip(skel: &Skeleton, clip: &Clip) -> Result<Vec<Pose>> {
    check_clip(skel, clip)?;
    (0..clip.frames)
        .map(|f| pose_from_frame(skel, clip.frame(f)))
        .collect()
}

fn check_clip(skel: &Skeleton, clip: &Clip) -> Result<()> {
    if clip.channels != skel.channel_count() || clip.data.len() != clip.frames * clip.channels {
        return Err(Error::Shape(format!(
            "clip of {} frames x {} channels ({} values) for skeleton {:?} with {} channels",
            clip.frames,
            clip.channels,
            clip.data.len(),
            skel.name,
            skel.channel_count()
        )));
    }
    Ok(())
}

/// World positions of every [`Skeleton::points`] point, metres, y up.
pub fn forward_pose(skel: &Skeleton, pose: &Pose) -> Result<Vec<DVec3>> {
    let rig = Rig::new(skel)?;
    pose.check(skel)?;
    let (mut origins, mut worlds) = (Vec::new(), Vec::new());
    rig.world(pose, &mut origins, &mut worlds);
    let mut flat = vec![0.0; rig.points.len() * 3];
    rig.points_into(&origins, &worlds, &mut flat);
    Ok(flat
        .chunks_exact(3)
        .map(|c| DVec3::new(c[0], c[1], c[2]))
        .collect())
}

/// World origin of every joint (not every point: a BVH End Site or an ASF bone end is not a
/// joint origin), metres, y up. Blender's pose-bone heads are these.
pub fn joint_origins(skel: &Skeleton, pose: &Pose) -> Result<Vec<DVec3>> {
    let rig = Rig::new(skel)?;
    pose.check(skel)?;
    let (mut origins, mut worlds) = (Vec::new(), Vec::new());
    rig.world(pose, &mut origins, &mut worlds);
    Ok(origins
        .into_iter()
        .map(|o| o * skel.metres_per_unit)
        .collect())
}

/// Forward kinematics of every frame: `(frames, points, 3)` in metres. For a CMU ASF skeleton
/// the points are the 31 joints of PROTOCOL.md in its order.
pub fn forward(skel: &Skeleton, clip: &Clip) -> Result<Positions> {
    let poses = poses_from_clip(skel, clip)?;
    forward_poses(skel, &poses)
}

/// Forward kinematics of a sequence of poses: `(frames, points, 3)` in metres.
pub fn forward_poses(skel: &Skeleton, poses: &[Pose]) -> Result<Positions> {
    let rig = Rig::new(skel)?;
    let mut out = Positions::zeros(poses.len(), rig.points.len());
    let (mut origins, mut worlds) = (Vec::new(), Vec::new());
    for (f, pose) in poses.iter().enumerate() {
        pose.check(skel)
            .map_err(|e| Error::Shape(format!("frame {f}: {e}")))?;
        rig.world(pose, &mut origins, &mut worlds);
        rig.points_into(&origins, &worlds, out.frame_mut(f));
    }
    Ok(out)
}

/// Per point, its distance to its parent point at rest, metres (the ASF bone length; 0 for the
/// root and for points that sit on their parent). Rigid skeletons keep these in every frame.
pub fn rest_point_lengths(skel: &Skeleton) -> Result<Vec<f64>> {
    let rest = forward_pose(skel, &Pose::rest(skel))?;
    Ok(skel
        .points()
        .iter()
        .enumerate()
        .map(|(i, p)| match p.parent.and_then(|q| rest.get(q)) {
            Some(q) => rest.get(i).map_or(0.0, |r| r.distance(*q)),
            None => 0.0,
        })
        .collect())
}

/// Forward kinematics one pose at a time, the rig worked out once: the same numbers as
/// [`forward_poses`] gives for that frame.
pub struct Forward<'a> {
    rig: Rig<'a>,
    origins: Vec<DVec3>,
    worlds: Vec<DQuat>,
}

impl<'a> Forward<'a> {
    pub fn new(skel: &'a Skeleton) -> Result<Forward<'a>> {
        Ok(Forward {
            rig: Rig::new(skel)?,
            origins: Vec::new(),
            worlds: Vec::new(),
        })
    }

    /// Points of the skeleton (as [`Skeleton::points`]).
    pub fn points(&self) -> usize {
        self.rig.points.len()
    }

    /// The pose's points in metres, `points * 3` values written into `out`.
    pub fn points_into(&mut self, pose: &Pose, out: &mut [f64]) -> Result<()> {
        pose.check(self.rig.skel)?;
        if out.len() != 3 * self.rig.points.len() {
            return Err(Error::Shape(format!(
                "{} values for the positions of {} points",
                out.len(),
                self.rig.points.len()
            )));
        }
        self.rig.world(pose, &mut self.origins, &mut self.worlds);
        self.rig.points_into(&self.origins, &self.worlds, out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::inverse::best_turn;
    use super::to_channels::{coordinate_ascent, twist_angle, two_axis_angles};
    use super::*;

    fn close(a: DQuat, b: DQuat) -> bool {
        a.dot(b).abs() > 1.0 - 1e-12
    }

    #[test]
    fn horn_recovers_a_rotation_from_three_directions() {
        let truth = DQuat::from_euler(glam::EulerRot::ZXY, 0.7, -1.2, 2.5);
        let dirs = [
            DVec3::X,
            DVec3::new(0.3, 1.0, -0.2),
            DVec3::new(-0.5, 0.1, 0.9),
        ];
        let pairs: Vec<_> = dirs
            .iter()
            .map(|d| (d.normalize(), truth * d.normalize(), 1.0))
            .collect();
        let got = best_turn(&pairs);
        assert!(got.dot(truth).abs() > 1.0 - 1e-12, "{got:?} vs {truth:?}");
    }

    #[test]
    fn collinear_directions_give_the_smallest_turn() {
        let from = DVec3::new(1.0, 2.0, 0.5).normalize();
        let to = DVec3::new(-0.3, 1.0, 1.5).normalize();
        let arc = DQuat::from_rotation_arc(from, to);
        let got = best_turn(&[(from, to, 1.0), (from, to, 2.0)]);
        assert!(close(got, arc), "{got:?} vs {arc:?}");
    }

    #[test]
    fn nearest_single_and_double_axis_rotations() {
        // A pure rotation about the axis comes back exactly.
        let q = DQuat::from_rotation_y(0.8);
        assert!((twist_angle(q, DVec3::Y) - 0.8).abs() < 1e-12);
        let q = DQuat::from_rotation_x(0.4) * DQuat::from_rotation_z(-1.3);
        let [a, b] = two_axis_angles(q, DVec3::X, DVec3::Z);
        assert!(
            (a - 0.4).abs() < 1e-12 && (b + 1.3).abs() < 1e-12,
            "{a} {b}"
        );
        // For any rotation, the 2-axis answer beats every point of a fine grid.
        let q = DQuat::from_euler(glam::EulerRot::XYZ, 0.9, 0.6, -2.0);
        let [a, b] = two_axis_angles(q, DVec3::Y, DVec3::Z);
        let best = (DQuat::from_rotation_y(a) * DQuat::from_rotation_z(b))
            .dot(q)
            .abs();
        let n = 400;
        for i in 0..n {
            for k in 0..n {
                let (u, v) = (
                    std::f64::consts::TAU * i as f64 / n as f64,
                    std::f64::consts::TAU * k as f64 / n as f64,
                );
                let d = (DQuat::from_rotation_y(u) * DQuat::from_rotation_z(v))
                    .dot(q)
                    .abs();
                assert!(d <= best + 1e-12, "grid {u} {v}: {d} > {best}");
            }
        }
        // Coordinate ascent agrees with the closed form.
        let ca = coordinate_ascent(q, &[Axis::Y, Axis::Z]);
        let got = (DQuat::from_rotation_y(ca[0]) * DQuat::from_rotation_z(ca[1]))
            .dot(q)
            .abs();
        assert!((got - best).abs() < 1e-10);
    }

    #[test]
    fn both_tait_bryan_solutions_are_the_same_rotation() {
        let pi = std::f64::consts::PI;
        for (axes, _) in crate::rotation::TAIT_BRYAN {
            let q = crate::rotation::compose_outer_first(&axes, &[0.3, 1.1, -2.2]);
            let [a, b, c] = decompose_outer_first(q, axes);
            let other = crate::rotation::compose_outer_first(&axes, &[a + pi, pi - b, c + pi]);
            assert!(close(q, other), "{axes:?}");
        }
    }

    /// A hidden-point mask of `frames x points` with `gaps` runs on points chosen by a fixed
    /// LCG, some touching the first or last frame (all of a repair's reference cases).
    fn lcg_mask(frames: usize, points: usize, gaps: usize, max_len: usize, seed: u64) -> Mask {
        let mut state = seed;
        let mut next = |n: usize| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as usize) % n.max(1)
        };
        let mut m = Mask::all_observed(frames, points);
        for _ in 0..gaps {
            let p = next(points);
            let len = 1 + next(max_len);
            let start = next(frames + 10).saturating_sub(5);
            for f in start..(start + len).min(frames) {
                m.set(f, p, false);
            }
        }
        m
    }

    /// The frame-by-frame reference and the chunked solve are what `mab_repair` runs on a
    /// million frames; they must give the whole-clip functions' bits, on a rig whose knees
    /// take the channel fit (ASF) and on one that does not (BVH), with more gaps than the pose
    /// cache has slots open at once.
    #[test]
    fn frame_by_frame_reference_and_chunked_solve_match_the_whole_clip() {
        let d = crate::cmu::data_dir();
        let (asf, asf_clip) =
            crate::io::read_motion(&d.join("cmu/subjects/02/02_01.amc"), None).unwrap();
        let (bvh, bvh_clip) = crate::bvh::read_bvh(&d.join("cmu/bvh/08_01_1.bvh")).unwrap();
        for (seed, (skel, clip)) in [(1u64, (&asf, &asf_clip)), (2, (&bvh, &bvh_clip))] {
            let poses = poses_from_clip(skel, clip).unwrap();
            let truth = forward_poses(skel, &poses).unwrap();
            let observed = lcg_mask(truth.frames, truth.points, 120, 40, seed);
            let known = known_joints(skel, &observed).unwrap();
            let whole = interpolate_reference(&poses, &known).unwrap();
            let by_frame = GapReference::new(&known).unwrap();
            let mut cache = PoseCache::new();
            let mut pose = Pose::rest(skel);
            // Backwards too, so that the cache is hit and evicted out of order.
            for f in (0..poses.len()).chain((0..poses.len()).rev()) {
                by_frame
                    .reference_into(poses.as_slice(), f, &mut cache, &mut pose)
                    .unwrap();
                assert_eq!(pose, whole[f], "{}: reference of frame {f}", skel.name);
            }

            // Targets off the truth where hidden, so that the solve has work to do.
            let mut targets = truth.clone();
            for f in 0..targets.frames {
                for k in 0..targets.points {
                    if !observed.observed(f, k) {
                        let p = targets.get(f, k) + DVec3::new(0.01, -0.02, 0.015);
                        targets.set(f, k, p);
                    }
                }
            }
            let all = repair_poses(skel, &targets, &poses, &observed).unwrap();
            let rows: Vec<usize> = (0..poses.len()).filter(|f| f % 3 != 1).collect();
            for chunk in rows.chunks(7) {
                let mut t = Positions::zeros(chunk.len(), targets.points);
                let mut k = Mask::all_observed(chunk.len(), skel.joints.len());
                for (r, &f) in chunk.iter().enumerate() {
                    t.frame_mut(r).copy_from_slice(targets.frame(f));
                    for j in 0..skel.joints.len() {
                        k.set(r, j, known.observed(f, j));
                    }
                }
                let original: Vec<Pose> = chunk.iter().map(|&f| poses[f].clone()).collect();
                let reference: Vec<Pose> = chunk.iter().map(|&f| whole[f].clone()).collect();
                let got =
                    repair_poses_at(skel, &|r| chunk[r], &t, &original, &reference, &k).unwrap();
                for (r, &f) in chunk.iter().enumerate() {
                    assert_eq!(got[r], all[f], "{}: solved frame {f}", skel.name);
                }
            }
            assert!(
                (0..poses.len()).any(|f| all[f] != poses[f]),
                "{}: nothing was solved",
                skel.name
            );
        }
    }
}
