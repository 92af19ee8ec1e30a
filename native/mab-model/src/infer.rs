//! Filling a clip of any length (1 to millions of frames) with a trained network.
//!
//! 1. Checks: the point count is the model's, observed entries are finite, something is
//!    observed. Values under the mask are never read.
//! 2. When the clip's rate differs from the model's, positions and mask are resampled
//!    linearly to the model's rate (an in-between sample is observed only when both of its
//!    neighbours are), filled there, and the result is resampled back.
//! 3. The clip's preprocessing (height scale, facing frames from the observed entries: see
//!    [`crate::preprocess`]) is computed once for the whole clip.
//! 4. Windows of `window` frames start every `hop` frames (default ¾ of a window), the last
//!    one flush with the clip's end; a clip shorter than a window is padded by repeating its
//!    last frame (values and mask), and the padding's output is dropped. Windows go through
//!    the network in batches of at most `max_batch` windows, so the working memory is that of
//!    one batch whatever the clip's length: beyond the output itself, the clip costs only its
//!    per-frame transform and one weight per frame. A window with nothing missing is not run:
//!    none of its output would be used. When windows overlap, the frames they share go
//!    through the network's per-frame layers once ([`Mab::forward_frames`]).
//! 5. Each window's output is mapped back to world positions and accumulated with a raised-
//!    cosine cross-fade over the overlaps (weights normalised per frame, so a frame covered by
//!    one window takes that window's value).
//! 6. Observed entries are copied from the input, bit for bit.

use candle_core::{Device, Tensor};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::modelfile::{self, ModelFile};
use crate::network::{DropoutRng, Mab};
use crate::preprocess::{
    check_arrays, clip_transform, decode_point, ClipTransform, Encoder, Layout, Normalisation,
    PriorFills,
};
use mab_motion::{Mask, Positions};

/// A network with everything inference needs.
pub struct LoadedModel {
    pub config: Config,
    pub joints: Vec<String>,
    pub parents: Vec<Option<usize>>,
    pub normalisation: Normalisation,
    pub layout: Layout,
    pub mab: Mab,
}

impl LoadedModel {
    /// Checks that the parts fit: joints, parents, normalisation and config agree.
    pub fn new(
        config: Config,
        joints: Vec<String>,
        parents: Vec<Option<usize>>,
        normalisation: &serde_json::Value,
        mab: Mab,
    ) -> Result<LoadedModel> {
        config.validate()?;
        if joints.len() != config.points || parents.len() != config.points {
            return Err(Error::ModelFile(format!(
                "{} joint names and {} parents for a model of {} points",
                joints.len(),
                parents.len(),
                config.points
            )));
        }
        if config.coords != 3 {
            return Err(Error::ModelFile(format!(
                "the model has {} coordinates per point; positions have 3",
                config.coords
            )));
        }
        let normalisation =
            Normalisation::from_json(normalisation).map_err(|e| Error::ModelFile(e.to_string()))?;
        if normalisation.stacked.len() != config.stacked {
            return Err(Error::ModelFile(format!(
                "the network takes {} stacked fills, its normalisation names {} ({:?})",
                config.stacked,
                normalisation.stacked.len(),
                normalisation.stacked
            )));
        }
        let layout = normalisation
            .layout(&joints, &parents)
            .map_err(|e| Error::ModelFile(e.to_string()))?;
        Ok(LoadedModel {
            config,
            joints,
            parents,
            normalisation,
            layout,
            mab,
        })
    }
}

impl LoadedModel {
    /// From a model file's parts (as [`crate::modelfile::load`] returns them).
    pub fn from_parts(file: ModelFile, mab: Mab) -> Result<LoadedModel> {
        LoadedModel::new(
            file.config,
            file.joints,
            file.parents,
            &file.normalisation,
            mab,
        )
    }

    /// Reads a model file.
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<LoadedModel> {
        let (file, mab, _) = modelfile::load(path)?;
        LoadedModel::from_parts(file, mab)
    }

    /// Reads a model from bytes (an embedded model, a buffer from a caller).
    pub fn from_bytes(bytes: &[u8]) -> Result<LoadedModel> {
        let (file, mab, _) = modelfile::load_bytes(bytes)?;
        LoadedModel::from_parts(file, mab)
    }
}

