//! Low-rank reconstruction of missing points from the rest of the body, in the manner of
//! Gløersen & Federolf, "Predicting Missing Marker Trajectories in Human Motion Data Using
//! Marker Intercorrelations", PLoS ONE 11(3): e0152616 (2016).
//!
//! As in the paper, every frame is one vector of all point coordinates, a principal component
//! analysis of those vectors captures how the points move together, and a frame's missing
//! coordinates are read off the components that its observed coordinates determine. Several
//! points may be missing in the same frame. Where we depart from the paper:
//! - Posture, not position: the PCA is of centroid-relative frames, and each frame's solve has
//!   its own free translation, so the root may be missing like any other point and a clip
//!   that travels across the room does not spend components on the path.
//! - The components come from every frame, gaps included, by iterating (an EM-style
//!   imputation): start from an interpolation (the root's track linearly, every other point's
//!   offset from the root linearly, edges held; see `fill.rs`), fit the PCA, re-estimate the
//!   missing coordinates, refit, until nothing moves by more than [`PcaOptions::tolerance`]
//!   or [`PcaOptions::max_iterations`] refits are done. The paper fits on complete frames
//!   only, of which protocol A's 50% setting leaves almost none.
//! - The components are the leading eigenvectors of the covariance, found by subspace
//!   iteration warm-started from the previous refit with a Rayleigh–Ritz step (a small Jacobi
//!   eigen-solve), rather than a full eigen-decomposition per refit.
//! - A frame's component scores are a regularised least-squares fit to its observed
//!   coordinates: each kept component `i` with variance `λ_i` gets the ridge `s·σ²/λ_i`, `σ²`
//!   the mean variance of the discarded components (with `s` = 1 this is the conditional mean
//!   of probabilistic PCA; [`PcaOptions::ridge_scale`] strengthens it). With few points
//!   observed, as in protocol C's dense case, or few frames to learn from, this keeps the fit
//!   from amplifying small components.
//! - The number of components is the smallest that explains [`PcaOptions::variance`] of the
//!   posture variance (the paper also keeps a fixed fraction), at most
//!   [`PcaOptions::max_components`].
//! - [`PcaOptions::blend_boundaries`]: the reconstruction of each gap is shifted by the model's
//!   error on the observed frames beside it (measured with the gap's own missing pattern),
//!   interpolated across the gap, so that the filled track meets the observed one. The paper
//!   has no such step.
//! - Distance weighting ([`PcaOptions::distance_weighting`]): as the paper favours markers near
//!   the missing one, each frame's fit weights its observed points by a Gaussian of their
//!   distance (in the mean posture) to the nearest missing point, with a floor so that far
//!   points still pin the translation. The paper weights the data before its PCA; we weight
//!   the per-frame fit, which lets every missing pattern have its own weights.
//!
//! The defaults were chosen on validation clips only (listed at [`PcaOptions::default`]),
//! never on the test clips of PROTOCOL.md.

use ndarray::Array2;
use rayon::prelude::*;

use crate::linalg::{cholesky, cholesky_solve};
use crate::masks::Rng;
use crate::{Mask, Positions};

/// Pivots at or below this make a frame's normal equations count as singular.
const PIVOT_FLOOR: f64 = 1e-12;
/// Gap frames per parallel task of a refit's solves (each task factors its own first frame's
/// normal equations again, so a task should span several changes of the missing pattern).
const ROWS_PER_TASK: usize = 256;
/// The covariance is summed over at most this many blocks of frames (one partial matrix
/// each), of at least this many frames.
const MAX_BLOCKS: usize = 16;
const FRAMES_PER_BLOCK: usize = 512;

#[derive(Clone, Debug, PartialEq)]
pub struct PcaOptions {
    /// Fraction of the posture variance that the kept components explain.
    pub variance: f64,
    /// Most refits of the components.
    pub max_iterations: usize,
    /// Stop once no missing coordinate moves by more than this (metres) in one refit.
    pub tolerance: f64,
    /// Shift each gap's reconstruction to meet the observed samples either side of it.
    pub blend_boundaries: bool,
    /// Observed frames each side of a gap whose model error is interpolated (by the cubic
    /// spline) across it; 1 interpolates linearly between the two neighbours.
    pub blend_context: usize,
    /// Gaps longer than this blend linearly whatever `blend_context` says: over a long gap a
    /// spline through the error carries its slope too far.
    pub blend_context_max_gap: usize,
    /// Multiplies the ridge `σ²/λ_i` on the component scores.
    pub ridge_scale: f64,
    /// At most this many components, whatever `variance` asks for (the cost of a refit grows
    /// with their square; real postures rarely need more than 20).
    pub max_components: usize,
    /// Length `ℓ` (metres) of the weighting of a frame's observed points by their distance `d`
    /// to the nearest missing one in the mean posture, `max(exp(−(d/ℓ)²), 0.05)`, as the
    /// paper weights markers near the missing one; 0 weighs every point alike.
    pub distance_weighting: f64,
}

