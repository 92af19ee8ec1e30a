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

// ---------------------------------------------------------------------------------------------
// Inverse kinematics

/// Rotations that reproduce `targets` (points in metres, `(frames, points, 3)`) with the
/// skeleton's fixed lengths, one [`Pose`] per frame.
///
/// Joints are solved parent first. Each starts from its `reference` rotation (same frame) and
/// turns by the smallest rotation that points the vectors that pin it (its bone, and child
/// origins or the bones of children that cannot rotate) at their targets: one vector → the
/// minimal swing; several → the least-squares best-fit rotation (Horn's quaternion method,
/// ties broken toward the reference). A joint that nothing pins (all its children sit on its
/// origin and rotate themselves) keeps its reference. The root translation comes from the
/// root's target; per-frame offsets are the reference's. Rotations are free (quaternions):
/// [`pose_to_frame`] says how a joint with fewer than three rotation channels is written back.
pub fn inverse(skel: &Skeleton, targets: &Positions, reference: &[Pose]) -> Result<Vec<Pose>> {
    inverse_labelled(skel, targets, reference, &|f| f)
}

/// [`inverse`] of rows that are frames `frame_of(row)` of a longer clip (as the errors name
/// them).
fn inverse_labelled(
    skel: &Skeleton,
    targets: &Positions,
    reference: &[Pose],
    frame_of: &dyn Fn(usize) -> usize,
) -> Result<Vec<Pose>> {
    let rig = Rig::new(skel)?;
    if targets.points != rig.points.len()
        || targets.data.len() != targets.frames * targets.points * 3
    {
        return Err(Error::Shape(format!(
            "targets have {} points per frame, skeleton {:?} has {}",
            targets.points,
            skel.name,
            rig.points.len()
        )));
    }
    if reference.len() != targets.frames {
        return Err(Error::Shape(format!(
            "{} reference poses for {} frames of targets",
            reference.len(),
            targets.frames
        )));
    }
    let names = skel.points();
    let inv_m = 1.0 / skel.metres_per_unit;
    let mut solver = Solver::default();
    let mut out = Vec::with_capacity(targets.frames);
    for (row_index, refpose) in reference.iter().enumerate() {
        let f = frame_of(row_index);
        refpose
            .check(skel)
            .map_err(|e| Error::Shape(format!("reference frame {f}: {e}")))?;
        let row = targets.frame(row_index);
        solver.target.clear();
        for (k, c) in row.chunks_exact(3).enumerate() {
            if !c.iter().all(|v| v.is_finite()) {
                return Err(Error::Invalid(format!(
                    "target of point {:?} in frame {f} is not finite: {c:?}",
                    names.get(k).map_or("?", |p| p.name.as_str())
                )));
            }
            solver.target.push(DVec3::new(c[0], c[1], c[2]) * inv_m);
        }
        out.push(solver.solve(&rig, refpose));
    }
    Ok(out)
}

#[derive(Default)]
struct Solver {
    target: Vec<DVec3>,
    origins: Vec<DVec3>,
    worlds: Vec<DQuat>,
    pins: Vec<(DVec3, usize)>,
    stack: Vec<Walk>,
    pairs: Vec<(DVec3, DVec3, f64)>,
}

impl Solver {
    fn solve(&mut self, rig: &Rig, reference: &Pose) -> Pose {
        let skel = rig.skel;
        let mut pose = reference.clone();
        if let Some(t) = rig.origin_point[0].and_then(|p| self.target.get(p)) {
            pose.root_translation = *t - pose.offsets[0];
        }
        self.origins.clear();
        self.worlds.clear();
        for (j, joint) in skel.joints.iter().enumerate() {
            let (origin, parent_world) = match joint.parent {
                None => (pose.offsets[0] + pose.root_translation, DQuat::IDENTITY),
                Some(p) => (
                    self.origins[p] + self.worlds[p] * pose.offsets[j],
                    self.worlds[p],
                ),
            };
            let start = parent_world * pose.rotations[j];
            let mut world = start;
            if rig.rotation_channels[j] > 0 {
                rig.pinning(&pose, j, &mut self.pins, &mut self.stack);
                self.pairs.clear();
                for &(v, p) in &self.pins {
                    let t = self.target[p] - origin;
                    let (lv, lt) = (v.length(), t.length());
                    if lv > rig.tiny && lt > rig.tiny {
                        self.pairs.push((start * v / lv, t / lt, lv));
                    }
                }
                world = (best_turn(&self.pairs) * start).normalize();
                pose.rotations[j] = (parent_world.inverse() * world).normalize();
            }
            self.origins.push(origin);
            self.worlds.push(world);
        }
        pose
    }
}

