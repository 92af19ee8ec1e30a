//! Linear interpolation of one coordinate track between the observed frames either side of
//! each gap.

use super::hold_edges;

/// Writes the entries of `track` where `observed` is false; the others are left untouched.
/// Gaps at the ends hold the nearest observed value; a track with nothing observed is left
/// as it is.
pub(crate) fn fill_track(track: &mut [f64], observed: &[bool]) {
    let Some((first, last)) = hold_edges(track, observed) else {
        return;
    };
    let mut before = first;
    for f in first + 1..=last {
        if !observed[f] {
            continue;
        }
        if f > before + 1 {
            let (a, b) = (track[before], track[f]);
            let span = (f - before) as f64;
            for (k, v) in track[before + 1..f].iter_mut().enumerate() {
                let t = (k + 1) as f64 / span;
                *v = a + (b - a) * t;
            }
        }
        before = f;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interior_gap_is_a_straight_line_and_edges_hold() {
        let mut t = [f64::NAN, 1.0, f64::NAN, f64::NAN, 4.0, f64::NAN];
        let o = [false, true, false, false, true, false];
        fill_track(&mut t, &o);
        assert_eq!(t, [1.0, 1.0, 2.0, 3.0, 4.0, 4.0]);
    }
}
