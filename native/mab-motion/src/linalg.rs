//! Small dense linear algebra shared by the fillers and the kinematics: Cholesky
//! factorisation and solve of symmetric positive definite systems, row-major `n × n`.

/// Factors the symmetric positive definite `a` (row-major `n × n`; only the lower triangle is
/// read) in place into `L` with `A = L Lᵀ`, stored in the lower triangle. `None` when a pivot
/// is not finite or not above `min_pivot` (the matrix is not safely positive definite).
pub(crate) fn cholesky(a: &mut [f64], n: usize, min_pivot: f64) -> Option<()> {
    for j in 0..n {
        let mut d = a[j * n + j];
        for l in 0..j {
            d -= a[j * n + l] * a[j * n + l];
        }
        if !d.is_finite() || d <= min_pivot {
            return None;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for l in 0..j {
                s -= a[i * n + l] * a[j * n + l];
            }
            a[i * n + j] = s / d;
        }
    }
    Some(())
}

/// Solves `L Lᵀ x = b` in place, `lower` from [`cholesky`].
pub(crate) fn cholesky_solve(lower: &[f64], b: &mut [f64], n: usize) {
    for i in 0..n {
        let mut s = b[i];
        for l in 0..i {
            s -= lower[i * n + l] * b[l];
        }
        b[i] = s / lower[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for l in i + 1..n {
            s -= lower[l * n + i] * b[l];
        }
        b[i] = s / lower[i * n + i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_spd_and_refuses_indefinite() {
        let mut a = vec![4.0, 2.0, 2.0, 3.0];
        assert!(cholesky(&mut a, 2, 0.0).is_some());
        // A x = (2, 1) for A = [[4, 2], [2, 3]] is x = (0.5, 0).
        let mut x = vec![2.0, 1.0];
        cholesky_solve(&a, &mut x, 2);
        assert!((x[0] - 0.5).abs() < 1e-12 && x[1].abs() < 1e-12, "{x:?}");
        let mut b = vec![1.0, 2.0, 2.0, 1.0];
        assert!(cholesky(&mut b, 2, 0.0).is_none());
        let mut tiny = vec![1e-13, 0.0, 0.0, 1.0];
        assert!(cholesky(&mut tiny, 2, 1e-12).is_none());
    }
}