/// How windows are cut and batched.
#[derive(Clone, Debug, PartialEq)]
pub struct InferOptions {
    /// Frames between window starts (default: ¾ of the window, at least 1).
    pub hop: Option<usize>,
    /// Windows per network call.
    pub max_batch: usize,
    /// Run every window through the network, also those with nothing missing, whose output
    /// is not used (the fill is the same bit for bit; for tests and timings).
    pub every_window: bool,
    /// Project the filled points onto the take's bone lengths, measured on its observed
    /// frames, after the network ([`mab_motion::fill::bones`]; default on). Off gives the
    /// network's own fill, `mab-raw` in `mab bench`.
    pub keep_bone_lengths: bool,
    /// Entries more than one window (`Config::window` frames, at the model's rate) from the
    /// nearest frame where their joint is observed keep the prior's value, not the
    /// network's: no window the network filled them in showed it that joint. Chosen on the
    /// validation clips (`examples/network_reach.rs`; docs/MODEL_CARD.md); default on. Off,
    /// with `keep_bone_lengths` off, gives the network's own fill (`mab-raw`).
    pub prior_beyond_window: bool,
}

impl Default for InferOptions {
    fn default() -> Self {
        InferOptions {
            hop: None,
            max_batch: 64,
            every_window: false,
            keep_bone_lengths: true,
            prior_beyond_window: true,
        }
    }
}

/// What a fill did (for tests and reports).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct InferStats {
    pub windows: usize,
    /// Windows with nothing missing, left out of the network (see [`InferOptions::every_window`]).
    pub skipped: usize,
    pub batches: usize,
    /// The most windows in one network call.
    pub largest_batch: usize,
    /// Frames at the model's rate.
    pub model_frames: usize,
    /// Frames whose root / heading was interpolated for the facing frame.
    pub root_filled: usize,
    pub heading_filled: usize,
}

/// Fills the missing entries of `positions` (metres, y up, captured at `fps`); see the module
/// docs. Observed entries are returned unchanged.
pub fn fill(
    model: &LoadedModel,
    positions: &Positions,
    mask: &Mask,
    fps: f64,
) -> Result<Positions> {
    Ok(fill_with(model, positions, mask, fps, &InferOptions::default())?.0)
}

/// [`fill`] with explicit windowing, also saying what it did.
pub fn fill_with(
    model: &LoadedModel,
    positions: &Positions,
    mask: &Mask,
    fps: f64,
    opts: &InferOptions,
) -> Result<(Positions, InferStats)> {
    Prepared::new(model, positions, mask, fps)?.fill(model, opts)
}

