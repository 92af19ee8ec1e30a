//! Inverse kinematics kept to each joint's own channels ([`inverse_within_dofs`]): a damped
//! Gauss–Newton fit of the channel values to the targets.

use super::*;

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
pub(super) struct ChannelFit<'a> {
    rig: &'a Rig<'a>,
    /// Per joint, the frame indices of its fitted channels: its rotation channels (and the
    /// root's translations).
    params: Vec<Vec<usize>>,
    /// Per joint, its rotation channels outermost first, as (frame index, axis).
    factors: Vec<Vec<(usize, Axis)>>,
    /// Per joint, the points its rotation moves (its end and everything below it).
    moved: Vec<Vec<usize>>,
    /// Every rotating joint has three distinct axes: channels express any rotation.
    pub(super) exact: bool,
}

impl<'a> ChannelFit<'a> {
    pub(super) fn new(rig: &'a Rig<'a>) -> ChannelFit<'a> {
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
    pub(super) fn refine(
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
