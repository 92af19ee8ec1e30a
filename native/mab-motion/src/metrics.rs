//! Accuracy of a fill against the ground truth, exactly as PROTOCOL.md defines it.
//!
//! [`evaluate`] returns sums and counts rather than means, so that a category's figures pool
//! every (frame, joint) of every clip with equal weight: add the clips' [`ErrorSums`] and take
//! the means at the end.

use crate::{Error, Mask, Positions, Result};

/// Error sums over the masked entries of one or more clips. Lengths are in metres; the
/// accessors answer in millimetres.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ErrorSums {
    /// Σ (estimate − truth)² over masked (frame, point, axis).
    pub squared: f64,
    /// Number of masked (frame, point, axis).
    pub coordinates: usize,
    /// Σ ‖estimate − truth‖ over masked (frame, point).
    pub distance: f64,
    /// Number of masked (frame, point).
    pub points: usize,
    /// Σ |‖p_j − p_parent‖ − L_j| over (frame, bone) with at least one masked end.
    pub bone_error: f64,
    /// Number of such (frame, bone).
    pub bones: usize,
    /// Σ of squared errors in normalised units (see [`evaluate`]), over the same entries as
    /// `squared`.
    pub squared_normalised: f64,
}

impl ErrorSums {
    /// Pools `other` into `self`.
    pub fn add(&mut self, other: &ErrorSums) {
        self.squared += other.squared;
        self.coordinates += other.coordinates;
        self.distance += other.distance;
        self.points += other.points;
        self.bone_error += other.bone_error;
        self.bones += other.bones;
        self.squared_normalised += other.squared_normalised;
    }

    /// RMSE in millimetres; NaN when nothing was masked.
    pub fn rmse_mm(&self) -> f64 {
        1000.0 * (self.squared / self.coordinates as f64).sqrt()
    }

    /// Mean per-joint position error in millimetres; NaN when nothing was masked.
    pub fn mpjpe_mm(&self) -> f64 {
        1000.0 * self.distance / self.points as f64
    }

    /// Mean bone-length error in millimetres; NaN when no bone touched a masked point.
    pub fn ble_mm(&self) -> f64 {
        1000.0 * self.bone_error / self.bones as f64
    }

    /// RMSE in normalised units; NaN when nothing was masked.
    pub fn rmse_normalised(&self) -> f64 {
        (self.squared_normalised / self.coordinates as f64).sqrt()
    }
}

fn check_parents(parents: &[Option<usize>], points: usize) -> Result<()> {
    if parents.len() != points {
        return Err(Error::Shape(format!(
            "{} parents for {points} points",
            parents.len()
        )));
    }
    for (j, p) in parents.iter().enumerate() {
        if let Some(p) = p {
            if *p >= points || *p == j {
                return Err(Error::Invalid(format!(
                    "point {j} has parent {p}, which is not another of the {points} points"
                )));
            }
        }
    }
    Ok(())
}