impl Default for PcaOptions {
    /// Chosen on 12 validation clips (01_01, 02_04, 05_02, 09_01, 13_30, 14_05, 16_01, 29_01,
    /// 49_02, 86_01, 127_05, 135_02; none of PROTOCOL.md's test clips) by the sum of RMSE
    /// over every protocol setting.
    fn default() -> Self {
        PcaOptions {
            variance: 0.998,
            max_iterations: 50,
            tolerance: 1e-4,
            blend_boundaries: true,
            blend_context: 2,
            blend_context_max_gap: 60,
            ridge_scale: 30.0,
            max_components: 30,
            distance_weighting: 0.3,
        }
    }
}

/// One frame that has something to reconstruct: which coordinates are missing.
struct GapFrame {
    frame: usize,
    missing: Vec<usize>,
}

/// The fitted model: `x_c = t_axis(c) + mean_c + Σ_i basis[c][i] z_i` per frame.
struct Model {
    dim: usize,
    k: usize,
    mean: Vec<f64>,
    /// `dim × k`, row-major.
    basis: Vec<f64>,
    /// The ridge `s·σ²/λ_i` per kept component.
    ridge: Vec<f64>,
    /// `Σ_points basis[(point, axis)][i]`, `3 × k`: the components' net translation (zero in
    /// exact arithmetic, kept so the normal equations are exact).
    drift: Vec<f64>,
    /// [`PcaOptions::distance_weighting`].
    weight_length: f64,
    /// Per point `p`, the lower triangle of `Σ_axis v vᵀ` (`n × n`, `n = 3 + k`, row-major),
    /// `v = [e_axis; basis[3p + axis]]`: the point's term of the normal equations, so that
    /// the weighted equations of a missing pattern are a weighted sum of these.
    gram: Vec<f64>,
}

impl Model {
    /// `dim × n`: row `c` is `[e_axis(c); basis[c]]`, what a solution `[t; z]` is multiplied
    /// by to give coordinate `c` (less the mean).
    fn lift(&self) -> Array2<f64> {
        let (dim, k) = (self.dim, self.k);
        let mut lift = Array2::zeros((dim, 3 + k));
        for (c, mut row) in lift.rows_mut().into_iter().enumerate() {
            row[c % 3] = 1.0;
            for (o, b) in row.iter_mut().skip(3).zip(&self.basis[c * k..(c + 1) * k]) {
                *o = *b;
            }
        }
        lift
    }

    fn grams(dim: usize, k: usize, basis: &[f64]) -> Vec<f64> {
        let n = 3 + k;
        let mut gram = vec![0.0; (dim / 3) * n * n];
        let mut v = vec![0.0; n];
        for c in 0..dim {
            let g = &mut gram[(c / 3) * n * n..(c / 3 + 1) * n * n];
            v.fill(0.0);
            v[c % 3] = 1.0;
            v[3..].copy_from_slice(&basis[c * k..(c + 1) * k]);
            for i in 0..n {
                for (o, vj) in g[i * n..i * n + i + 1].iter_mut().zip(&v) {
                    *o += v[i] * vj;
                }
            }
        }
        gram
    }
}