/// The rotation `S` that best turns each unit `from` onto its unit `to` (weights `w`): the
/// shortest arc when the `from` directions all lie on one line (the twist about it is then
/// free, and the smallest turn keeps the reference's), else the least-squares fit.
fn best_turn(pairs: &[(DVec3, DVec3, f64)]) -> DQuat {
    let Some(&(main_from, main_to, _)) = pairs.iter().max_by(|a, b| a.2.total_cmp(&b.2)) else {
        return DQuat::IDENTITY;
    };
    let total: f64 = pairs.iter().map(|p| p.2).sum();
    // Weighted mean squared sine between each direction and the heaviest one. Below 1e-8
    // (about 1e-4 rad) the twist about the line is too weakly determined to trust the fit.
    let spread: f64 = pairs
        .iter()
        .map(|(from, _, w)| w * from.cross(main_from).length_squared())
        .sum::<f64>()
        / total;
    if spread < 1e-8 {
        return DQuat::from_rotation_arc(main_from, main_to);
    }
    // Horn (1987): the best rotation is the top eigenvector of N(S), S = Σ w from toᵀ.
    let mut s = [[0.0f64; 3]; 3];
    for (a, b, w) in pairs {
        let (a, b) = (a.to_array(), b.to_array());
        for (r, row) in s.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v += w * a[r] * b[c];
            }
        }
    }
    let [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]] = s;
    let n = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let v = top_eigenvector4(n);
    DQuat::from_xyzw(v[1], v[2], v[3], v[0]).normalize()
}

/// Eigenvector of the largest eigenvalue of a symmetric 4×4 matrix (cyclic Jacobi).
fn top_eigenvector4(mut a: [[f64; 4]; 4]) -> [f64; 4] {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let norm: f64 = a.iter().flatten().map(|x| x * x).sum::<f64>().sqrt();
    for _sweep in 0..64 {
        let off: f64 = (0..4)
            .flat_map(|p| (0..4).filter(move |q| *q != p).map(move |q| (p, q)))
            .map(|(p, q)| a[p][q] * a[p][q])
            .sum::<f64>()
            .sqrt();
        if off <= 1e-15 * norm || off == 0.0 {
            break;
        }
        for p in 0..3 {
            for q in p + 1..4 {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // A ← Jᵀ A J, columns then rows.
                for row in a.iter_mut() {
                    let (akp, akq) = (row[p], row[q]);
                    row[p] = c * akp - s * akq;
                    row[q] = s * akp + c * akq;
                }
                let (rp, rq) = (a[p], a[q]);
                for k in 0..4 {
                    a[p][k] = c * rp[k] - s * rq[k];
                    a[q][k] = s * rp[k] + c * rq[k];
                }
                for row in v.iter_mut() {
                    let (vp, vq) = (row[p], row[q]);
                    row[p] = c * vp - s * vq;
                    row[q] = s * vp + c * vq;
                }
            }
        }
    }
    let best = (0..4)
        .max_by(|&x, &y| a[x][x].total_cmp(&a[y][y]))
        .unwrap_or(0);
    [v[0][best], v[1][best], v[2][best], v[3][best]]
}

/// A reference for [`inverse`] in which the poses that are not `known` come from the frames
/// around them. `known` is `(frames, joints)`, `true` = that joint's pose in that frame is
/// trusted. Inside each run of unknown frames a joint's rotation is slerped between the known
/// frames just before and after it (its per-frame offset lerped); a run that touches the first
/// or last frame holds the nearest known pose; a joint never known keeps what `poses` hold.
/// The root translation follows the root joint.
pub fn interpolate_reference(poses: &[Pose], known: &Mask) -> Result<Vec<Pose>> {
    let joints = poses.first().map_or(0, |p| p.rotations.len());
    if known.frames != poses.len()
        || known.points != joints
        || known.data.len() != known.frames * joints
    {
        return Err(Error::Shape(format!(
            "known-pose mask is {} x {}, poses are {} frames x {joints} joints",
            known.frames,
            known.points,
            poses.len()
        )));
    }
    if let Some(f) = poses
        .iter()
        .position(|p| p.rotations.len() != joints || p.offsets.len() != joints)
    {
        return Err(Error::Shape(format!(
            "pose of frame {f} does not have {joints} joints like frame 0"
        )));
    }
    let mut out = poses.to_vec();
    for j in 0..joints {
        for (first, last) in known.gaps(j) {
            let before = first.checked_sub(1);
            let after = (last + 1 < poses.len()).then_some(last + 1);
            for (f, pose) in out.iter_mut().enumerate().take(last + 1).skip(first) {
                let (a, b, t) = match (before, after) {
                    (Some(a), Some(b)) => (a, b, (f - a) as f64 / (b - a) as f64),
                    (Some(a), None) => (a, a, 0.0),
                    (None, Some(b)) => (b, b, 0.0),
                    (None, None) => continue,
                };
                blend_joint(pose, &poses[a], &poses[b], j, t);
            }
        }
    }
    Ok(out)
}

/// Joint `j` of `pose` between `pa` (t = 0) and `pb` (t = 1): the one formula of
/// [`interpolate_reference`] and [`GapReference`], so that both give the same bits.
fn blend_joint(pose: &mut Pose, pa: &Pose, pb: &Pose, j: usize, t: f64) {
    pose.rotations[j] = pa.rotations[j].slerp(pb.rotations[j], t).normalize();
    pose.offsets[j] = pa.offsets[j].lerp(pb.offsets[j], t);
    if j == 0 {
        pose.root_translation = pa.root_translation.lerp(pb.root_translation, t);
    }
}