/// [`fill_with`], plus the network's own uncertainty about each filled sample (Monte Carlo
/// dropout): `passes` more fills with the network's training dropout switched on, pass `i`
/// drawing its masks from `DropoutRng::new(seed + i)`, and per `(frame, point)` the RMS
/// distance (metres) of those fills from their mean, `sqrt(mean_i |p_i - p̄|²)`: the standard
/// deviation of the 3-D point. Observed entries get 0. The positions returned are the deterministic fill (no dropout),
/// the same as [`fill_with`]'s, so asking for the spread never changes the fill.
///
/// Deterministic: the same inputs, options and seed give the same spread bit for bit, on any
/// number of threads. The network's trunk runs once for the fill and every pass; the passes
/// repeat only its decoder ([`Mab::forward_passes`]), so 8 of them cost about 0.3–0.5 of a
/// plain fill more (docs/abi_notes.md). A model whose config has no dropout cannot
/// tell its confidence this way and is an error, as is `passes < 2`.
pub fn fill_with_spread(
    model: &LoadedModel,
    positions: &Positions,
    mask: &Mask,
    fps: f64,
    opts: &InferOptions,
    passes: usize,
    seed: u64,
) -> Result<(Positions, Vec<f64>)> {
    if passes < 2 {
        return Err(Error::Invalid(format!(
            "the spread needs at least 2 dropout passes, not {passes}"
        )));
    }
    if model.config.dropout <= 0.0 {
        return Err(Error::Invalid(
            "the model has no dropout (config dropout 0), so dropout passes cannot measure its \
             confidence"
                .into(),
        ));
    }
    // The resampling, the clip's transform and the prior fill do not depend on the dropout:
    // made once for the deterministic fill and every pass.
    let prepared = Prepared::new(model, positions, mask, fps)?;
    // The passes fill with the network everywhere: past its reach the fill keeps the prior,
    // which dropout does not move, and a spread of 0 there would claim a certainty the
    // network does not have.
    let pass_opts = InferOptions {
        prior_beyond_window: false,
        ..opts.clone()
    };
    let mut rngs: Vec<DropoutRng> = (0..passes)
        .map(|i| DropoutRng::new(seed.wrapping_add(i as u64)))
        .collect();
    let (mut fills, _) = prepared.fill_passes(model, opts, &pass_opts, &mut rngs)?;
    let main = fills.remove(0);
    let n = positions.frames * positions.points;
    // Welford's running mean and squared deviations: Σp and Σ|p|² would cancel badly for
    // points metres from the origin with millimetre spreads.
    let mut mean = vec![0.0f64; 3 * n];
    let mut m2 = vec![0.0f64; n];
    for (i, pass) in fills.iter().enumerate() {
        let k = (i + 1) as f64;
        for s in 0..n {
            if mask.data.get(s).copied().unwrap_or(true) {
                continue;
            }
            let mut dot = 0.0;
            for a in 0..3 {
                let x = pass.data[3 * s + a];
                let d = x - mean[3 * s + a];
                mean[3 * s + a] += d / k;
                dot += d * (x - mean[3 * s + a]);
            }
            m2[s] += dot;
        }
    }
    let spread = m2
        .iter()
        .map(|v| (v / passes as f64).max(0.0).sqrt())
        .collect();
    Ok((main, spread))
}

/// A clip made ready for the network: checked, at the model's rate, with its transform and
/// prior fill. Filling it again (dropout passes) costs only the network.
struct Prepared<'a> {
    /// The caller's clip.
    positions: &'a Positions,
    mask: &'a Mask,
    fps: f64,
    /// The clip at the model's rate (the caller's own when the rates agree).
    at_rate: Option<(Positions, Mask)>,
    tf: Option<ClipTransform>,
    fills: PriorFills,
    /// Per `(frame, point)` at the model's rate: frames to the joint's nearest observation.
    frames_to_observed: Vec<usize>,
    /// Each bone's length on the caller's observed frames, for the projection.
    bone_lengths: Vec<f64>,
}

