//! Cubic C2 interpolating spline through the observed samples of one coordinate track.
//!
//! End conditions: not-a-knot (the third derivative is continuous at the second and the
//! second-to-last knot), chosen over natural ends because it reproduces any cubic exactly and
//! does not bend the track towards a straight line near its first and last observed samples.
//! With 3 knots the not-a-knot spline is the parabola through them, with 2 the line, with 1
//! the constant. The knots are the observed frames, so spacing is uneven wherever there are
//! gaps. Like every interpolating spline it can overshoot across a long gap; that is the
//! classical baseline, kept as it is.

use super::hold_edges;

/// Writes the entries of `track` where `observed` is false (see the module docs); the others
/// are left untouched. Gaps at the ends hold the nearest observed value.
pub(crate) fn fill_track(track: &mut [f64], observed: &[bool]) {
    if hold_edges(track, observed).is_none() {
        return;
    }
    let xs: Vec<f64> = (0..track.len())
        .filter(|f| observed[*f])
        .map(|f| f as f64)
        .collect();
    let ys: Vec<f64> = (0..track.len())
        .filter(|f| observed[*f])
        .map(|f| track[f])
        .collect();
    let m = second_derivatives(&xs, &ys);
    let mut knot = 0;
    for (f, v) in track.iter_mut().enumerate() {
        let x = f as f64;
        // Knots and frames both run in increasing order, so one pass finds every interval.
        while knot + 1 < xs.len() && xs[knot + 1] < x {
            knot += 1;
        }
        if observed[f] || knot + 1 >= xs.len() || x < xs[knot] {
            continue;
        }
        *v = evaluate(&xs, &ys, &m, knot, x);
    }
}

/// The spline on `[xs[i], xs[i+1]]` at `x`, from the second derivatives `m` at the knots.
fn evaluate(xs: &[f64], ys: &[f64], m: &[f64], i: usize, x: f64) -> f64 {
    let h = xs[i + 1] - xs[i];
    let a = (xs[i + 1] - x) / h;
    let b = (x - xs[i]) / h;
    a * ys[i] + b * ys[i + 1] + ((a * a * a - a) * m[i] + (b * b * b - b) * m[i + 1]) * h * h / 6.0
}

/// Second derivatives at the knots of the not-a-knot spline through `(xs, ys)`.
fn second_derivatives(xs: &[f64], ys: &[f64]) -> Vec<f64> {
    let n = xs.len();
    if n < 3 {
        return vec![0.0; n];
    }
    let h: Vec<f64> = xs.windows(2).map(|w| w[1] - w[0]).collect();
    let slope: Vec<f64> = (0..n - 1).map(|i| (ys[i + 1] - ys[i]) / h[i]).collect();
    if n == 3 {
        // The parabola through the three knots: one constant second derivative.
        let c = 2.0 * (slope[1] - slope[0]) / (h[0] + h[1]);
        return vec![c; 3];
    }
    // Interior equations i = 1..n-2:
    //   h[i-1] m[i-1] + 2 (h[i-1] + h[i]) m[i] + h[i] m[i+1] = 6 (slope[i] - slope[i-1]),
    // with m[0] and m[n-1] eliminated through the not-a-knot conditions
    //   m[0] = ((h0 + h1) m[1] - h0 m[2]) / h1 and its mirror at the far end.
    // The reduced system stays strictly diagonally dominant, so Thomas' algorithm is stable.
    let k = n - 2;
    let mut sub = vec![0.0; k];
    let mut diag = vec![0.0; k];
    let mut sup = vec![0.0; k];
    let mut rhs = vec![0.0; k];
    for r in 0..k {
        let i = r + 1;
        sub[r] = h[i - 1];
        diag[r] = 2.0 * (h[i - 1] + h[i]);
        sup[r] = h[i];
        rhs[r] = 6.0 * (slope[i] - slope[i - 1]);
    }
    let (h0, h1) = (h[0], h[1]);
    diag[0] = (h0 + h1) * (h0 + 2.0 * h1) / h1;
    sup[0] = (h1 * h1 - h0 * h0) / h1;
    sub[0] = 0.0;
    let (a, b) = (h[n - 3], h[n - 2]);
    diag[k - 1] = (a + b) * (2.0 * a + b) / a;
    sub[k - 1] = (a * a - b * b) / a;
    sup[k - 1] = 0.0;
    // n >= 4 here, so k >= 2 and both ends have an inner neighbour.
    // Forward sweep, then back substitution.
    for r in 1..k {
        let w = sub[r] / diag[r - 1];
        diag[r] -= w * sup[r - 1];
        rhs[r] -= w * rhs[r - 1];
    }
    let mut inner = vec![0.0; k];
    inner[k - 1] = rhs[k - 1] / diag[k - 1];
    for r in (0..k - 1).rev() {
        inner[r] = (rhs[r] - sup[r] * inner[r + 1]) / diag[r];
    }
    let mut m = Vec::with_capacity(n);
    m.push(((h0 + h1) * inner[0] - h0 * inner[1]) / h1);
    m.extend_from_slice(&inner);
    m.push(((a + b) * inner[k - 1] - b * inner[k - 2]) / a);
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cubic(x: f64) -> f64 {
        0.002 * x * x * x - 0.05 * x * x + 0.3 * x - 1.0
    }

    #[test]
    fn reproduces_a_cubic_on_uneven_knots() {
        for knots in [vec![0usize, 3, 4, 9], vec![0, 1, 5, 6, 7, 15, 16, 20]] {
            let len = knots.last().copied().unwrap_or(0) + 1;
            let mut observed = vec![false; len];
            let mut track = vec![f64::NAN; len];
            for k in &knots {
                observed[*k] = true;
                track[*k] = cubic(*k as f64);
            }
            fill_track(&mut track, &observed);
            for (f, v) in track.iter().enumerate() {
                assert!((v - cubic(f as f64)).abs() < 1e-11, "frame {f}: {v}");
            }
        }
    }

    #[test]
    fn three_knots_give_the_parabola() {
        let q = |x: f64| 0.5 * x * x - x + 2.0;
        let mut track = vec![f64::NAN; 7];
        let mut observed = vec![false; 7];
        for k in [0usize, 2, 6] {
            observed[k] = true;
            track[k] = q(k as f64);
        }
        fill_track(&mut track, &observed);
        for (f, v) in track.iter().enumerate() {
            assert!((v - q(f as f64)).abs() < 1e-12);
        }
    }

    #[test]
    fn second_derivative_is_continuous() {
        let xs = [0.0, 2.0, 3.0, 7.0, 8.0, 12.0];
        let ys = [0.0, 1.0, -1.0, 2.0, 0.5, 0.0];
        let m = second_derivatives(&xs, &ys);
        // Continuity of the first derivative at each interior knot is what the system solves;
        // check it from the two sides.
        for i in 1..xs.len() - 1 {
            let hl = xs[i] - xs[i - 1];
            let hr = xs[i + 1] - xs[i];
            let left = (ys[i] - ys[i - 1]) / hl + hl * (2.0 * m[i] + m[i - 1]) / 6.0;
            let right = (ys[i + 1] - ys[i]) / hr - hr * (2.0 * m[i] + m[i + 1]) / 6.0;
            assert!((left - right).abs() < 1e-12, "knot {i}: {left} vs {right}");
        }
    }
}