/// Poses read one frame at a time. A clip's `Vec<Pose>` costs about 1.8 KB a frame for 31
/// joints, more than every other per-frame array of a repair together, so callers that hold
/// the motion in another form (the C ABI's float arrays) hand poses out on demand instead.
pub trait PoseSource {
    fn frames(&self) -> usize;
    /// Frame `f`'s pose, written into `out` (its buffers reused).
    fn pose_into(&self, f: usize, out: &mut Pose) -> Result<()>;
}

impl PoseSource for [Pose] {
    fn frames(&self) -> usize {
        self.len()
    }

    fn pose_into(&self, f: usize, out: &mut Pose) -> Result<()> {
        let p = self
            .get(f)
            .ok_or_else(|| Error::Shape(format!("frame {f} of a {}-frame motion", self.len())))?;
        out.root_translation = p.root_translation;
        out.rotations.clone_from(&p.rotations);
        out.offsets.clone_from(&p.offsets);
        Ok(())
    }
}

/// A few recently read poses, so that the frames around a gap are not read again for every
/// frame inside it.
pub struct PoseCache {
    slots: Vec<(usize, Pose)>,
    next: usize,
}

impl PoseCache {
    const SLOTS: usize = 8;

    pub fn new() -> PoseCache {
        PoseCache {
            slots: Vec::with_capacity(Self::SLOTS),
            next: 0,
        }
    }

    /// The slots holding frames `a` and `b`, read from `poses` where they are not there.
    fn pair<P: PoseSource + ?Sized>(
        &mut self,
        poses: &P,
        a: usize,
        b: usize,
    ) -> Result<(usize, usize)> {
        let sa = self.slot(poses, a, None)?;
        let sb = self.slot(poses, b, Some(sa))?;
        Ok((sa, sb))
    }

    /// The slot holding frame `f`, read from `poses` if it is not there; slot `keep` is not
    /// the one evicted.
    fn slot<P: PoseSource + ?Sized>(
        &mut self,
        poses: &P,
        f: usize,
        keep: Option<usize>,
    ) -> Result<usize> {
        if let Some(i) = self.slots.iter().position(|(g, _)| *g == f) {
            return Ok(i);
        }
        if self.slots.len() < Self::SLOTS {
            let mut pose = Pose {
                root_translation: DVec3::ZERO,
                rotations: Vec::new(),
                offsets: Vec::new(),
            };
            poses.pose_into(f, &mut pose)?;
            self.slots.push((f, pose));
            return Ok(self.slots.len() - 1);
        }
        if keep == Some(self.next) {
            self.next = (self.next + 1) % Self::SLOTS;
        }
        let i = self.next;
        self.next = (self.next + 1) % Self::SLOTS;
        // Marked empty first, so that a failed read leaves no stale frame behind.
        self.slots[i].0 = usize::MAX;
        poses.pose_into(f, &mut self.slots[i].1)?;
        self.slots[i].0 = f;
        Ok(i)
    }
}

impl Default for PoseCache {
    fn default() -> Self {
        PoseCache::new()
    }
}

/// [`interpolate_reference`] one frame at a time: the gaps of a `known` mask, kept per joint,
/// and the reference pose of any frame computed from the poses around its gaps when asked.
/// Same arithmetic, same bits; memory is the gap list, not a copy of the clip.
pub struct GapReference {
    frames: usize,
    /// Per joint, its runs of unknown frames `(first, last)`, in order.
    gaps: Vec<Vec<(usize, usize)>>,
}

impl GapReference {
    /// `known` is `(frames, joints)` as for [`interpolate_reference`].
    pub fn new(known: &Mask) -> Result<GapReference> {
        if known.data.len() != known.frames * known.points {
            return Err(Error::Shape(format!(
                "known-pose mask has {} entries for {} x {}",
                known.data.len(),
                known.frames,
                known.points
            )));
        }
        Ok(GapReference {
            frames: known.frames,
            gaps: (0..known.points).map(|j| known.gaps(j)).collect(),
        })
    }

