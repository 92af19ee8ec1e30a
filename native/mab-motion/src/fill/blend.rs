//! A self-checked mix of the spline and the PCA fill.
//!
//! Neither classical filler wins everywhere. On long gaps the PCA wins by far (the rest of the
//! body says where a point must be; a spline across a second of motion cannot), so gaps
//! longer than [`SHORT_GAP`] frames take the PCA fill. On short gaps it depends on the take:
//! the spline is best in busy, non-repeating motion, the PCA in repetitive motion. Which one a
//! take favours is measured on the take itself: hide some more of what was observed, in gaps
//! shaped like the take's own short gaps (same point, same length, elsewhere in time), fill
//! with both methods, and compare both fills with the hidden truth. The short gaps' mix weight
//! is the least-squares optimum on those probes, `w = (e_s − c) / (e_s + e_p − 2c)` (`e_s`,
//! `e_p` the summed squared errors, `c` their cross term), clamped to [0, 1]. The real gaps
//! are then filled by both methods under the take's own mask and mixed with that weight.
//!
//! Chosen on the validation clips (`mab bench --split validation`, never the test clips): the
//! band split and pure PCA above it (mixing in any spline at 40–120 frame gaps only raised
//! the error: RMSE at 80 frames 19.3 mm pure PCA, 19.5 with at least 95% PCA, 28.0 with the
//! weight measured as for short gaps), and [`FALLBACK_WEIGHT`] where no probe fits.
//! The probes are drawn by a generator seeded from the mask, so a fill is deterministic.

use super::{fill_with, pca::PcaOptions, FillOptions, Filled, Method};
use crate::masks::Rng;
use crate::{Mask, Positions, Result};

/// Gaps of at most this many frames are mixed; longer ones take the PCA fill.
pub const SHORT_GAP: usize = 20;

/// The PCA's weight on short gaps when no probe could be placed.
pub const FALLBACK_WEIGHT: f64 = 0.5;

/// At most this many probe gaps (they cost two extra fills, however many there are).
const MAX_PROBES: usize = 400;

/// The PCA's weight on the short gaps, and whether probes measured it (`false`:
/// [`FALLBACK_WEIGHT`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlendWeights {
    pub short_pca: f64,
    pub measured: bool,
}

/// The PCA's weight for a gap of `len` frames.
fn pca_weight(w: &BlendWeights, len: usize) -> f64 {
    if len > SHORT_GAP {
        1.0
    } else {
        w.short_pca
    }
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

/// Places probe gaps `(point, first frame, frames)`: for each real short gap (at most
/// [`MAX_PROBES`]), the same point over the same number of frames at a random place where it
/// and one frame either side are observed and no other probe lies.
fn place_probes(mask: &Mask) -> Vec<(usize, usize, usize)> {
    let mut rng = Rng::new(mask_seed(mask));
    let mut gaps: Vec<(usize, usize, usize)> = Vec::new();
    for p in 0..mask.points {
        for (first, last) in mask.gaps(p) {
            if last - first < SHORT_GAP {
                gaps.push((p, first, last - first + 1));
            }
        }
    }
    // A random order, so that the cap takes a fair sample of the gaps.
    for i in (1..gaps.len()).rev() {
        gaps.swap(i, rng.below(i + 1));
    }
    let mut probed = vec![false; mask.data.len()];
    let mut probes = Vec::new();
    for (p, _, len) in gaps {
        if probes.len() >= MAX_PROBES {
            break;
        }
        if len + 2 > mask.frames {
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
                probes.push((p, start + 1, len));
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
        short_pca: FALLBACK_WEIGHT,
        measured: false,
    };
    if probes.is_empty() {
        return Ok(out);
    }
    let mut probe_mask = mask.clone();
    for &(p, first, len) in &probes {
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
    // Σ e_s², Σ e_p², Σ e_s·e_p over the probed coordinates.
    let [mut ss, mut pp, mut sp] = [0.0f64; 3];
    for &(p, first, len) in &probes {
        for f in first..first + len {
            let (t, s, q) = (
                positions.get(f, p),
                spline.positions.get(f, p),
                pca.positions.get(f, p),
            );
            let (es, ep) = (s - t, q - t);
            ss += es.length_squared();
            pp += ep.length_squared();
            sp += es.dot(ep);
        }
    }
    let denom = ss + pp - 2.0 * sp;
    if denom > 0.0 && denom.is_finite() {
        out.short_pca = ((ss - sp) / denom).clamp(0.0, 1.0);
        out.measured = true;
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
    let pca = fill_with(Method::Pca, positions, mask, opts, pca_opts)?;
    mix(positions, mask, opts, pca_opts, pca, || {
        fill_with(Method::Spline, positions, mask, opts, pca_opts)
    })
}

/// [`fill`] from the take's `pca` fill (made with the same options), asking `spline` for the
/// spline fill only when a gap is short enough to need it: for callers that have made those
/// fills already.
pub fn mix(
    positions: &Positions,
    mask: &Mask,
    opts: &FillOptions,
    pca_opts: &PcaOptions,
    pca: Filled,
    spline: impl FnOnce() -> Result<Filled>,
) -> Result<(Filled, BlendWeights)> {
    let w = weights(positions, mask, opts, pca_opts)?;
    let mut out = pca;
    let short = |p: usize| mask.gaps(p).iter().any(|(a, b)| b - a < SHORT_GAP);
    if !(0..mask.points).any(short) {
        return Ok((out, w));
    }
    let spline = spline()?;
    for p in 0..mask.points {
        for (first, last) in mask.gaps(p) {
            let wp = pca_weight(&w, last - first + 1);
            if wp == 1.0 {
                continue;
            }
            for f in first..=last {
                let mixed = out.positions.get(f, p) * wp + spline.positions.get(f, p) * (1.0 - wp);
                out.positions.set(f, p, mixed);
            }
        }
    }
    Ok((out, w))
}