impl<'a> Prepared<'a> {
    fn new(
        model: &LoadedModel,
        positions: &'a Positions,
        mask: &'a Mask,
        fps: f64,
    ) -> Result<Prepared<'a>> {
        check_input(model, positions, mask)?;
        if !(fps.is_finite() && fps > 0.0) {
            return Err(Error::Invalid(format!("frame rate {fps} must be positive")));
        }
        let mut prepared = Prepared {
            positions,
            mask,
            fps,
            at_rate: None,
            tf: None,
            fills: PriorFills::default(),
            frames_to_observed: Vec::new(),
            bone_lengths: Vec::new(),
        };
        if positions.frames == 0 {
            return Ok(prepared);
        }
        let model_fps = model.config.fps as f64;
        let same_rate = (fps - model_fps).abs() <= 1e-9 * model_fps || positions.frames == 1;
        if !same_rate {
            prepared.at_rate = Some(resample_masked(positions, mask, fps, model_fps));
        }
        let (p, m) = prepared.clip();
        let (norm, layout) = (&model.normalisation, &model.layout);
        let tf = clip_transform(layout, norm, p, m)?;
        let fills = PriorFills::of(norm, layout, p, m)?;
        let far = m.frames_to_observed();
        prepared.fills = fills;
        prepared.frames_to_observed = far;
        prepared.bone_lengths =
            mab_motion::metrics::median_bone_lengths(positions, mask, &model.parents)?;
        prepared.tf = Some(tf);
        Ok(prepared)
    }

    /// Positions and mask at the model's rate.
    fn clip(&self) -> (&Positions, &Mask) {
        match &self.at_rate {
            Some((p, m)) => (p, m),
            None => (self.positions, self.mask),
        }
    }

    /// The fill, at the caller's rate, observed entries copied from the input.
    fn fill(&self, model: &LoadedModel, opts: &InferOptions) -> Result<(Positions, InferStats)> {
        let (mut outs, stats) = self.fill_passes(model, opts, opts, &mut [])?;
        Ok((outs.swap_remove(0), stats))
    }

    /// The fill under `opts`, then one fill under `pass_opts` per generator in `rngs` with the
    /// network's dropout drawn from it: the network's trunk runs once for all of them
    /// ([`Mab::forward_passes`]).
    fn fill_passes(
        &self,
        model: &LoadedModel,
        opts: &InferOptions,
        pass_opts: &InferOptions,
        rngs: &mut [DropoutRng],
    ) -> Result<(Vec<Positions>, InferStats)> {
        let Some(tf) = &self.tf else {
            return Ok((
                vec![self.positions.clone(); 1 + rngs.len()],
                InferStats::default(),
            ));
        };
        let (p, m) = self.clip();
        let (filled, stats) = fill_native(model, p, m, tf, &self.fills, opts, rngs)?;
        let outs = filled
            .into_iter()
            .enumerate()
            .map(|(i, f)| self.finish(model, if i == 0 { opts } else { pass_opts }, f))
            .collect::<Result<_>>()?;
        Ok((outs, stats))
    }

    /// The network's fill at the model's rate made the caller's: the prior past the
    /// network's reach, back to the caller's rate, observed entries copied, bone lengths.
    fn finish(
        &self,
        model: &LoadedModel,
        opts: &InferOptions,
        mut filled: Positions,
    ) -> Result<Positions> {
        if let (true, Some(prior)) = (opts.prior_beyond_window, &self.fills.prior) {
            let reach = model.config.window;
            for (s, &d) in self.frames_to_observed.iter().enumerate() {
                if d > reach {
                    filled.data[3 * s..3 * s + 3].copy_from_slice(&prior.data[3 * s..3 * s + 3]);
                }
            }
        }
        let mut out = match self.at_rate {
            Some(_) => crate::data::resample_to(
                &filled,
                model.config.fps as f64,
                self.fps,
                self.positions.frames,
            ),
            None => filled,
        };
        let (positions, mask) = (self.positions, self.mask);
        for f in 0..positions.frames {
            for j in 0..positions.points {
                if mask.observed(f, j) {
                    let i = (f * positions.points + j) * 3;
                    out.data[i..i + 3].copy_from_slice(&positions.data[i..i + 3]);
                }
            }
        }
        if opts.keep_bone_lengths {
            use mab_motion::fill::bones;
            bones::project(
                &mut out,
                mask,
                &model.parents,
                &self.bone_lengths,
                bones::SWEEPS,
            )?;
        }
        Ok(out)
    }
}

fn check_input(model: &LoadedModel, positions: &Positions, mask: &Mask) -> Result<()> {
    let points = model.config.points;
    if positions.points != points {
        return Err(Error::Shape(format!(
            "the model takes {points} points per frame, the clip has {}",
            positions.points
        )));
    }
    check_arrays(positions, mask)?;
    for f in 0..positions.frames {
        for j in 0..points {
            if !mask.observed(f, j) {
                continue;
            }
            let i = (f * points + j) * 3;
            if let Some(v) = positions.data[i..i + 3].iter().find(|v| !v.is_finite()) {
                return Err(Error::Invalid(format!(
                    "observed point {j} ({}) in frame {f} holds {v}",
                    model.joints.get(j).map(String::as_str).unwrap_or("?")
                )));
            }
        }
    }
    if positions.frames > 0 && mask.data.iter().all(|o| !o) {
        return Err(Error::NothingObserved(
            "nothing is observed: the mask is all missing".into(),
        ));
    }
    Ok(())
}

/// Window starts for a clip of `frames` frames.
pub fn window_starts(frames: usize, window: usize, hop: usize) -> Vec<usize> {
    if frames <= window {
        return vec![0];
    }
    let hop = hop.max(1);
    let mut starts: Vec<usize> = (0..frames - window).step_by(hop).collect();
    starts.push(frames - window);
    starts.dedup();
    starts
}

