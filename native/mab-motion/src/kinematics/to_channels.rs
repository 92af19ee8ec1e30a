//! Poses back to channel values: [`pose_to_frame`], [`pose_to_frame_near`], [`clip_from_poses`].

use super::*;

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
pub(super) fn twist_angle(q: DQuat, axis: DVec3) -> f64 {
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
pub(super) fn two_axis_angles(q: DQuat, a: DVec3, b: DVec3) -> [f64; 2] {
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
pub(super) fn coordinate_ascent(q: DQuat, axes: &[Axis]) -> Vec<f64> {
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
