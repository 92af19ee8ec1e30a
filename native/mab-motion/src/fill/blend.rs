//! A self-checked mix of the spline and the PCA fill.
//!
//! Neither classical filler wins everywhere: the spline is best on short gaps in busy motion
//! (few frames to bridge, the body's shape changing fast), the PCA on long gaps and on
//! repetitive motion, where the rest of the body says where a point must be. Which one a take
//! favours can be measured on the take itself: hide some more of what was observed, in gaps
//! shaped like the take's own (same point, same length, elsewhere in time), fill with both
//! methods, and compare both fills with the hidden truth. The mix weight is the least-squares
//! optimum on those probes, `w = (e_s − c) / (e_s + e_p − 2c)` (with `e_s`, `e_p` the
//! squared errors and `c` their cross term), clamped to [0, 1]: the weight that minimises
//! the mixed fill's error on the probes. It is one weight per take and gap-length band
//! (short, up to [`SHORT_GAP`] frames, or long), because the two methods' strengths split
//! by gap length. The real gaps are then filled by both methods under the take's own mask and
//! mixed with the band's weight.
//!
//! The probes are drawn by a generator seeded from the mask, so a fill is deterministic.
//! Bands without usable probes (a take with no observed stretch as long as its gaps) use
//! [`FALLBACK_WEIGHT`], chosen on the validation clips like everything else here.

use super::{fill_with, pca::PcaOptions, FillOptions, Filled, Method};
use crate::masks::Rng;
use crate::{Mask, Positions, Result};

/// Gaps of at most this many frames form the short band.
pub const SHORT_GAP: usize = 20;

/// The PCA's weight in a band whose probes could not be placed.
pub const FALLBACK_WEIGHT: f64 = 0.5;

/// At most this many probe gaps per band (they cost two extra fills, not more probes).
const MAX_PROBES: usize = 400;

/// The mix weights the probes gave: `[short, long]` PCA weight, and whether each band was
/// measured (`false`: [`FALLBACK_WEIGHT`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlendWeights {
    pub pca: [f64; 2],
    pub measured: [bool; 2],
}

fn band(len: usize) -> usize {
    usize::from(len > SHORT_GAP)
}

/// FNV-1a over the mask, so the probes depend on nothing but the input.
fn mask_seed(mask: &Mask) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for chunk in mask.data.chunks(64) {
        let mut bits = 0u64;
        for (i, o) in chunk.iter().enumerate() {
            bits |= u64::from(*o) << i;
        }
        for b in bits.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h ^ (mask.frames as u64) << 32 ^ mask.points as u64
}

/// Hides probe gaps: for each real gap (up to [`MAX_PROBES`] per band), the same point over
/// the same number of frames at a random place where it and one frame either side are
/// observed and no other probe lies. Returns the probe mask (true = probed) per band.
fn place_probes(mask: &Mask) -> Vec<(usize, usize, usize, usize)> {
    let mut rng = Rng::new(mask_seed(mask));
    let mut gaps: Vec<(usize, usize, usize)> = Vec::new();
    for p in 0..mask.points {
        for (first, last) in mask.gaps(p) {
            gaps.push((p, first, last - first + 1));
        }
    }
    // A random order, so that the cap takes a fair sample of the gaps.
    for i in (1..gaps.len()).rev() {
        gaps.swap(i, rng.below(i + 1));
    }
    let mut taken = [0usize; 2];
    let mut probed = vec![false; mask.data.len()];
    let mut probes = Vec::new();
    for (p, _, len) in gaps {
        let b = band(len);
        if taken[b] >= MAX_PROBES || len + 2 > mask.frames {
            continue;
        }
        // A few tries at a random start; a busy track may have no room.
        for _ in 0..8 {
            let start = rng.below(mask.frames - len - 1);
            let free = (start..start + len + 2)
                .all(|f| mask.observed(f, p) && !probed[f * mask.points + p]);
            if free {
                for f in start + 1..start + 1 + len {
                    probed[f * mask.points + p] = true;
                }
                probes.push((b, p, start + 1, len));
                taken[b] += 1;
                break;
            }
        }
    }
    probes
}

/// Measures the mix weights of a take under its mask (see the module docs).
pub fn weights(
    positions: &Positions,
    mask: &Mask,
    opts: &FillOptions,
    pca_opts: &PcaOptions,
) -> Result<BlendWeights> {
    let probes = place_probes(mask);
    let mut out = BlendWeights {
        pca: [FALLBACK_WEIGHT; 2],
        measured: [false; 2],
    };
    if probes.is_empty() {
        return Ok(out);
    }
    let mut probe_mask = mask.clone();
    for &(_, p, first, len) in &probes {
        for f in first..first + len {
            probe_mask.set(f, p, false);
        }
    }
    let whole = FillOptions {
        max_gap: 0,
        ..opts.clone()
    };
    let spline = fill_with(Method::Spline, positions, &probe_mask, &whole, pca_opts)?;
    let pca = fill_with(Method::Pca, positions, &probe_mask, &whole, pca_opts)?;
    // Per band: Σ e_s², Σ e_p², Σ e_s·e_p over the probed coordinates.
    let mut sums = [[0.0f64; 3]; 2];
    for &(b, p, first, len) in &probes {
        for f in first..first + len {
            let (t, s, q) = (
                positions.get(f, p),
                spline.positions.get(f, p),
                pca.positions.get(f, p),
            );
            let (es, ep) = (s - t, q - t);
            sums[b][0] += es.length_squared();
            sums[b][1] += ep.length_squared();
            sums[b][2] += es.dot(ep);
        }
    }
    for (b, &[ss, pp, sp]) in sums.iter().enumerate() {
        let denom = ss + pp - 2.0 * sp;
        if denom > 0.0 && denom.is_finite() {
            out.pca[b] = ((ss - sp) / denom).clamp(0.0, 1.0);
            out.measured[b] = true;
        }
    }
    Ok(out)
}

/// The mixed fill (see the module docs), with the weights it used.
pub fn fill(
    positions: &Positions,
    mask: &Mask,
    opts: &FillOptions,
    pca_opts: &PcaOptions,
) -> Result<(Filled, BlendWeights)> {
    let w = weights(positions, mask, opts, pca_opts)?;
    let spline = fill_with(Method::Spline, positions, mask, opts, pca_opts)?;
    let mut out = fill_with(Method::Pca, positions, mask, opts, pca_opts)?;
    for p in 0..mask.points {
        for (first, last) in mask.gaps(p) {
            let wp = w.pca[band(last - first + 1)];
            for f in first..=last {
                let mixed = out.positions.get(f, p) * wp + spline.positions.get(f, p) * (1.0 - wp);
                out.positions.set(f, p, mixed);
            }
        }
    }
    Ok((out, w))
}