/// The cross-fade weight of slot `k` of a window: a raised-cosine ramp over the first and
/// last `overlap` slots, 1 in between; never 0.
pub fn fade(k: usize, window: usize, overlap: usize) -> f64 {
    if overlap == 0 {
        return 1.0;
    }
    let from_edge = (k.min(window - 1 - k) as f64 + 0.5) / overlap as f64;
    if from_edge >= 1.0 {
        1.0
    } else {
        0.5 - 0.5 * (std::f64::consts::PI * from_edge).cos()
    }
}

fn fill_native(
    model: &LoadedModel,
    positions: &Positions,
    mask: &Mask,
    tf: &ClipTransform,
    fills: &PriorFills,
    opts: &InferOptions,
    rngs: &mut [DropoutRng],
) -> Result<(Vec<Positions>, InferStats)> {
    let cfg = &model.config;
    let norm = &model.normalisation;
    let (frames, points) = (positions.frames, positions.points);
    let c = cfg.channels();
    // Per frame the network takes the positions, then the stacked fills; it gives the
    // positions, then the fills' mixing weights.
    let xw = cfg.position_input();
    let window = cfg.window;
    let hop = opts.hop.unwrap_or((window * 3 / 4).max(1)).clamp(1, window);
    let overlap = window - hop;
    let encoder = Encoder::new(norm, tf, positions, mask)
        .with_fill(fills.prior.as_ref())
        .with_stacked(&fills.stacked);
    let weights: Vec<f64> = (0..window).map(|k| fade(k, window, overlap)).collect();
    let all_starts = window_starts(frames, window, hop);
    let mut total = vec![0.0f64; frames];
    for &start in &all_starts {
        for (f, w) in (start..frames).zip(&weights) {
            total[f] += w;
        }
    }
    // A window with nothing missing writes nothing (its frames' observed entries are the
    // input's), so only windows holding a gap go through the network. The fades are still
    // those of every window, so each filled value is what the full set of windows gives.
    let mut open = vec![false; frames];
    for (f, o) in open.iter_mut().enumerate() {
        *o = (0..points).any(|j| !mask.observed(f, j));
    }
    let starts: Vec<usize> = all_starts
        .iter()
        .copied()
        .filter(|&start| {
            opts.every_window || open[start..(start + window).min(frames)].contains(&true)
        })
        .collect();
    let mut outs = vec![Positions::zeros(frames, points); 1 + rngs.len()];
    let mut stats = InferStats {
        windows: all_starts.len(),
        skipped: all_starts.len() - starts.len(),
        model_frames: frames,
        root_filled: tf.root_filled,
        heading_filled: tf.heading_filled,
        ..InferStats::default()
    };
    let max_batch = opts.max_batch.max(1);
    let device = Device::Cpu;
    let mut x = Vec::new();
    let mut m = Vec::new();
    for batch in starts.chunks(max_batch) {
        let n = batch.len();
        x.clear();
        m.clear();
        x.resize(n * window * xw, 0f32);
        m.resize(n * window * c, 0f32);
        for (b, &start) in batch.iter().enumerate() {
            for k in 0..window {
                let f = (start + k).min(frames - 1);
                let (at, ax) = ((b * window + k) * c, (b * window + k) * xw);
                encoder.encode_frame(f, &mut x[ax..ax + c], &mut m[at..at + c]);
                let (pos, rest) = x[ax..ax + xw].split_at_mut(c);
                encoder.encode_stacked(f, pos, rest);
            }
        }
        let xt = Tensor::from_slice(&x, (n, window, xw), &device)?;
        let mt = Tensor::from_slice(&m, (n, window, c), &device)?;
        // Overlapping windows hold the same frames: the network's per-frame layers then run
        // once per frame. (Chosen by the options alone, so a window's output never depends
        // on which windows share its batch.)
        let frames_of: Option<Vec<usize>> = (overlap > 0).then(|| {
            batch
                .iter()
                .flat_map(|&start| (0..window).map(move |k| (start + k).min(frames - 1)))
                .collect()
        });
        let ys: Vec<Tensor> = if rngs.is_empty() {
            vec![match &frames_of {
                Some(f) => model.mab.forward_frames(&xt, &mt, f)?,
                None => model.mab.forward(&xt, &mt, None)?,
            }]
        } else {
            // The dropout passes redo only the rows of frames with a gap: no other row's
            // output is read.
            let rows: Vec<bool> = batch
                .iter()
                .flat_map(|&start| (start..start + window).map(|f| f < frames && open[f]))
                .collect();
            model
                .mab
                .forward_passes(&xt, &mt, rngs, Some(&rows), frames_of.as_deref())?
        };
        stats.batches += 1;
        stats.largest_batch = stats.largest_batch.max(n);
        for (y, out) in ys.iter().zip(outs.iter_mut()) {
            let y = y.flatten_all()?.to_vec1::<f32>()?;
            add_windows(model, tf, mask, batch, &weights, &x, &y, out);
        }
    }
    for out in &mut outs {
        for (f, t) in total.iter().enumerate() {
            if *t <= 0.0 {
                return Err(Error::Invalid(format!("frame {f} was in no window")));
            }
            for v in out.frame_mut(f) {
                *v /= t;
            }
        }
    }
    Ok((outs, stats))
}