    /// Frame `f` of [`interpolate_reference`]`(poses, known)`, into `out`.
    pub fn reference_into<P: PoseSource + ?Sized>(
        &self,
        poses: &P,
        f: usize,
        cache: &mut PoseCache,
        out: &mut Pose,
    ) -> Result<()> {
        if poses.frames() != self.frames {
            return Err(Error::Shape(format!(
                "known-pose mask is {} frames, poses are {}",
                self.frames,
                poses.frames()
            )));
        }
        poses.pose_into(f, out)?;
        if out.rotations.len() != self.gaps.len() || out.offsets.len() != self.gaps.len() {
            return Err(Error::Shape(format!(
                "pose of frame {f} does not have the mask's {} joints",
                self.gaps.len()
            )));
        }
        for (j, gaps) in self.gaps.iter().enumerate() {
            let i = gaps.partition_point(|g| g.1 < f);
            let Some(&(first, last)) = gaps.get(i).filter(|g| g.0 <= f) else {
                continue;
            };
            let before = first.checked_sub(1);
            let after = (last + 1 < self.frames).then_some(last + 1);
            let (a, b, t) = match (before, after) {
                (Some(a), Some(b)) => (a, b, (f - a) as f64 / (b - a) as f64),
                (Some(a), None) => (a, a, 0.0),
                (None, Some(b)) => (b, b, 0.0),
                (None, None) => continue,
            };
            let (sa, sb) = cache.pair(poses, a, b)?;
            let (pa, pb) = (&cache.slots[sa].1, &cache.slots[sb].1);
            if pa.rotations.len() != out.rotations.len()
                || pb.rotations.len() != out.rotations.len()
                || pa.offsets.len() != out.offsets.len()
                || pb.offsets.len() != out.offsets.len()
            {
                return Err(Error::Shape(format!(
                    "poses of frames {a} and {b} do not have frame {f}'s joints"
                )));
            }
            blend_joint(out, pa, pb, j, t);
        }
        Ok(())
    }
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

/// Which joints' poses survive a set of missing points: `(frames, joints)`, `true` where every
/// point that pins the joint's rotation (see [`inverse`]) is observed — and, for the root, the
/// root point too (it gives the translation). A joint that no point pins follows its children.
/// `observed` is `(frames, points)`, `true` = observed.
pub fn known_joints(skel: &Skeleton, observed: &Mask) -> Result<Mask> {
    let rig = Rig::new(skel)?;
    let (n, np) = (skel.joints.len(), rig.points.len());
    if observed.points != np || observed.data.len() != observed.frames * np {
        return Err(Error::Shape(format!(
            "mask has {} points per frame, skeleton {:?} has {np}",
            observed.points, skel.name
        )));
    }
    // Which points pin each joint does not depend on the pose, only on the structure.
    let rest = Pose::rest(skel);
    let (mut pins, mut stack) = (Vec::new(), Vec::new());
    let mut pinned_by: Vec<Vec<usize>> = vec![Vec::new(); n];
    for j in (0..n).rev() {
        let mut set: Vec<usize> = Vec::new();
        if rig.rotation_channels[j] > 0 {
            rig.pinning(&rest, j, &mut pins, &mut stack);
            set = pins.iter().map(|&(_, p)| p).collect();
        }
        if set.is_empty() {
            set = rig.children[j]
                .iter()
                .flat_map(|&c| pinned_by[c].iter().copied())
                .collect();
        }
        if j == 0 {
            set.extend(rig.origin_point[0]);
        }
        set.sort_unstable();
        set.dedup();
        pinned_by[j] = set;
    }
    let mut out = Mask::all_observed(observed.frames, n);
    for f in 0..observed.frames {
        for (j, set) in pinned_by.iter().enumerate() {
            if set.iter().any(|&p| !observed.observed(f, p)) {
                out.set(f, j, false);
            }
        }
    }
    Ok(out)
}

/// The rotation step of one repair (DESIGN.md, "Data flow of one repair"): poses that meet the
/// `filled` positions, with the twist inside each gap taken from the `original` poses around
/// it. `observed` is `(frames, points)`. A joint whose pose survives (see [`known_joints`]) in a
/// frame where all its ancestors' poses survive too keeps its original pose exactly; everything
/// else is solved, within each joint's channels (as [`inverse_within_dofs`]), so the result
/// writes back to the file's channels as it is.
pub fn repair_poses(
    skel: &Skeleton,
    filled: &Positions,
    original: &[Pose],
    observed: &Mask,
) -> Result<Vec<Pose>> {
    observed.check_shape(filled)?;
    let known = known_joints(skel, observed)?;
    let reference = interpolate_reference(original, &known)?;
    repair_poses_at(skel, &|f| f, filled, original, &reference, &known)
}

/// [`repair_poses`] for some frames of a clip, each row of the arguments one of them: row `r`
/// is frame `frame_of(r)` (errors name that frame). `reference` is [`interpolate_reference`]'s
/// pose of the frame and `known` [`known_joints`]' row of it (`(rows, joints)`). Frames are
/// solved independently, so a caller can solve only the frames with something to repair, a
/// chunk at a time, and get the bits the whole clip would.
pub fn repair_poses_at(
    skel: &Skeleton,
    frame_of: &dyn Fn(usize) -> usize,
    filled: &Positions,
    original: &[Pose],
    reference: &[Pose],
    known: &Mask,
) -> Result<Vec<Pose>> {
    let n = skel.joints.len();
    if original.len() != filled.frames
        || known.frames != filled.frames
        || known.points != n
        || known.data.len() != known.frames * n
    {
        return Err(Error::Shape(format!(
            "{} original poses and a {} x {} known-pose mask for {} frames of targets and \
             {n} joints",
            original.len(),
            known.frames,
            known.points,
            filled.frames
        )));
    }
    let mut solved = inverse_labelled(skel, filled, reference, frame_of)?;
    let mut untouched = vec![vec![false; n]; solved.len()];
    for (f, keep) in untouched.iter_mut().enumerate() {
        for (j, joint) in skel.joints.iter().enumerate() {
            let parent_ok = joint.parent.is_none_or(|p| keep[p]);
            keep[j] = parent_ok && known.observed(f, j);
        }
    }
    let restore = |pose: &mut Pose, keep: &[bool], original: &Pose| {
        for (j, _) in keep.iter().enumerate().filter(|(_, k)| **k) {
            pose.rotations[j] = original.rotations[j];
            pose.offsets[j] = original.offsets[j];
            if j == 0 {
                pose.root_translation = original.root_translation;
            }
        }
    };
    for (r, ((pose, keep), orig)) in solved.iter_mut().zip(&untouched).zip(original).enumerate() {
        orig.check(skel)
            .map_err(|e| Error::Shape(format!("frame {}: {e}", frame_of(r))))?;
        restore(pose, keep, orig);
    }
    // Joints with fewer than three rotation axes: fit the repaired joints within their
    // channels, the untouched ones held (see `inverse_within_dofs`).
    let rig = Rig::new(skel)?;
    let fit = ChannelFit::new(&rig);
    if !fit.exact {
        let inv_m = 1.0 / skel.metres_per_unit;
        let mut target = Vec::with_capacity(rig.points.len());
        for (f, pose) in solved.iter_mut().enumerate() {
            let keep = &untouched[f];
            if keep.iter().all(|k| *k) {
                continue;
            }
            let near = pose_to_frame(skel, &original[f])?;
            let start = pose_to_frame_near(skel, pose, Some(&near))?;
            target.clear();
            target.extend(
                filled
                    .frame(f)
                    .chunks_exact(3)
                    .map(|c| DVec3::new(c[0], c[1], c[2]) * inv_m),
            );
            let active: Vec<bool> = keep.iter().map(|k| !k).collect();
            let values = fit.refine(start, &target, Some(&active))?;
            *pose = pose_from_frame(skel, &values)?;
            restore(pose, keep, &original[f]);
        }
    }
    Ok(solved)
}

/// Like [`inverse`], but every joint keeps to its own channels, so that the poses write back
/// to the file's channels exactly (an AMC `ltibia` turns about its `rx` only).
///
/// [`inverse`] turns each joint freely and leaves the twist about a bone to the reference; a
/// joint with one or two rotation channels then often cannot take the rotation it is given,
/// and the nearest one it can take moves the points below it (centimetres for a CMU knee
/// whose thigh twist came from other frames). Here that solution, written as channel values,
/// starts a damped Gauss–Newton fit (Levenberg–Marquardt) of all rotation channels and the
/// root's translation channels to the targets, which settles the twist of the three-axis
/// joints so that the hinges below them can reach their points. Skeletons whose rotating
/// joints all have three distinct axes (every BVH here) need no fit and get [`inverse`]'s
/// answer. Per-frame offsets (non-root translation channels) stay the reference's.
pub fn inverse_within_dofs(
    skel: &Skeleton,
    targets: &Positions,
    reference: &[Pose],
) -> Result<Vec<Pose>> {
    let free = inverse(skel, targets, reference)?;
    let rig = Rig::new(skel)?;
    let fit = ChannelFit::new(&rig);
    if fit.exact {
        return Ok(free);
    }
    let inv_m = 1.0 / skel.metres_per_unit;
    let mut out = Vec::with_capacity(free.len());
    let mut target = Vec::with_capacity(rig.points.len());
    for (f, (solved, refpose)) in free.iter().zip(reference).enumerate() {
        let near = pose_to_frame(skel, refpose)?;
        let start = pose_to_frame_near(skel, solved, Some(&near))?;
        target.clear();
        target.extend(
            targets
                .frame(f)
                .chunks_exact(3)
                .map(|c| DVec3::new(c[0], c[1], c[2]) * inv_m),
        );
        let values = fit.refine(start, &target, None)?;
        out.push(pose_from_frame(skel, &values)?);
    }
    Ok(out)
}

/// Least-squares fit of one frame's channel values to target points.
struct ChannelFit<'a> {
    rig: &'a Rig<'a>,
    /// Per joint, the frame indices of its fitted channels: its rotation channels (and the
    /// root's translations).
    params: Vec<Vec<usize>>,
    /// Per joint, its rotation channels outermost first, as (frame index, axis).
    factors: Vec<Vec<(usize, Axis)>>,
    /// Per joint, the points its rotation moves (its end and everything below it).
    moved: Vec<Vec<usize>>,
    /// Every rotating joint has three distinct axes: channels express any rotation.
    exact: bool,
}