/// Replaces the missing entries of `work` (which must be finite everywhere: the caller
/// initialises the gaps) by their low-rank reconstruction. Observed entries are not written.
///
/// Points missing in every frame are left out of the model: they hold nothing to learn from,
/// and kept in they would make every frame a gap to solve and slow the refits' convergence
/// (the add-on benchmark's rig, which has no bone for 10 of the model's 31 joints, took all
/// 50 refits and 1.9 s, against 0.3 s without them). The caller places them on their
/// ancestors afterwards.
pub(crate) fn refine(work: &mut Positions, mask: &Mask, opts: &PcaOptions) {
    let (frames, points) = (work.frames, work.points);
    if (0..points).all(|p| (0..frames).any(|f| mask.observed(f, p))) {
        return refine_seen(work, mask, opts);
    }
    let (seen, mut sub, sub_mask) = crate::positions::seen_points(work, mask);
    refine_seen(&mut sub, &sub_mask, opts);
    for f in 0..frames {
        for (q, p) in seen.iter().enumerate() {
            if !mask.observed(f, *p) {
                work.set(f, *p, sub.get(f, q));
            }
        }
    }
}

/// [`refine`] on points each observed somewhere.
fn refine_seen(work: &mut Positions, mask: &Mask, opts: &PcaOptions) {
    let (frames, points) = (work.frames, work.points);
    let dim = 3 * points;
    if frames < 2 || points < 2 || work.data.iter().any(|v| !v.is_finite()) {
        return;
    }
    let rows: Vec<GapFrame> = (0..frames)
        .filter_map(|f| {
            let observed = (0..points).filter(|p| mask.observed(f, *p)).count();
            // A frame with nothing observed has nothing to fit; it keeps its interpolation.
            if observed == points || observed == 0 {
                return None;
            }
            let missing = (0..dim).filter(|c| !mask.observed(f, c / 3)).collect();
            Some(GapFrame { frame: f, missing })
        })
        .collect();
    if rows.is_empty() {
        return;
    }
    let mut subspace = Subspace::new(dim);
    let mut model = None;
    for _ in 0..opts.max_iterations.max(1) {
        let m = fit(work, &mut subspace, opts);
        // Each row's solve reads only its own frame's observed coordinates, so the rows are
        // solved in parallel against this refit and written back afterwards, in order.
        let lift = m.lift();
        let solved: Vec<Vec<Option<Vec<f64>>>> = rows
            .par_chunks(ROWS_PER_TASK)
            .map(|chunk| solve_rows(&m, &lift, work, chunk))
            .collect();
        let mut change = 0.0f64;
        for (row, values) in rows.iter().zip(solved.into_iter().flatten()) {
            let Some(values) = values else { continue };
            let frame = work.frame_mut(row.frame);
            for (c, v) in row.missing.iter().zip(values) {
                change = change.max((v - frame[*c]).abs());
                frame[*c] = v;
            }
        }
        model = Some(m);
        if change < opts.tolerance {
            break;
        }
    }
    if let (true, Some(m)) = (opts.blend_boundaries, model) {
        blend_boundaries(work, mask, &m, opts);
    }
}

fn identity(n: usize) -> Vec<f64> {
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    v
}

/// An orthonormal basis (`dim × width`, row-major) of the leading eigenvectors' span, kept
/// from one refit to the next so that each refit needs only a couple of power steps.
struct Subspace {
    dim: usize,
    width: usize,
    q: Vec<f64>,
    rng: Rng,
    /// Power steps to take at the next fit: many for a fresh basis, few once it has settled.
    steps: usize,
}

impl Subspace {
    /// Columns to start with: mocap postures need 5 to 20 components for 99% of the variance.
    const START_WIDTH: usize = 24;
    const FRESH_STEPS: usize = 12;
    const WARM_STEPS: usize = 2;

    fn new(dim: usize) -> Self {
        // A fixed seed: the fill must be deterministic.
        let mut s = Subspace {
            dim,
            width: 0,
            q: Vec::new(),
            rng: Rng::new(0x6d61_625f_7063_6131),
            steps: Self::FRESH_STEPS,
        };
        s.widen(Self::START_WIDTH.min(dim));
        s
    }

    /// Adds random columns up to `width` and re-orthonormalises.
    fn widen(&mut self, width: usize) {
        let (dim, old) = (self.dim, self.width);
        let mut q = vec![0.0; dim * width];
        for r in 0..dim {
            for c in 0..width {
                q[r * width + c] = if c < old {
                    self.q[r * old + c]
                } else {
                    self.rng.next_f64() - 0.5
                };
            }
        }
        self.q = q;
        self.width = width;
        self.orthonormalise();
        self.steps = Self::FRESH_STEPS;
    }