/// Errors of `estimate` against `truth` over the entries `mask` marks missing.
///
/// - RMSE and MPJPE use every masked (frame, point, axis) and (frame, point).
/// - BLE uses every (frame, bone `j`) where `j` or its parent is masked: `|‖p_j − p_parent‖ −
///   L_j|` on the estimate, with `L_j = bone_lengths[j]` (metres; the root's entry and those of
///   other parentless points are not read).
/// - Normalised RMSE: both clips are made root-relative per frame (point 0 is the root),
///   then divided by the largest absolute root-relative coordinate of `truth` over the whole
///   clip. The root's own normalised error is therefore always 0.
///
/// Masked entries of `estimate` must be finite (a fill that left a gap open cannot be
/// scored); every entry of `truth` must be finite.
pub fn evaluate(
    truth: &Positions,
    estimate: &Positions,
    mask: &Mask,
    parents: &[Option<usize>],
    bone_lengths: &[f64],
) -> Result<ErrorSums> {
    mask.check_shape(truth)?;
    mask.check_shape(estimate)?;
    crate::fill::check_buffers(truth, mask)?;
    crate::fill::check_buffers(estimate, mask)?;
    let (frames, points) = (truth.frames, truth.points);
    check_parents(parents, points)?;
    if bone_lengths.len() != points {
        return Err(Error::Shape(format!(
            "{} bone lengths for {points} points",
            bone_lengths.len()
        )));
    }
    if let Some(i) = truth.data.iter().position(|v| !v.is_finite()) {
        return Err(Error::Invalid(format!(
            "ground truth is not finite at frame {}, point {}",
            i / 3 / points,
            i / 3 % points
        )));
    }
    for f in 0..frames {
        for p in 0..points {
            if !mask.observed(f, p) && estimate.xyz(f, p).iter().any(|v| !v.is_finite()) {
                return Err(Error::Invalid(format!(
                    "estimate is not finite at masked frame {f}, point {p}"
                )));
            }
        }
    }
    for (j, p) in parents.iter().enumerate() {
        if p.is_some() && !(bone_lengths[j].is_finite() && bone_lengths[j] >= 0.0) {
            return Err(Error::Invalid(format!(
                "bone length of point {j} is {}",
                bone_lengths[j]
            )));
        }
    }

    let mut scale = 0.0f64;
    if points > 0 {
        for f in 0..frames {
            let root = truth.get(f, 0);
            for p in 0..points {
                let r = truth.get(f, p) - root;
                scale = scale.max(r.abs().max_element());
            }
        }
    }
    // A clip that is a single point (or never moves off its root) has nothing to normalise by.
    let inv_scale = if scale > 0.0 { 1.0 / scale } else { f64::NAN };

    let mut sums = ErrorSums::default();
    for f in 0..frames {
        let root_error = if points > 0 {
            estimate.get(f, 0) - truth.get(f, 0)
        } else {
            glam::DVec3::ZERO
        };
        for p in 0..points {
            if mask.observed(f, p) {
                continue;
            }
            let e = estimate.get(f, p) - truth.get(f, p);
            sums.squared += e.length_squared();
            sums.coordinates += 3;
            sums.distance += e.length();
            sums.points += 1;
            // Root-relative error: the root's own error cancels at the root and moves every
            // other point.
            let n = (e - root_error) * inv_scale;
            sums.squared_normalised += n.length_squared();
        }
        for (j, parent) in parents.iter().enumerate() {
            let Some(parent) = *parent else { continue };
            if mask.observed(f, j) && mask.observed(f, parent) {
                continue;
            }
            let length = (estimate.get(f, j) - estimate.get(f, parent)).length();
            sums.bone_error += (length - bone_lengths[j]).abs();
            sums.bones += 1;
        }
    }
    Ok(sums)
}

/// The median of `values` (sorted in place), NaN for none.
pub(crate) fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// Each bone's length (indexed by its end point) as the median over the frames where both of
/// its ends are observed, for callers without a skeleton. Parentless points get 0; a bone never
/// observed whole gets NaN, which [`evaluate`] refuses. (With a skeleton, take the rest
/// lengths from it instead: `kinematics::rest_point_lengths`.)
pub fn median_bone_lengths(
    positions: &Positions,
    mask: &Mask,
    parents: &[Option<usize>],
) -> Result<Vec<f64>> {
    mask.check_shape(positions)?;
    crate::fill::check_buffers(positions, mask)?;
    check_parents(parents, positions.points)?;
    let mut out = Vec::with_capacity(positions.points);
    let mut lengths = Vec::with_capacity(positions.frames);
    for (j, parent) in parents.iter().enumerate() {
        let Some(parent) = *parent else {
            out.push(0.0);
            continue;
        };
        lengths.clear();
        for f in 0..positions.frames {
            if mask.observed(f, j) && mask.observed(f, parent) {
                let l = (positions.get(f, j) - positions.get(f, parent)).length();
                if l.is_finite() {
                    lengths.push(l);
                }
            }
        }
        out.push(median(&mut lengths));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_even_and_odd_counts() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&mut []).is_nan());
    }
}