impl<'a> ChannelFit<'a> {
    fn new(rig: &'a Rig<'a>) -> ChannelFit<'a> {
        let skel = rig.skel;
        let n = skel.joints.len();
        let outer_first = skel.rotation_listed_outer_first();
        let mut params = Vec::with_capacity(n);
        let mut factors = Vec::with_capacity(n);
        let mut at = 0;
        let mut exact = true;
        for (i, joint) in skel.joints.iter().enumerate() {
            let mut mine = Vec::new();
            let mut fitted = Vec::new();
            for (k, c) in joint.channels.iter().enumerate() {
                match c {
                    Channel::Rotation(a) => {
                        mine.push((at + k, *a));
                        fitted.push(at + k);
                    }
                    Channel::Translation(_) if i == 0 => fitted.push(at + k),
                    Channel::Translation(_) => {}
                }
            }
            params.push(fitted);
            if !outer_first {
                mine.reverse();
            }
            exact &= match mine.as_slice() {
                [] => true,
                [(_, a), (_, b), (_, c)] => a != b && b != c && a != c,
                _ => false,
            };
            factors.push(mine);
            at += joint.channels.len();
        }
        // Joint `d` is below `j` when `j` is on its parent chain (parents come first).
        let mut below = vec![vec![false; n]; n];
        for (d, joint) in skel.joints.iter().enumerate() {
            let mut p = joint.parent;
            while let Some(j) = p {
                below[j][d] = true;
                p = skel.joints[j].parent;
            }
        }
        let moved = (0..n)
            .map(|j| {
                rig.points
                    .iter()
                    .enumerate()
                    .filter(|(_, &(pj, kind))| below[j][pj] || (pj == j && kind == PointKind::End))
                    .map(|(k, _)| k)
                    .collect()
            })
            .collect();
        ChannelFit {
            rig,
            params,
            factors,
            moved,
            exact,
        }
    }

    /// Points (file units) of one frame's channel values; joint origins and world rotations
    /// are left in `origins`/`worlds`.
    fn points(
        &self,
        values: &[f64],
        origins: &mut Vec<DVec3>,
        worlds: &mut Vec<DQuat>,
        out: &mut Vec<DVec3>,
    ) -> Result<()> {
        let pose = pose_from_frame(self.rig.skel, values)?;
        self.rig.world(&pose, origins, worlds);
        out.clear();
        for &(j, kind) in &self.rig.points {
            out.push(match kind {
                PointKind::Origin => origins[j],
                PointKind::End => {
                    origins[j] + worlds[j] * self.rig.skel.joints[j].end.unwrap_or(DVec3::ZERO)
                }
            });
        }
        Ok(())
    }

    /// Fits the channels of the joints that are `active` (all when `None`), starting from
    /// `values`.
    fn refine(
        &self,
        mut values: Vec<f64>,
        target: &[DVec3],
        active: Option<&[bool]>,
    ) -> Result<Vec<f64>> {
        let skel = self.rig.skel;
        let scale = angle_scale(skel);
        let params: Vec<usize> = self
            .params
            .iter()
            .enumerate()
            .filter(|(j, _)| active.is_none_or(|a| a.get(*j).copied().unwrap_or(true)))
            .flat_map(|(_, p)| p.iter().copied())
            .collect();
        let m = params.len();
        if m == 0 {
            return Ok(values);
        }
        let rows = 3 * target.len();
        let (mut origins, mut worlds, mut pts) = (Vec::new(), Vec::new(), Vec::new());
        let cost_of = |pts: &[DVec3]| -> f64 {
            pts.iter()
                .zip(target)
                .map(|(p, t)| p.distance_squared(*t))
                .sum()
        };
        self.points(&values, &mut origins, &mut worlds, &mut pts)?;
        let mut cost = cost_of(&pts);
        // Column of each fitted channel in the Jacobian.
        let mut column = vec![usize::MAX; values.len()];
        for (c, &i) in params.iter().enumerate() {
            column[i] = c;
        }
        let mut jac = vec![0.0; rows * m];
        let mut axis_world = vec![DVec3::ZERO; values.len()];
        let mut mu = 1e-6;
        let floor = self.rig.tiny * self.rig.tiny * target.len() as f64;
        for _iteration in 0..100 {
            if cost <= floor {
                break;
            }
            // World axis of every rotation factor, outermost first.
            for (j, joint) in skel.joints.iter().enumerate() {
                let parent = joint.parent.map_or(DQuat::IDENTITY, |p| worlds[p]);
                let mut acc = parent * joint.axis;
                for &(i, a) in &self.factors[j] {
                    axis_world[i] = acc * a.unit();
                    acc *= DQuat::from_axis_angle(a.unit(), values[i] * scale);
                }
            }
            jac.iter_mut().for_each(|v| *v = 0.0);
            for (j, fs) in self.factors.iter().enumerate() {
                for &(i, _) in fs {
                    let c = column[i];
                    if c == usize::MAX {
                        continue;
                    }
                    for &p in &self.moved[j] {
                        let d = axis_world[i].cross(pts[p] - origins[j]) * scale;
                        jac[(3 * p) * m + c] = d.x;
                        jac[(3 * p + 1) * m + c] = d.y;
                        jac[(3 * p + 2) * m + c] = d.z;
                    }
                }
            }
            let root_channels = &skel.joints[0].channels;
            for (k, ch) in root_channels.iter().enumerate() {
                if let Channel::Translation(a) = ch {
                    let c = column[k];
                    if c == usize::MAX {
                        continue;
                    }
                    let row = match a {
                        Axis::X => 0,
                        Axis::Y => 1,
                        Axis::Z => 2,
                    };
                    for p in 0..target.len() {
                        jac[(3 * p + row) * m + c] = 1.0;
                    }
                }
            }
            // Normal equations.
            let mut a = vec![0.0; m * m];
            let mut g = vec![0.0; m];
            for p in 0..target.len() {
                let r = pts[p] - target[p];
                for (axis, rv) in [r.x, r.y, r.z].into_iter().enumerate() {
                    let row = &jac[(3 * p + axis) * m..(3 * p + axis + 1) * m];
                    for (c1, &v1) in row.iter().enumerate() {
                        if v1 == 0.0 {
                            continue;
                        }
                        g[c1] += v1 * rv;
                        for (c2, &v2) in row.iter().enumerate().skip(c1) {
                            a[c1 * m + c2] += v1 * v2;
                        }
                    }
                }
            }
            let biggest = (0..m).map(|c| a[c * m + c]).fold(0.0, f64::max);
            if biggest == 0.0 {
                break;
            }
            let mut accepted = false;
            for _try in 0..30 {
                let mut damped = a.clone();
                for c in 0..m {
                    damped[c * m + c] += mu * (a[c * m + c] + 1e-9 * biggest);
                }
                let Some(step) = solve_symmetric(&mut damped, &g, m) else {
                    mu *= 10.0;
                    continue;
                };
                let mut trial = values.clone();
                for (c, &i) in params.iter().enumerate() {
                    trial[i] -= step[c];
                }
                self.points(&trial, &mut origins, &mut worlds, &mut pts)?;
                let trial_cost = cost_of(&pts);
                if trial_cost < cost {
                    let gain = cost - trial_cost;
                    values = trial;
                    accepted = true;
                    mu = (mu / 3.0).max(1e-12);
                    let done = gain <= 1e-12 * cost;
                    cost = trial_cost;
                    if done {
                        return Ok(values);
                    }
                    break;
                }
                mu *= 4.0;
            }
            if !accepted {
                break;
            }
        }
        // The last trial may have been rejected: leave the joints of the accepted values.
        Ok(values)
    }
}

