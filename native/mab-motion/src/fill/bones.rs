//! Bone-length projection: moves filled points, never observed ones, until every bone that
//! touches a filled point has its length.
//!
//! Positions that come from a skeleton (CMU ASF/AMC through forward kinematics, or optical
//! markers on a rigid rig) keep each bone's length in every frame, but no fill of the
//! trajectories knows that: an interpolated elbow between an observed shoulder and wrist
//! cuts the corner, a PCA reconstruction is a linear guess of a rotation. Given the lengths
//! (measured on the take's own observed frames, [`crate::metrics::median_bone_lengths`]),
//! each frame is projected onto them by sweeps of constraint projection (the
//! position-based dynamics of Müller et al. 2007, with the observed points as fixed
//! anchors): for a bone `j → parent` of length `L` whose current length is `ℓ`, the missing
//! end moves along the bone by `ℓ − L`, or each end by half of it when both are missing.
//! On a tree this converges in a few sweeps; each sweep goes from the root outwards so that
//! a corrected point carries its correction down its chain.
//!
//! The projection is the closest point (in the sweeps' sense) on the skeleton's length
//! constraints to the fill it starts from, so it keeps what the fill knew about direction
//! and removes only the stretch.

use crate::{Error, Mask, Positions, Result};

/// Below this length (metres) a bone has no direction to move along.
const DEGENERATE: f64 = 1e-9;

/// Sweeps [`keep_observed_lengths`] makes: on CMU's skeleton under protocols A and B the
/// bone-length error left after 20 is under 0.1 mm wherever the bone was seen whole.
pub const SWEEPS: usize = 20;

/// Projects the missing points of `positions` onto each bone's length as the take's observed
/// frames measure it (the median over frames where both ends are observed,
/// [`crate::metrics::median_bone_lengths`]); a bone never observed whole is left free.
pub fn keep_observed_lengths(
    positions: &mut Positions,
    mask: &Mask,
    parents: &[Option<usize>],
) -> Result<()> {
    let lengths = crate::metrics::median_bone_lengths(positions, mask, parents)?;
    project(positions, mask, parents, &lengths, SWEEPS)
}

/// Projects the missing points of every frame of `positions` onto the bone lengths
/// `lengths[j]` (the bone from `parents[j]` to `j`; NaN or a parentless point: no
/// constraint), with `sweeps` passes over the bones. Observed points are not moved.
pub fn project(
    positions: &mut Positions,
    mask: &Mask,
    parents: &[Option<usize>],
    lengths: &[f64],
    sweeps: usize,
) -> Result<()> {
    mask.check_shape(positions)?;
    let points = positions.points;
    if parents.len() != points || lengths.len() != points {
        return Err(Error::Shape(format!(
            "{} parents and {} bone lengths for {points} points",
            parents.len(),
            lengths.len()
        )));
    }
    let order = root_outwards(parents)?;
    for f in 0..positions.frames {
        let bones: Vec<(usize, usize, f64, f64)> = order
            .iter()
            .filter_map(|&j| {
                let p = parents[j]?;
                let l = lengths[j];
                let (mj, mp) = (!mask.observed(f, j), !mask.observed(f, p));
                (l.is_finite() && (mj || mp)).then(|| {
                    let s = if mj && mp { 0.5 } else { 1.0 };
                    (j, p, l, s)
                })
            })
            .collect();
        if bones.is_empty() {
            continue;
        }
        for _ in 0..sweeps {
            for &(j, p, l, share) in &bones {
                let (a, b) = (positions.get(f, j), positions.get(f, p));
                let d = a - b;
                let len = d.length();
                // A NaN length (an open gap's end) is not above the floor either.
                if len.is_nan() || len <= DEGENERATE {
                    continue;
                }
                let step = d * ((len - l) / len * share);
                if !mask.observed(f, j) {
                    positions.set(f, j, a - step);
                }
                if !mask.observed(f, p) {
                    positions.set(f, p, b + step);
                }
            }
        }
    }
    Ok(())
}

/// The points with a parent, each after its parent (breadth-first from the roots).
fn root_outwards(parents: &[Option<usize>]) -> Result<Vec<usize>> {
    let n = parents.len();
    let mut children = vec![Vec::new(); n];
    let mut frontier = Vec::new();
    for (j, p) in parents.iter().enumerate() {
        match *p {
            Some(p) if p < n && p != j => children[p].push(j),
            Some(p) => {
                return Err(Error::Invalid(format!(
                    "point {j} has parent {p}, which is not another of the {n} points"
                )))
            }
            None => frontier.push(j),
        }
    }
    let mut order = Vec::with_capacity(n);
    while let Some(j) = frontier.pop() {
        for &c in &children[j] {
            order.push(c);
            frontier.push(c);
        }
    }
    if order.len() + parents.iter().filter(|p| p.is_none()).count() != n {
        return Err(Error::Invalid(
            "the parents do not form a tree (a cycle)".to_string(),
        ));
    }
    Ok(order)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    /// A chain 0 → 1 → 2 with unit bones; the middle point filled off the constraint.
    #[test]
    fn a_filled_elbow_goes_back_onto_its_bones_and_anchors_stay() {
        let mut pos = Positions::zeros(1, 3);
        pos.set(0, 0, DVec3::ZERO);
        pos.set(0, 1, DVec3::new(0.5, 0.2, 0.0)); // filled: too short a reach
        pos.set(0, 2, DVec3::new(1.0, 1.0, 0.0));
        let mut mask = Mask::all_observed(1, 3);
        mask.set(0, 1, false);
        let parents = [None, Some(0), Some(1)];
        let lengths = [0.0, 1.0, 1.0];
        project(&mut pos, &mask, &parents, &lengths, 50).unwrap();
        let (a, b, c) = (pos.get(0, 0), pos.get(0, 1), pos.get(0, 2));
        assert_eq!(a, DVec3::ZERO);
        assert_eq!(c, DVec3::new(1.0, 1.0, 0.0));
        assert!(((b - a).length() - 1.0).abs() < 1e-6, "{b}");
        assert!(((c - b).length() - 1.0).abs() < 1e-6, "{b}");
        // The two solutions are (1, 0) and (0, 1); the fill leaned towards (1, 0).
        assert!((b - DVec3::new(1.0, 0.0, 0.0)).length() < 1e-5, "{b}");
    }

    #[test]
    fn nan_lengths_and_observed_bones_are_left_alone() {
        let mut pos = Positions::zeros(2, 2);
        pos.set(0, 1, DVec3::new(3.0, 0.0, 0.0));
        pos.set(1, 1, DVec3::new(3.0, 0.0, 0.0));
        let mut mask = Mask::all_observed(2, 2);
        mask.set(1, 1, false);
        let before = pos.clone();
        project(&mut pos, &mask, &[None, Some(0)], &[0.0, f64::NAN], 5).unwrap();
        assert_eq!(pos, before);
        project(&mut pos, &mask, &[None, Some(0)], &[0.0, 1.0], 5).unwrap();
        assert_eq!(pos.get(0, 1), DVec3::new(3.0, 0.0, 0.0));
        assert!((pos.get(1, 1) - DVec3::new(1.0, 0.0, 0.0)).length() < 1e-12);
    }

    #[test]
    fn a_cycle_is_an_error() {
        let mut pos = Positions::zeros(1, 2);
        let mask = Mask::all_observed(1, 2);
        let err = project(&mut pos, &mask, &[Some(1), Some(0)], &[1.0, 1.0], 1).unwrap_err();
        assert!(err.to_string().contains("cycle"), "{err}");
    }
}