/// Adds one network call's output `y` for the windows starting at `batch` (inputs `x`) into
/// `out`, each filled entry decoded and weighted by its slot's cross-fade.
#[allow(clippy::too_many_arguments)]
fn add_windows(
    model: &LoadedModel,
    tf: &ClipTransform,
    mask: &Mask,
    batch: &[usize],
    weights: &[f64],
    x: &[f32],
    y: &[f32],
    out: &mut Positions,
) {
    let cfg = &model.config;
    let norm = &model.normalisation;
    let (frames, points) = (mask.frames, mask.points);
    let c = cfg.channels();
    let (xw, yw) = (cfg.position_input(), cfg.output_dim());
    let window = cfg.window;
    let residual = norm.prior.residual();
    for (b, &start) in batch.iter().enumerate() {
        for (k, w) in weights.iter().enumerate() {
            let f = start + k;
            if f >= frames {
                break;
            }
            let (ay, ax) = ((b * window + k) * yw, (b * window + k) * xw);
            for j in 0..points {
                if mask.observed(f, j) {
                    continue;
                }
                // With a residual prior the output adds to what the input held, and
                // each stacked fill's difference from it, times its weight (as
                // `train::filled` does).
                let n: [f64; 3] = std::array::from_fn(|a| {
                    let i = j * 3 + a;
                    let v = y[ay + i] as f64;
                    if !residual {
                        return v;
                    }
                    let mixed: f64 = (0..cfg.stacked)
                        .map(|s| y[ay + (1 + s) * c + i] as f64 * x[ax + (1 + s) * c + i] as f64)
                        .sum();
                    v * norm.output_gain(i) + x[ax + i] as f64 + mixed / norm.stacked_scale
                });
                let p = decode_point(norm, tf, f, j, n);
                let i = (f * points + j) * 3;
                for (o, pa) in out.data[i..i + 3].iter_mut().zip(p) {
                    *o += w * pa;
                }
            }
        }
    }
}

/// Resamples a masked clip from `from` to `to` frames per second: linear between neighbours,
/// observed only where both contributing neighbours are (missing values count as 0 and are
/// never read as data).
pub fn resample_masked(
    positions: &Positions,
    mask: &Mask,
    from: f64,
    to: f64,
) -> (Positions, Mask) {
    let points = positions.points;
    let duration = (positions.frames.saturating_sub(1)) as f64 / from;
    let frames = (duration * to + 1e-9).floor() as usize + 1;
    let mut out = Positions::zeros(frames, points);
    let mut m = Mask::all_observed(frames, points);
    for f in 0..frames {
        let t = f as f64 * from / to;
        let i = (t.floor() as usize).min(positions.frames - 1);
        let j = (i + 1).min(positions.frames - 1);
        let w = t - i as f64;
        for p in 0..points {
            let (oi, oj) = (mask.observed(i, p), mask.observed(j, p));
            let exact = w < 1e-9;
            let observed = if exact { oi } else { oi && oj };
            m.set(f, p, observed);
            if observed {
                let (a, b) = (positions.xyz(i, p), positions.xyz(j, p));
                let k = (f * points + p) * 3;
                for d in 0..3 {
                    out.data[k + d] = if exact {
                        a[d]
                    } else {
                        a[d] + (b[d] - a[d]) * w
                    };
                }
            }
        }
    }
    (out, m)
}