/// Solves `A x = b` for a symmetric positive definite `A` (upper triangle given; `n × n`,
/// overwritten) by Cholesky; `None` when `A` is not positive definite.
fn solve_symmetric(a: &mut [f64], b: &[f64], n: usize) -> Option<Vec<f64>> {
    // The normal equations are accumulated in the upper triangle; the factor reads the lower.
    for i in 0..n {
        for j in 0..i {
            a[i * n + j] = a[j * n + i];
        }
    }
    cholesky(a, n, 0.0)?;
    let mut x = b.to_vec();
    cholesky_solve(a, &mut x, n);
    Some(x)
}

// ---------------------------------------------------------------------------------------------
// Poses back to channel values

/// A pose as one frame of channel values (the skeleton's layout and units).
///
/// Exact for joints with three distinct rotation axes (up to the usual Euler ambiguity).
/// A joint with fewer rotation channels gets the closest rotation it can express (the one
/// nearest on the unit quaternion sphere): one axis → the twist about that axis; two axes →
/// solved exactly (the top singular pair of a 2×2 matrix); other layouts (four or more, or
/// repeated axes) → coordinate ascent. Translation channels take the root translation (root)
/// or the per-frame offset (other joints).
pub fn pose_to_frame(skel: &Skeleton, pose: &Pose) -> Result<Vec<f64>> {
    pose_to_frame_near(skel, pose, None)
}