    /// Modified Gram–Schmidt on the columns; a column that collapses is replaced by a random
    /// one (the span it lost carried no variance).
    fn orthonormalise(&mut self) {
        let (dim, w) = (self.dim, self.width);
        for c in 0..w {
            for attempt in 0..4 {
                for prev in 0..c {
                    let dot: f64 = (0..dim)
                        .map(|r| self.q[r * w + c] * self.q[r * w + prev])
                        .sum();
                    for r in 0..dim {
                        self.q[r * w + c] -= dot * self.q[r * w + prev];
                    }
                }
                let norm = (0..dim)
                    .map(|r| self.q[r * w + c].powi(2))
                    .sum::<f64>()
                    .sqrt();
                if norm > 1e-10 || attempt == 3 {
                    let inv = if norm > 0.0 { 1.0 / norm } else { 0.0 };
                    for r in 0..dim {
                        self.q[r * w + c] *= inv;
                    }
                    break;
                }
                for r in 0..dim {
                    self.q[r * w + c] = self.rng.next_f64() - 0.5;
                }
            }
        }
    }

    /// `C Q` for the symmetric `dim × dim` matrix `c`.
    fn times(&self, c: &[f64]) -> Vec<f64> {
        let (dim, w) = (self.dim, self.width);
        let mut out = vec![0.0; dim * w];
        for i in 0..dim {
            let o = &mut out[i * w..(i + 1) * w];
            for l in 0..dim {
                let cil = c[i * dim + l];
                if cil == 0.0 {
                    continue;
                }
                for (x, ql) in o.iter_mut().zip(&self.q[l * w..(l + 1) * w]) {
                    *x += cil * ql;
                }
            }
        }
        out
    }
}

/// Fits the model to the current `work`: the leading principal components of its
/// centroid-relative frames, by subspace iteration on their covariance with a Rayleigh–Ritz
/// step (Jacobi on the small projected matrix).
fn fit(work: &Positions, subspace: &mut Subspace, opts: &PcaOptions) -> Model {
    let (variance, ridge_scale) = (opts.variance, opts.ridge_scale);
    let max_components = opts.max_components.max(1);
    let (frames, points) = (work.frames, work.points);
    let dim = 3 * points;
    let mut centred = vec![0.0; frames * dim];
    for f in 0..frames {
        let x = work.frame(f);
        let mut c = [0.0; 3];
        for p in 0..points {
            for a in 0..3 {
                c[a] += x[3 * p + a];
            }
        }
        for v in c.iter_mut() {
            *v /= points as f64;
        }
        let row = &mut centred[f * dim..(f + 1) * dim];
        for (i, v) in row.iter_mut().enumerate() {
            *v = x[i] - c[i % 3];
        }
    }
    let mut mean = vec![0.0; dim];
    for row in centred.chunks_exact(dim) {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += v;
        }
    }
    for m in mean.iter_mut() {
        *m /= frames as f64;
    }
    for row in centred.chunks_exact_mut(dim) {
        for (v, m) in row.iter_mut().zip(&mean) {
            *v -= m;
        }
    }
    // The upper triangle of the scatter matrix, summed over a fixed number of blocks of
    // frames in parallel and then in block order, so the result does not depend on how many
    // threads there are.
    let blocks = frames.div_ceil(FRAMES_PER_BLOCK).clamp(1, MAX_BLOCKS);
    let per_block = frames.div_ceil(blocks).max(1);
    let partial: Vec<Vec<f64>> = centred
        .par_chunks(per_block * dim)
        .map(|block| scatter(block, dim))
        .collect();
    let mut cov = vec![0.0; dim * dim];
    for part in &partial {
        for (c, v) in cov.iter_mut().zip(part) {
            *c += v;
        }
    }
    for i in 0..dim {
        for j in i..dim {
            let v = cov[i * dim + j] / frames as f64;
            cov[i * dim + j] = v;
            cov[j * dim + i] = v;
        }
    }
    let total: f64 = (0..dim).map(|i| cov[i * dim + i]).sum();

    loop {
        for _ in 0..subspace.steps {
            subspace.q = subspace.times(&cov);
            subspace.orthonormalise();
        }
        subspace.steps = Subspace::WARM_STEPS;
        // Rayleigh–Ritz: diagonalise Qᵀ C Q and rotate Q with it.
        let w = subspace.width;
        let cq = subspace.times(&cov);
        let mut small = vec![0.0; w * w];
        for r in 0..dim {
            for i in 0..w {
                let qi = subspace.q[r * w + i];
                for j in 0..w {
                    small[i * w + j] += qi * cq[r * w + j];
                }
            }
        }
        let mut rot = identity(w);
        jacobi(&mut small, &mut rot, w);
        let mut order: Vec<usize> = (0..w).collect();
        let eigen = |i: usize| small[i * w + i].max(0.0);
        order.sort_by(|a, b| eigen(*b).total_cmp(&eigen(*a)));
        let mut q = vec![0.0; dim * w];
        for r in 0..dim {
            for (c, col) in order.iter().enumerate() {
                q[r * w + c] = (0..w)
                    .map(|l| subspace.q[r * w + l] * rot[l * w + col])
                    .sum();
            }
        }
        subspace.q = q;
        let values: Vec<f64> = order.iter().map(|i| eigen(*i)).collect();

        let mut k = 0;
        let mut explained = 0.0;
        while k < w.min(max_components) && (explained < variance * total || k == 0) {
            explained += values[k];
            k += 1;
        }
        // Too narrow to hold the variance asked for, or to keep a margin of columns beyond
        // the last one kept (power steps converge slowly at the edge): widen, iterate again.
        let short = explained < variance * total && k < max_components;
        if (short || k + 4 > w) && w < dim {
            subspace.widen((2 * w).min(dim));
            continue;
        }
        // Centring removes three directions (the translations), whose eigenvalues are zero;
        // they are not noise and stay out of σ².
        let discarded = dim.saturating_sub(3 + k).max(1);
        let sigma2 = ((total - explained).max(0.0) / discarded as f64).max(1e-12);
        let kept: Vec<usize> = (0..k).filter(|i| values[*i] > 1e-15).collect();
        let k = kept.len();
        let mut basis = vec![0.0; dim * k];
        for r in 0..dim {
            for (i, col) in kept.iter().enumerate() {
                basis[r * k + i] = subspace.q[r * w + col];
            }
        }
        let ridge = kept
            .iter()
            .map(|i| ridge_scale * sigma2 / values[*i])
            .collect();
        let mut drift = vec![0.0; 3 * k];
        for c in 0..dim {
            for i in 0..k {
                drift[(c % 3) * k + i] += basis[c * k + i];
            }
        }
        let gram = Model::grams(dim, k, &basis);
        return Model {
            dim,
            k,
            mean,
            basis,
            ridge,
            drift,
            weight_length: opts.distance_weighting,
            gram,
        };
    }
}

