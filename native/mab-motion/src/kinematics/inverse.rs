//! Inverse kinematics with free rotations: [`inverse`] (Horn's best-fit turn per joint).

use super::*;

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
pub(super) fn inverse_labelled(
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
pub(super) fn best_turn(pairs: &[(DVec3, DVec3, f64)]) -> DQuat {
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