/// Like [`pose_to_frame`], but choosing among the equivalent angle sets (the other Euler
/// solution, multiples of a full turn) the one nearest `near` (usually the previous frame), so
/// that a sequence of frames has no 360° jumps.
pub fn pose_to_frame_near(skel: &Skeleton, pose: &Pose, near: Option<&[f64]>) -> Result<Vec<f64>> {
    pose.check(skel)?;
    let count = skel.channel_count();
    if let Some(n) = near {
        if n.len() != count {
            return Err(Error::Shape(format!(
                "{} previous channel values for skeleton {:?}, which has {count} channels",
                n.len(),
                skel.name
            )));
        }
    }
    let scale = angle_scale(skel);
    let outer_first = skel.rotation_listed_outer_first();
    let mut out = vec![0.0; count];
    let mut at = 0;
    for (i, joint) in skel.joints.iter().enumerate() {
        let slots: Vec<(usize, Axis)> = joint
            .channels
            .iter()
            .enumerate()
            .filter_map(|(k, c)| match c {
                Channel::Rotation(a) => Some((at + k, *a)),
                Channel::Translation(_) => None,
            })
            .collect();
        for (k, c) in joint.channels.iter().enumerate() {
            if let Channel::Translation(a) = c {
                out[at + k] = if i == 0 {
                    component(pose.offsets[0] + pose.root_translation, *a)
                } else {
                    component(pose.offsets[i], *a)
                };
            }
        }
        if !slots.is_empty() {
            let r = (joint.axis.inverse() * pose.rotations[i] * joint.axis).normalize();
            // Work outer-first; ASF lists its rotation channels innermost first.
            let mut ordered = slots.clone();
            if !outer_first {
                ordered.reverse();
            }
            let axes: Vec<Axis> = ordered.iter().map(|s| s.1).collect();
            let previous: Option<Vec<f64>> =
                near.map(|n| ordered.iter().map(|s| n[s.0] * scale).collect());
            let angles = euler_angles(r, &axes, previous.as_deref());
            for (s, a) in ordered.iter().zip(angles) {
                out[s.0] = a / scale;
            }
        }
        at += joint.channels.len();
    }
    Ok(out)
}