/// The upper triangle (row-major `dim × dim`; below it whatever the product gives) of
/// `Σ xxᵀ` over the rows of `rows` (each `dim` long), as one matrix product.
fn scatter(rows: &[f64], dim: usize) -> Vec<f64> {
    let x = ndarray::ArrayView2::from_shape((rows.len() / dim, dim), rows)
        .expect("whole rows of dim values");
    x.t().dot(&x).into_raw_vec_and_offset().0
}

/// Cyclic Jacobi eigenvalue iteration on the symmetric `n × n` matrix `a` (row-major): on
/// return `a` is diagonal up to rounding (its diagonal the eigenvalues) and every rotation has
/// been applied to the columns of `v` too, so `v_out = v_in · J` holds the eigenvectors of
/// `v_in · a_in · v_inᵀ`.
pub(crate) fn jacobi(a: &mut [f64], v: &mut [f64], n: usize) {
    const MAX_SWEEPS: usize = 60;
    let scale: f64 = (0..n).map(|i| a[i * n + i].abs()).sum::<f64>() / n.max(1) as f64;
    // Off-diagonal entries below this are rounding noise of the covariance; rotating them
    // would only churn the near-null space (centring alone leaves three zero eigenvalues).
    let negligible = 1e-15 * scale;
    for _ in 0..MAX_SWEEPS {
        let mut rotated = false;
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() <= negligible {
                    continue;
                }
                rotated = true;
                let app = a[p * n + p];
                let aqq = a[q * n + q];
                let theta = (aqq - app) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let akp = a[k * n + p];
                    let akq = a[k * n + q];
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let apk = a[p * n + k];
                    let aqk = a[q * n + k];
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                a[p * n + q] = 0.0;
                a[q * n + p] = 0.0;
                for k in 0..n {
                    let vkp = v[k * n + p];
                    let vkq = v[k * n + q];
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
        if !rotated {
            return;
        }
    }
}

/// The Cholesky factor of one missing pattern's normal equations (frames that share a pattern,
/// as the frames of a protocol A block or of a long gap do, share it).
struct Factor {
    n: usize,
    lower: Vec<f64>,
    is_missing: Vec<bool>,
    /// Per coordinate, its weight in the fit (see [`PcaOptions::distance_weighting`]).
    weight: Vec<f64>,
}

/// The factors of the missing patterns one parallel task meets, by index: a take's patterns
/// recur (the frames of one gap share theirs, and so do the points of a limb hidden
/// together). A task holds at most [`ROWS_PER_TASK`] rows, so at most that many factors are
/// kept.
struct Factors<'m> {
    model: &'m Model,
    /// Per pattern met, in order: its coordinates and its factor (`None`: singular).
    met: Vec<(Vec<usize>, Option<Factor>)>,
    index: std::collections::HashMap<Vec<usize>, usize>,
}

