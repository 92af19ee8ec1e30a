//! Classical gap fillers on world positions: per-track `linear` and cubic `spline`
//! interpolation, and `pca`, a low-rank reconstruction from the other points in the manner of
//! Gløersen & Federolf (2016).
//!
//! Shared rules (PROTOCOL.md, "Interchange for one clip"):
//! - values under the mask are never read (they may hold NaN or anything else); a non-finite
//!   observed value is an error naming its frame and point;
//! - observed entries are copied through bit for bit;
//! - edges: the interpolators hold the nearest observed value of the track over a gap that
//!   touches the first or last frame; `pca` starts from the same policy applied to each
//!   point's offset from the root (so the point travels with the body) and then fits the
//!   gap from the rest of the body;
//! - a point missing in every frame takes its parent's filled track (the nearest ancestor that
//!   is observed somewhere). Parents come from [`FillOptions::parents`], else from
//!   [`CMU_PARENTS`] when there are 31 points; otherwise such a point is an error saying that a
//!   skeleton is needed. With no offset to go on, the point sits on its ancestor: a placeholder
//!   that keeps the output finite, not an estimate of where it was;
//! - [`FillOptions::max_gap`] > 0 leaves every gap longer than that many frames unfilled: NaN in
//!   the positions and `false` in [`Filled::filled`].

pub mod blend;
pub mod bones;
mod linear;
pub mod pca;
mod spline;

use crate::masks::CMU_PARENTS;
use crate::{Error, Mask, Positions, Result};

#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Method {
    Linear,
    Spline,
    Pca,
    /// The spline and the PCA fill mixed with weights measured on the take itself
    /// ([`blend`]).
    Blend,
}

named_enum!(Method parse "fill method" {
    Linear => "linear",
    Spline => "spline",
    Pca => "pca",
    Blend => "blend",
});

