//! Euler angle sequences ↔ quaternions, for any listing of rotation channels.

use crate::skeleton::Axis;
use glam::{DQuat, EulerRot};

/// Composes `angles` (radians) about `axes`, the first listed being the outermost factor
/// (`[Z, X, Y]` = `Rz·Rx·Ry`, BVH's reading). Any number of axes, repeats allowed.
pub fn compose_outer_first(axes: &[Axis], angles: &[f64]) -> DQuat {
    let mut q = DQuat::IDENTITY;
    for (a, v) in axes.iter().zip(angles) {
        q *= DQuat::from_axis_angle(a.unit(), *v);
    }
    q
}

/// Composes `angles` about `axes` with the first listed applied first (innermost factor):
/// `[X, Y, Z]` = `Rz·Ry·Rx`, the reading of ASF `axis ... XYZ` and AMC `dof rx ry rz`.
pub fn compose_inner_first(axes: &[Axis], angles: &[f64]) -> DQuat {
    let mut q = DQuat::IDENTITY;
    for (a, v) in axes.iter().zip(angles) {
        q = DQuat::from_axis_angle(a.unit(), *v) * q;
    }
    q
}

/// Splits `q` into three angles (radians) about three distinct `axes`, first listed outermost,
/// so that `compose_outer_first(axes, &result) == q`.
///
/// Panics if the axes are not three distinct ones (callers build them from known channel
/// layouts).
pub fn decompose_outer_first(q: DQuat, axes: [Axis; 3]) -> [f64; 3] {
    let Some(&(_, order)) = TAIT_BRYAN.iter().find(|(a, _)| *a == axes) else {
        panic!("decompose_outer_first needs three distinct axes, got {axes:?}")
    };
    let (a, b, c) = q.to_euler(order);
    [a, b, c]
}

/// The six orders of three distinct axes, first listed outermost, with glam's name for each.
pub(crate) const TAIT_BRYAN: [([Axis; 3], EulerRot); 6] = {
    use Axis::*;
    [
        ([X, Y, Z], EulerRot::XYZ),
        ([X, Z, Y], EulerRot::XZY),
        ([Y, X, Z], EulerRot::YXZ),
        ([Y, Z, X], EulerRot::YZX),
        ([Z, X, Y], EulerRot::ZXY),
        ([Z, Y, X], EulerRot::ZYX),
    ]
};

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn outer_first_matches_matrix_product() {
        let q = compose_outer_first(&[Axis::Z, Axis::X, Axis::Y], &[0.3, -0.7, 1.1]);
        let m = DQuat::from_rotation_z(0.3)
            * DQuat::from_rotation_x(-0.7)
            * DQuat::from_rotation_y(1.1);
        assert!(q.abs_diff_eq(m, 1e-12));
        let inner = compose_inner_first(&[Axis::Y, Axis::X, Axis::Z], &[1.1, -0.7, 0.3]);
        assert!(inner.abs_diff_eq(m, 1e-12));
    }

    #[test]
    fn decompose_round_trips_every_order() {
        for (axes, _) in TAIT_BRYAN {
            let angles = [0.4, -0.9, 2.0];
            let q = compose_outer_first(&axes, &angles);
            let back = decompose_outer_first(q, axes);
            let q2 = compose_outer_first(&axes, &back);
            let v = DVec3::new(0.3, 0.5, -0.8);
            assert!((q * v - q2 * v).length() < 1e-12, "{axes:?}");
            for i in 0..3 {
                assert!((back[i] - angles[i]).abs() < 1e-9, "{axes:?} {back:?}");
            }
        }
    }
}