impl<'m> Factors<'m> {
    fn new(model: &'m Model) -> Self {
        Factors {
            model,
            met: Vec::new(),
            index: std::collections::HashMap::new(),
        }
    }

    /// The index of `missing`'s factor, made when first met. The pattern asked for last is
    /// checked first: consecutive rows mostly share theirs.
    fn index(&mut self, missing: &[usize]) -> usize {
        if let Some(last) = self.met.len().checked_sub(1) {
            if self.met[last].0 == missing {
                return last;
            }
        }
        if let Some(i) = self.index.get(missing) {
            return *i;
        }
        let i = self.met.len();
        self.met
            .push((missing.to_vec(), factor(self.model, missing)));
        self.index.insert(missing.to_vec(), i);
        i
    }

    /// The factor at `i` (from [`Factors::index`]), `None` when its equations are singular.
    fn get(&self, i: usize) -> Option<&Factor> {
        self.met[i].1.as_ref()
    }
}

/// Factors the normal equations of the fit of `[t; z]` to a frame's coordinates other than
/// `missing`. `None` when they are singular (nothing observed).
fn factor(model: &Model, missing: &[usize]) -> Option<Factor> {
    let (k, dim) = (model.k, model.dim);
    let n = 3 + k;
    let mut a = vec![0.0; n * n];
    let mut is_missing = vec![false; dim];
    for c in missing {
        is_missing[*c] = true;
    }
    if model.weight_length <= 0.0 {
        // Normal equations over every coordinate, then the missing ones taken out.
        let points = (dim / 3) as f64;
        for axis in 0..3 {
            a[axis * n + axis] = points;
            for i in 0..k {
                let d = model.drift[axis * k + i];
                a[axis * n + 3 + i] = d;
                a[(3 + i) * n + axis] = d;
            }
        }
        for i in 0..k {
            a[(3 + i) * n + 3 + i] = 1.0 + model.ridge[i];
        }
        for c in missing {
            let axis = c % 3;
            let row = &model.basis[c * k..(c + 1) * k];
            a[axis * n + axis] -= 1.0;
            for i in 0..k {
                a[axis * n + 3 + i] -= row[i];
                a[(3 + i) * n + axis] -= row[i];
                let out = &mut a[(3 + i) * n + 3..(3 + i) * n + 3 + k];
                for (o, r) in out.iter_mut().zip(row) {
                    *o -= row[i] * r;
                }
            }
        }
    }
    let mut weight = vec![1.0; dim];
    if model.weight_length > 0.0 {
        weigh_by_distance(model, &is_missing, &mut weight);
        // The weights change every term, so the equations are summed afresh: the lower
        // triangle (all the factorisation reads), a weighted sum of the observed points' own
        // terms.
        for i in 0..k {
            a[(3 + i) * n + 3 + i] = model.ridge[i];
        }
        for p in 0..dim / 3 {
            let coords = 3 * p..3 * p + 3;
            if coords.clone().all(|c| is_missing[c]) {
                continue;
            }
            if coords.clone().any(|c| is_missing[c]) {
                // Part of the point missing: its observed coordinates one by one.
                for c in coords.filter(|c| !is_missing[*c]) {
                    let (w, axis) = (weight[c], c % 3);
                    let row = &model.basis[c * k..(c + 1) * k];
                    a[axis * n + axis] += w;
                    for i in 0..k {
                        a[(3 + i) * n + axis] += w * row[i];
                        let out = &mut a[(3 + i) * n + 3..(3 + i) * n + 4 + i];
                        for (o, r) in out.iter_mut().zip(row) {
                            *o += w * row[i] * r;
                        }
                    }
                }
                continue;
            }
            let w = weight[3 * p];
            let g = &model.gram[p * n * n..(p + 1) * n * n];
            for i in 0..n {
                let (o, g) = (&mut a[i * n..i * n + i + 1], &g[i * n..i * n + i + 1]);
                for (o, g) in o.iter_mut().zip(g) {
                    *o += w * g;
                }
            }
        }
    }
    cholesky(&mut a, n, PIVOT_FLOOR)?;
    Some(Factor {
        n,
        lower: a,
        is_missing,
        weight,
    })
}