#[derive(Clone, Debug, Default, PartialEq)]
pub struct FillOptions {
    /// Gaps longer than this many frames stay unfilled; 0 fills everything.
    pub max_gap: usize,
    /// Parent of each point, for points missing in every frame (see the module docs).
    pub parents: Option<Vec<Option<usize>>>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Filled {
    pub positions: Positions,
    /// `true` where the method wrote a value (a missing entry it filled); observed entries and
    /// gaps left open are `false`.
    pub filled: Mask,
}

/// Fills the entries of `positions` that `mask` marks missing.
pub fn fill(
    method: Method,
    positions: &Positions,
    mask: &Mask,
    opts: &FillOptions,
) -> Result<Filled> {
    fill_with(method, positions, mask, opts, &pca::PcaOptions::default())
}

/// [`fill`] with the `pca` method's own settings (ignored by the other methods), for
/// experiments; [`fill`] uses [`pca::PcaOptions::default`].
pub fn fill_with(
    method: Method,
    positions: &Positions,
    mask: &Mask,
    opts: &FillOptions,
    pca_opts: &pca::PcaOptions,
) -> Result<Filled> {
    if method == Method::Blend {
        return Ok(blend::fill(positions, mask, opts, pca_opts)?.0);
    }
    let mut work = observed_only(positions, mask)?;
    let parents = resolve_parents(positions.points, opts)?;
    match method {
        Method::Linear => interpolate(&mut work, mask, linear::fill_track),
        Method::Spline => interpolate(&mut work, mask, spline::fill_track),
        // Blend returned above.
        Method::Pca | Method::Blend => interpolate_root_relative(&mut work, mask),
    }
    fill_never_observed(&mut work, mask, parents.as_deref())?;
    if method == Method::Pca {
        pca::refine(&mut work, mask, pca_opts);
        // The refit moved the ancestors; never-observed points follow them again.
        fill_never_observed(&mut work, mask, parents.as_deref())?;
    }
    Ok(open_long_gaps(work, mask, opts.max_gap))
}

/// A copy of `positions` with every missing entry set to NaN, so that nothing downstream can
/// read what the caller left there; errors on non-finite observed values.
fn observed_only(positions: &Positions, mask: &Mask) -> Result<Positions> {
    mask.check_shape(positions)?;
    check_buffers(positions, mask)?;
    let mut out = positions.clone();
    for f in 0..positions.frames {
        for p in 0..positions.points {
            let i = (f * positions.points + p) * 3;
            if mask.observed(f, p) {
                if let Some(v) = positions.data[i..i + 3].iter().find(|v| !v.is_finite()) {
                    return Err(Error::Invalid(format!(
                        "observed value {v} at frame {f}, point {p} is not finite"
                    )));
                }
            } else {
                out.data[i..i + 3].fill(f64::NAN);
            }
        }
    }
    Ok(out)
}

/// The buffers hold what the shapes say (the fields are public, so a caller can break that).
pub(crate) fn check_buffers(positions: &Positions, mask: &Mask) -> Result<()> {
    let (frames, points) = (positions.frames, positions.points);
    if positions.data.len() != frames * points * 3 || mask.data.len() != frames * points {
        return Err(Error::Shape(format!(
            "{} values and {} mask entries for {frames} frames x {points} points",
            positions.data.len(),
            mask.data.len()
        )));
    }
    Ok(())
}

/// The parents to use for never-observed points: the caller's (checked) or the CMU ones.
fn resolve_parents(points: usize, opts: &FillOptions) -> Result<Option<Vec<Option<usize>>>> {
    let Some(parents) = &opts.parents else {
        return Ok((points == CMU_PARENTS.len()).then(|| CMU_PARENTS.to_vec()));
    };
    if parents.len() != points {
        return Err(Error::Shape(format!(
            "{} parents for {points} points",
            parents.len()
        )));
    }
    for start in 0..points {
        // Walking up from any point must end at a root within `points` steps.
        let mut at = start;
        for step in 0..=points {
            match parents[at] {
                None => break,
                Some(p) if p >= points => {
                    return Err(Error::Invalid(format!(
                        "point {at} has parent {p}, but there are {points} points"
                    )))
                }
                Some(p) => at = p,
            }
            if step == points {
                return Err(Error::Invalid(format!(
                    "the parents of point {start} form a cycle"
                )));
            }
        }
    }
    Ok(Some(parents.clone()))
}

/// Runs `fill_track` over every coordinate track of every point observed at least once.
/// `fill_track(track, observed)` writes the entries of `track` where `observed` is false.
fn interpolate(work: &mut Positions, mask: &Mask, fill_track: TrackFiller) {
    interpolate_tracks(work, mask, fill_track, 0..work.points, None);
}

type TrackFiller = fn(&mut [f64], &[bool]);

/// `pca`'s starting point: the root's track interpolated linearly, then every other point's
/// offset from the root, so that a point missing while the body travels moves with it instead
/// of staying where it was last seen (a gap at the start of a running take would otherwise
/// begin metres off and take the refits long to undo).
fn interpolate_root_relative(work: &mut Positions, mask: &Mask) {
    let (frames, points) = (work.frames, work.points);
    if points == 0 || (0..frames).all(|f| !mask.observed(f, 0)) {
        interpolate(work, mask, linear::fill_track);
        return;
    }
    interpolate_tracks(work, mask, linear::fill_track, 0..1, None);
    let root: Vec<f64> = (0..frames)
        .flat_map(|f| work.get(f, 0).to_array())
        .collect();
    interpolate_tracks(work, mask, linear::fill_track, 1..points, Some(&root));
}

/// [`interpolate`] over `points` only, of each coordinate minus `reference` (`frames × 3`)
/// when given. Only missing entries are written, so observed ones stay bit for bit.
fn interpolate_tracks(
    work: &mut Positions,
    mask: &Mask,
    fill_track: TrackFiller,
    points: std::ops::Range<usize>,
    reference: Option<&[f64]>,
) {
    let (frames, stride) = (work.frames, work.points);
    let mut observed = vec![false; frames];
    let mut track = vec![0.0; frames];
    for p in points {
        for (f, o) in observed.iter_mut().enumerate() {
            *o = mask.observed(f, p);
        }
        if observed.iter().all(|o| *o) || !observed.iter().any(|o| *o) {
            continue;
        }
        for axis in 0..3 {
            let shift = |f: usize| reference.map_or(0.0, |r| r[f * 3 + axis]);
            for (f, v) in track.iter_mut().enumerate() {
                *v = work.data[(f * stride + p) * 3 + axis] - shift(f);
            }
            fill_track(&mut track, &observed);
            for (f, v) in track.iter().enumerate() {
                if !observed[f] {
                    work.data[(f * stride + p) * 3 + axis] = *v + shift(f);
                }
            }
        }
    }
}

/// Gives each point missing in every frame the (already filled) track of its nearest ancestor
/// that is observed somewhere.
fn fill_never_observed(
    work: &mut Positions,
    mask: &Mask,
    parents: Option<&[Option<usize>]>,
) -> Result<()> {
    let (frames, points) = (work.frames, work.points);
    if frames == 0 {
        return Ok(());
    }
    let never = |p: usize| (0..frames).all(|f| !mask.observed(f, p));
    for p in 0..points {
        if !never(p) {
            continue;
        }
        let Some(parents) = parents else {
            return Err(Error::Invalid(format!(
                "point {p} is missing in every frame; filling it needs a skeleton (parents)"
            )));
        };
        let mut source = parents.get(p).copied().flatten();
        // `resolve_parents` has ruled out cycles, so this walk ends.
        while let Some(a) = source {
            if !never(a) {
                break;
            }
            source = parents.get(a).copied().flatten();
        }
        let Some(source) = source else {
            return Err(Error::Invalid(format!(
                "point {p} is missing in every frame and so is every ancestor it has"
            )));
        };
        for f in 0..frames {
            let v = work.get(f, source);
            work.set(f, p, v);
        }
    }
    Ok(())
}

/// Builds the result: gaps longer than `max_gap` (when it is not 0) go back to NaN.
fn open_long_gaps(mut work: Positions, mask: &Mask, max_gap: usize) -> Filled {
    let mut filled = Mask::all_observed(mask.frames, mask.points);
    for d in filled.data.iter_mut() {
        *d = false;
    }
    for p in 0..mask.points {
        for (first, last) in mask.gaps(p) {
            let open = max_gap > 0 && last - first + 1 > max_gap;
            for f in first..=last {
                if open {
                    work.set(f, p, glam::DVec3::NAN);
                } else {
                    filled.set(f, p, true);
                }
            }
        }
    }
    Filled {
        positions: work,
        filled,
    }
}

/// Extends a track's first and last observed values over the frames before and after them
/// (the interpolators' edge policy). Returns the first and last observed frame, or `None` when
/// nothing is observed.
pub(crate) fn hold_edges(track: &mut [f64], observed: &[bool]) -> Option<(usize, usize)> {
    let first = observed.iter().position(|o| *o)?;
    let last = observed.iter().rposition(|o| *o)?;
    let (head, tail) = (track[first], track[last]);
    track[..first].fill(head);
    track[last + 1..].fill(tail);
    Some((first, last))
}
