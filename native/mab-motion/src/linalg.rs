//! Small dense linear algebra shared by the fillers and the kinematics: Cholesky
//! factorisation and solve of symmetric positive definite systems, row-major `n × n`.

/// Factors the symmetric positive definite `a` (row-major `n × n`; only the lower triangle is
/// read) in place into `L` with `A = L Lᵀ`, stored in the lower triangle. `None` when a pivot
/// is not finite or not above `min_pivot` (the matrix is not safely positive definite).
pub(crate) fn cholesky(a: &mut [f64], n: usize, min_pivot: f64) -> Option<()> {
    for j in 0..n {
        let row = &a[j * n..j * n + j];
        let d = a[j * n + j] - dot(row, row);
        if !d.is_finite() || d <= min_pivot {
            return None;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        let inv = 1.0 / d;
        for i in j + 1..n {
            let s = a[i * n + j] - dot(&a[i * n..i * n + j], &a[j * n..j * n + j]);
            a[i * n + j] = s * inv;
        }
    }
    Some(())
}

/// Solves `L Lᵀ x = b` in place, `lower` from [`cholesky`].
pub(crate) fn cholesky_solve(lower: &[f64], b: &mut [f64], n: usize) {
    for i in 0..n {
        let s = b[i] - dot(&lower[i * n..i * n + i], &b[..i]);
        b[i] = s / lower[i * n + i];
    }
    // `Lᵀ x = y` by columns of `Lᵀ` (rows of `L`, contiguous): each solved value is taken
    // out of the ones above it at once.
    for i in (0..n).rev() {
        b[i] /= lower[i * n + i];
        let x = b[i];
        for (bl, l) in b[..i].iter_mut().zip(&lower[i * n..i * n + i]) {
            *bl -= l * x;
        }
    }
}

/// `Σ a_i b_i` for slices of one length, in four running sums (independent chains the CPU
/// can overlap), always added in the same order.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    let mut s = [0.0f64; 4];
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            s[k] += x[k] * y[k];
        }
    }
    let mut t = (s[0] + s[2]) + (s[1] + s[3]);
    for (x, y) in ra.iter().zip(rb) {
        t += x * y;
    }
    t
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