/// Sets each observed point's weight from its distance, in the model's mean posture, to the
/// nearest missing point.
fn weigh_by_distance(model: &Model, is_missing: &[bool], weight: &mut [f64]) {
    let points = model.dim / 3;
    let at = |p: usize| {
        glam::DVec3::new(
            model.mean[3 * p],
            model.mean[3 * p + 1],
            model.mean[3 * p + 2],
        )
    };
    let missing: Vec<usize> = (0..points).filter(|p| is_missing[3 * p]).collect();
    for p in 0..points {
        let d = missing
            .iter()
            .map(|q| at(p).distance(at(*q)))
            .fold(f64::INFINITY, f64::min);
        let w = (-(d / model.weight_length).powi(2)).exp().max(0.05);
        weight[3 * p..3 * p + 3].fill(w);
    }
}

/// [`solve`] for the rows of one task, their products batched: the right-hand sides of every
/// row as one product of the rows' weighted, centred coordinates with `lift`, and the
/// reconstructions as one product of the solutions with `liftᵀ`. Rows whose equations are
/// singular get `None`.
fn solve_rows(
    model: &Model,
    lift: &Array2<f64>,
    work: &Positions,
    rows: &[GapFrame],
) -> Vec<Option<Vec<f64>>> {
    let (dim, n) = (model.dim, 3 + model.k);
    let mut factors = Factors::new(model);
    let of_row: Vec<usize> = rows.iter().map(|r| factors.index(&r.missing)).collect();
    let mut y = Array2::<f64>::zeros((rows.len(), dim));
    for ((row, &i), mut out) in rows.iter().zip(&of_row).zip(y.rows_mut()) {
        let Some(fac) = factors.get(i) else { continue };
        let frame = work.frame(row.frame);
        for (c, o) in out.iter_mut().enumerate() {
            if !fac.is_missing[c] {
                *o = (frame[c] - model.mean[c]) * fac.weight[c];
            }
        }
    }
    let mut b = y.dot(lift);
    for (&i, mut rhs) in of_row.iter().zip(b.rows_mut()) {
        if let (Some(fac), Some(rhs)) = (factors.get(i), rhs.as_slice_mut()) {
            cholesky_solve(&fac.lower, rhs, n);
        }
    }
    let predicted = b.dot(&lift.t());
    rows.iter()
        .zip(&of_row)
        .zip(predicted.rows())
        .map(|((row, &i), p)| {
            factors.get(i)?;
            Some(row.missing.iter().map(|c| model.mean[*c] + p[*c]).collect())
        })
        .collect()
}

/// The model's values for the coordinates `missing` of one frame, fitted to the frame's other
/// coordinates (`frame` holds all of them; only the others are read).
fn solve(model: &Model, factor: &Factor, frame: &[f64], missing: &[usize]) -> Vec<f64> {
    let k = model.k;
    let basis = |c: usize| &model.basis[c * k..(c + 1) * k];
    let mut b = vec![0.0; factor.n];
    for (c, x) in frame.iter().enumerate() {
        if factor.is_missing[c] {
            continue;
        }
        let y = (x - model.mean[c]) * factor.weight[c];
        b[c % 3] += y;
        for (bi, r) in b[3..].iter_mut().zip(basis(c)) {
            *bi += r * y;
        }
    }
    cholesky_solve(&factor.lower, &mut b, factor.n);
    missing
        .iter()
        .map(|c| {
            let z: f64 = basis(*c).iter().zip(&b[3..]).map(|(r, z)| r * z).sum();
            model.mean[*c] + b[c % 3] + z
        })
        .collect()
}