/// Poses as a clip, each frame's angles kept near the previous frame's.
pub fn clip_from_poses(skel: &Skeleton, poses: &[Pose], fps: f64) -> Result<Clip> {
    let mut clip = Clip::new(skel.channel_count(), fps);
    let mut previous: Option<Vec<f64>> = None;
    for (f, pose) in poses.iter().enumerate() {
        let values = pose_to_frame_near(skel, pose, previous.as_deref())
            .map_err(|e| Error::Shape(format!("frame {f}: {e}")))?;
        clip.push_frame(&values);
        previous = Some(values);
    }
    Ok(clip)
}

/// Angles (radians) about `axes`, first listed outermost, whose product is nearest `q`.
fn euler_angles(q: DQuat, axes: &[Axis], near: Option<&[f64]>) -> Vec<f64> {
    let mut angles = match axes {
        [a] => vec![twist_angle(q, a.unit())],
        [a, b] => two_axis_angles(q, a.unit(), b.unit()).to_vec(),
        [a, b, c] if a != b && b != c && a != c => {
            let first = decompose_outer_first(q, [*a, *b, *c]);
            let pi = std::f64::consts::PI;
            // The other Tait–Bryan solution of the same rotation.
            let second = [first[0] + pi, pi - first[1], first[2] + pi];
            match near {
                Some(n) => {
                    let u = unwrap_near(&first, n);
                    let v = unwrap_near(&second, n);
                    return if distance(&v, n) < distance(&u, n) {
                        v
                    } else {
                        u
                    };
                }
                None => first.to_vec(),
            }
        }
        _ => coordinate_ascent(q, axes),
    };
    if let Some(n) = near {
        angles = unwrap_near(&angles, n);
    }
    angles
}

fn unwrap_near(angles: &[f64], near: &[f64]) -> Vec<f64> {
    let tau = std::f64::consts::TAU;
    angles
        .iter()
        .zip(near)
        .map(|(a, n)| a + ((n - a) / tau).round() * tau)
        .collect()
}

fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// The angle of the rotation about `axis` nearest `q` (the twist of a swing–twist split).
fn twist_angle(q: DQuat, axis: DVec3) -> f64 {
    let along = DVec3::new(q.x, q.y, q.z).dot(axis);
    let a = 2.0 * along.atan2(q.w);
    wrap(a)
}

fn wrap(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    a - (a / tau).round() * tau
}

/// Angles `(α, β)` with `R_a(α)·R_b(β)` nearest `q`. Writing `R_a(α) = c₁ + s₁a` (half-angle
/// cosine and sine) and likewise for `b`, `⟨q, R_a R_b⟩ = (c₁, s₁) M (c₂, s₂)ᵀ`; its maximum
/// over unit half-angle vectors is the top singular pair of the 2×2 `M`.
fn two_axis_angles(q: DQuat, a: DVec3, b: DVec3) -> [f64; 2] {
    let qa = DQuat::from_xyzw(a.x, a.y, a.z, 0.0);
    let qb = DQuat::from_xyzw(b.x, b.y, b.z, 0.0);
    let m = [[q.w, q.dot(qb)], [q.dot(qa), q.dot(qa * qb)]];
    // Top eigenvector of MᵀM gives (c₂, s₂); M times it, normalised, gives (c₁, s₁).
    let p = m[0][0] * m[0][0] + m[1][0] * m[1][0];
    let s = m[0][1] * m[0][1] + m[1][1] * m[1][1];
    let r = m[0][0] * m[0][1] + m[1][0] * m[1][1];
    let phi = 0.5 * (2.0 * r).atan2(p - s);
    let (c2, s2) = (phi.cos(), phi.sin());
    let (u0, u1) = (m[0][0] * c2 + m[0][1] * s2, m[1][0] * c2 + m[1][1] * s2);
    let (c1, s1) = if u0 == 0.0 && u1 == 0.0 {
        (1.0, 0.0)
    } else {
        (u0, u1)
    };
    [wrap(2.0 * s1.atan2(c1)), wrap(2.0 * s2.atan2(c2))]
}

/// Nearest product of rotations about `axes` by optimising one angle at a time (each step is
/// exact, so the match never gets worse).
fn coordinate_ascent(q: DQuat, axes: &[Axis]) -> Vec<f64> {
    let mut angles = vec![0.0; axes.len()];
    let factor = |a: Axis, v: f64| DQuat::from_axis_angle(a.unit(), v);
    for _ in 0..200 {
        let mut moved: f64 = 0.0;
        for k in 0..axes.len() {
            let prefix = axes[..k]
                .iter()
                .zip(&angles[..k])
                .fold(DQuat::IDENTITY, |acc, (a, v)| acc * factor(*a, *v));
            let suffix = axes[k + 1..]
                .iter()
                .zip(&angles[k + 1..])
                .fold(DQuat::IDENTITY, |acc, (a, v)| acc * factor(*a, *v));
            let rest = prefix.inverse() * q * suffix.inverse();
            let v = twist_angle(rest, axes[k].unit());
            moved = moved.max((v - angles[k]).abs());
            angles[k] = v;
        }
        if moved < 1e-13 {
            break;
        }
    }
    angles
}

#[cfg(test)]
mod tests {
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
        use Axis::*;
        let pi = std::f64::consts::PI;
        for axes in [
            [X, Y, Z],
            [X, Z, Y],
            [Y, X, Z],
            [Y, Z, X],
            [Z, X, Y],
            [Z, Y, X],
        ] {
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