/// See [`PcaOptions::blend_boundaries`]. The model's error is measured on the observed frames
/// beside the gap with the missing pattern of the gap's own first (or last) frame, since how
/// well the model does depends mostly on what it is missing.
fn blend_boundaries(work: &mut Positions, mask: &Mask, model: &Model, opts: &PcaOptions) {
    let (frames, points) = (work.frames, work.points);
    // Every gap with observed frames beside it: (point, first, last, lo, hi).
    let mut gaps = Vec::new();
    for p in 0..points {
        for (first, last) in mask.gaps(p) {
            let context = if last + 1 - first <= opts.blend_context_max_gap {
                opts.blend_context.max(1)
            } else {
                1
            };
            let lo = first.saturating_sub(context);
            let hi = (last + context).min(frames - 1);
            if (lo..=hi).any(|f| mask.observed(f, p)) {
                gaps.push((p, first, last, lo, hi));
            }
        }
    }
    // The model's error at each observed frame beside a gap, with the missing pattern of the
    // gap's own first (or last) frame. Each solve reads only coordinates observed in its frame,
    // which no correction below writes, so they run in parallel and in any order; sorted by
    // frame, the points of a limb hidden together come one after another and share factors.
    let mut probes = Vec::new();
    for (g, &(p, first, last, lo, hi)) in gaps.iter().enumerate() {
        for f in (lo..=hi).filter(|f| mask.observed(*f, p)) {
            let like = if f < first { first } else { last };
            probes.push((f, like, p, g));
        }
    }
    probes.sort_unstable();
    let errors: Vec<Option<[f64; 3]>> = probes
        .par_chunks(ROWS_PER_TASK)
        .flat_map_iter(|chunk| {
            let mut factors = Factors::new(model);
            let mut missing = Vec::new();
            let positions = &*work;
            chunk
                .iter()
                .map(|&(f, like, p, _)| {
                    missing.clear();
                    missing.extend(
                        (0..3 * points)
                            .filter(|c| !mask.observed(like, c / 3) || !mask.observed(f, c / 3)),
                    );
                    let i = factors.index(&missing);
                    let fac = factors.get(i)?;
                    let predicted = solve(model, fac, positions.frame(f), &missing);
                    let mut e = [0.0; 3];
                    for (c, v) in missing.iter().zip(predicted) {
                        if c / 3 == p {
                            e[c % 3] = positions.frame(f)[*c] - v;
                        }
                    }
                    Some(e)
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let mut residual: Vec<[Vec<f64>; 3]> = gaps
        .iter()
        .map(|&(_, _, _, lo, hi)| std::array::from_fn(|_| vec![0.0; hi + 1 - lo]))
        .collect();
    for (&(f, _, _, g), e) in probes.iter().zip(errors) {
        if let Some(e) = e {
            let lo = gaps[g].3;
            for axis in 0..3 {
                residual[g][axis][f - lo] = e[axis];
            }
        }
    }
    for (&(p, first, last, lo, hi), r) in gaps.iter().zip(residual.iter_mut()) {
        let known: Vec<bool> = (lo..=hi).map(|f| mask.observed(f, p)).collect();
        for (axis, r) in r.iter_mut().enumerate() {
            super::spline::fill_track(r, &known);
            for f in first..=last {
                work.frame_mut(f)[3 * p + axis] += r[f - lo];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobi_diagonalises_a_symmetric_matrix() {
        let n = 4;
        let m = [
            4.0, 1.0, -2.0, 0.5, //
            1.0, 3.0, 0.0, 1.5, //
            -2.0, 0.0, 5.0, -1.0, //
            0.5, 1.5, -1.0, 2.0,
        ];
        let mut a = m.to_vec();
        let mut v = identity(n);
        jacobi(&mut a, &mut v, n);
        for col in 0..n {
            let lambda = a[col * n + col];
            for i in 0..n {
                let mv: f64 = (0..n).map(|j| m[i * n + j] * v[j * n + col]).sum();
                assert!((mv - lambda * v[i * n + col]).abs() < 1e-12);
            }
        }
        let trace: f64 = (0..n).map(|i| a[i * n + i]).sum();
        assert!((trace - 14.0).abs() < 1e-12);
    }
}
