//! The paper's preprocessing, and its exact inverse.
//!
//! World positions `p` (metres, y up) of one clip become network inputs in three steps:
//!
//! 1. **Uniform actor height** (per clip). The clip's height `H` is the sum of bone lengths
//!    from the head down the spine to the root plus the mean of the two legs' lengths from
//!    the root to the ankles (CMU points `head`, `ltibia`, `rtibia`: a bone length is the
//!    median over the frames where both of its ends are observed). The clip is scaled by
//!    `s = H_ref / H`, where `H_ref` is the mean height of the training clips (a training
//!    constant, stored with the model). A chain bone never observed in the clip is taken from
//!    the model's mean bone lengths, scaled by what the observed bones say about this actor.
//! 2. **Root-centred facing frame** (per frame). The origin is the root; y stays up; x is the
//!    horizontal direction from the left to the right shoulder, and z = x × y. The shoulders
//!    are the CMU points `lclavicle` and `rclavicle` (the clavicle bones' ends, where the arms
//!    attach; the points named `lhumerus`/`rhumerus` are the humerus ends, i.e. the elbows,
//!    which swing with the arms and would make the heading jitter).
//! 3. **Normalisation to [−1, 1]** (training statistics). Each of the `points × 3` local
//!    coordinates has a centre and a half-range taken over every frame of the training clips,
//!    so the training data lies in [−1, 1]; they are stored in the model file
//!    (`normalisation`). Coordinates with (almost) no spread in training (the root, which is
//!    the origin in every clean frame) get a floor of [`MIN_SCALE_FRACTION`] × `H_ref`.
//!
//! Per clip: `s`. Per frame: the root position `r_t` and heading `θ_t`. From training: `H_ref`,
//! the per-coordinate centre and scale, the mean bone lengths.
//!
//! **Missing root or shoulders** (protocol C `root`, `limb`, or any mask): the per-frame
//! transform must come from what is observed, never from the values under the mask. The root
//! track is interpolated linearly between the frames where the root is observed (held at the
//! clip's ends); the heading is measured where both shoulders are observed and horizontally
//! apart, unwrapped along those frames, and interpolated linearly in angle (held at the ends).
//! A clip where the root is never observed uses the mean of the observed points of each frame
//! instead; one where the heading is never measurable uses θ = 0 (world axes). Since the
//! network's target is the ground truth expressed in this same interpolated frame, it learns
//! to correct the interpolated root and shoulders where they are missing.

use mab_motion::masks::{CMU_JOINTS, CMU_PARENTS};
use mab_motion::{Error, Mask, Positions, Result};
use serde::{Deserialize, Serialize};

/// Coordinates whose training spread is below this fraction of `H_ref` are scaled by it
/// instead, so that a coordinate that is constant in training (the root) cannot blow up.
pub const MIN_SCALE_FRACTION: f64 = 0.05;

/// Shoulders closer than this (metres, horizontally) give no heading for the frame.
const MIN_SHOULDER_SPAN: f64 = 1e-4;

/// Which points of the model's layout the preprocessing uses, and the bone tree.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    pub parents: Vec<Option<usize>>,
    pub root: usize,
    pub left_shoulder: usize,
    pub right_shoulder: usize,
    /// The top of the height chain (the head).
    pub top: usize,
    /// The bottoms of the height chain (the ankles); their path lengths are averaged.
    pub feet: Vec<usize>,
}

/// The point names the CMU layout uses for the frame and the height, as stored in
/// [`Normalisation`].
pub const CMU_ROOT: &str = "root";
pub const CMU_SHOULDERS: [&str; 2] = ["lclavicle", "rclavicle"];
pub const CMU_HEIGHT_TOP: &str = "head";
pub const CMU_HEIGHT_FEET: [&str; 2] = ["ltibia", "rtibia"];

impl Layout {
    /// The 31-point CMU layout of PROTOCOL.md.
    pub fn cmu() -> Layout {
        let names: Vec<String> = CMU_JOINTS.iter().map(|s| s.to_string()).collect();
        let feet: Vec<String> = CMU_HEIGHT_FEET.iter().map(|s| s.to_string()).collect();
        Layout::from_names(
            &names,
            &CMU_PARENTS,
            CMU_ROOT,
            [CMU_SHOULDERS[0], CMU_SHOULDERS[1]],
            CMU_HEIGHT_TOP,
            &feet,
        )
        .expect("the CMU layout names its own points")
    }

    /// Finds the named points among `joints`; an error names a point that is not there.
    pub fn from_names(
        joints: &[String],
        parents: &[Option<usize>],
        root: &str,
        shoulders: [&str; 2],
        top: &str,
        feet: &[String],
    ) -> Result<Layout> {
        if joints.len() != parents.len() {
            return Err(Error::Shape(format!(
                "{} joint names but {} parents",
                joints.len(),
                parents.len()
            )));
        }
        for (i, p) in parents.iter().enumerate() {
            if let Some(p) = p {
                if *p >= i {
                    return Err(Error::Invalid(format!(
                        "joint {:?} must come after its parent (index {p})",
                        joints[i]
                    )));
                }
            }
        }
        let find = |name: &str| {
            joints.iter().position(|j| j == name).ok_or_else(|| {
                Error::Invalid(format!(
                    "the preprocessing needs a point named {name:?}, which the layout lacks"
                ))
            })
        };
        if feet.is_empty() {
            return Err(Error::Invalid(
                "the height chain needs at least one foot".into(),
            ));
        }
        Ok(Layout {
            parents: parents.to_vec(),
            root: find(root)?,
            left_shoulder: find(shoulders[0])?,
            right_shoulder: find(shoulders[1])?,
            top: find(top)?,
            feet: feet.iter().map(|f| find(f)).collect::<Result<_>>()?,
        })
    }

    pub fn points(&self) -> usize {
        self.parents.len()
    }

    /// The points on the path from `point` up to (not including) the root, each standing for
    /// the bone from its parent to it.
    fn path_to_root(&self, mut point: usize) -> Vec<usize> {
        let mut out = Vec::new();
        while let Some(p) = self.parents.get(point).copied().flatten() {
            out.push(point);
            point = p;
        }
        out
    }
}

/// Training statistics of the preprocessing, stored in the model file as `normalisation`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// `H_ref`: every clip is scaled to this height (metres, the training clips' mean).
    pub reference_height: f64,
    /// Per local coordinate (`points × 3`, point-major): the centre of the training range.
    pub centre: Vec<f64>,
    /// Per local coordinate: the half-range (floored), so training data lies in [−1, 1].
    pub scale: Vec<f64>,
    /// Mean bone length per point (the bone from its parent; 0 for the root), at
    /// `reference_height`: fills in a height-chain bone a clip never shows.
    pub bone_lengths: Vec<f64>,
    pub root: String,
    pub shoulders: [String; 2],
    pub height_top: String,
    pub height_feet: Vec<String>,
    /// What missing entries hold at the network's input; its output for them is added to it.
    #[serde(default)]
    pub prior: Prior,
    /// Per normalised coordinate, with a residual prior: the network's output for a missing
    /// entry is multiplied by this before it is added to the prior. A fresh model takes the
    /// root mean square of the prior's error per coordinate over its training windows
    /// (`train::residual_output_scale`), so the network works with outputs of order one
    /// instead of corrections a few hundredths of the coordinate's range. Empty (the models
    /// made before it): 1.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub output_scale: Vec<f64>,
    /// Classical fills (mab-motion method names) given to the network as extra input
    /// channels beside its prior, one group of `points × 3` each, in this order
    /// ([`Config::stacked`](crate::config::Config::stacked) counts them): observed entries
    /// hold the observation, missing ones that fill. Empty: the network sees its prior only.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub stacked: Vec<String>,
    /// What the stacked channels (a fill minus the prior, normalised units) are multiplied
    /// by: [`STACKED_SCALE`] unless a model file says otherwise.
    #[serde(
        default = "default_stacked_scale",
        skip_serializing_if = "is_default_stacked_scale"
    )]
    pub stacked_scale: f64,
    /// The prior's and the stacked fills are projected onto the clip's observed bone lengths
    /// ([`mab_motion::fill::bones::keep_observed_lengths`]) before the network sees them.
    /// False (the models made before it): the fills as the methods give them.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub project_fills: bool,
}

/// The default [`Normalisation::stacked_scale`]: about one over the blend fill's RMS error in
/// normalised units on the CMU training windows (0.03 to 0.045), so the stacked channels are of order
/// one. A constant rather than a measurement, because windows are cut before a run measures
/// anything.
pub const STACKED_SCALE: f64 = 32.0;

fn default_stacked_scale() -> f64 {
    STACKED_SCALE
}

fn is_default_stacked_scale(v: &f64) -> bool {
    *v == STACKED_SCALE
}

impl Normalisation {
    /// The layout these statistics were computed for, from the model's joint names.
    pub fn layout(&self, joints: &[String], parents: &[Option<usize>]) -> Result<Layout> {
        let layout = Layout::from_names(
            joints,
            parents,
            &self.root,
            [&self.shoulders[0], &self.shoulders[1]],
            &self.height_top,
            &self.height_feet,
        )?;
        self.check(layout.points())?;
        Ok(layout)
    }

    /// Lengths and values are what a model of `points` points needs.
    pub fn check(&self, points: usize) -> Result<()> {
        let ok_len = self.centre.len() == points * 3
            && self.scale.len() == points * 3
            && self.bone_lengths.len() == points;
        if !ok_len {
            return Err(Error::Invalid(format!(
                "normalisation has {} centres, {} scales and {} bone lengths for {points} points",
                self.centre.len(),
                self.scale.len(),
                self.bone_lengths.len()
            )));
        }
        if !(self.reference_height.is_finite() && self.reference_height > 0.0) {
            return Err(Error::Invalid(format!(
                "normalisation reference height {} is not positive",
                self.reference_height
            )));
        }
        if let Some(i) = self.scale.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(Error::Invalid(format!(
                "normalisation scale {i} is {}, not a positive number",
                self.scale[i]
            )));
        }
        if !self.output_scale.is_empty() && self.output_scale.len() != points * 3 {
            return Err(Error::Invalid(format!(
                "normalisation has {} output scales for {points} points",
                self.output_scale.len()
            )));
        }
        if let Some(i) = self
            .output_scale
            .iter()
            .position(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err(Error::Invalid(format!(
                "normalisation output scale {i} is {}, not a positive number",
                self.output_scale[i]
            )));
        }
        self.stacked_methods()?;
        if let Some(i) = self.centre.iter().position(|c| !c.is_finite()) {
            return Err(Error::Invalid(format!(
                "normalisation centre {i} is not finite"
            )));
        }
        if let Some(i) = self
            .bone_lengths
            .iter()
            .position(|l| !(l.is_finite() && *l >= 0.0))
        {
            return Err(Error::Invalid(format!(
                "normalisation bone length {i} is invalid"
            )));
        }
        Ok(())
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("plain numbers and strings serialise")
    }

    pub fn from_json(value: &serde_json::Value) -> Result<Normalisation> {
        Normalisation::deserialize(value)
            .map_err(|e| Error::Invalid(format!("model normalisation statistics: {e}")))
    }

    /// The statistics of fully observed training clips: `H_ref` is their mean height, the
    /// centre and scale span every frame of every clip after steps 1–2.
    pub fn from_training(
        layout: &Layout,
        joints: &[String],
        clips: &[&Positions],
    ) -> Result<Normalisation> {
        let points = layout.points();
        if clips.is_empty() {
            return Err(Error::Invalid(
                "no training clips for the normalisation".into(),
            ));
        }
        let mut heights = Vec::with_capacity(clips.len());
        let mut lengths_per_clip = Vec::with_capacity(clips.len());
        for clip in clips {
            if clip.points != points {
                return Err(Error::Shape(format!(
                    "training clip has {} points, the layout {points}",
                    clip.points
                )));
            }
            let mask = Mask::all_observed(clip.frames, clip.points);
            let lengths = bone_lengths(layout, clip, &mask);
            heights.push(chain_height(layout, &lengths, None)?);
            lengths_per_clip.push(lengths);
        }
        let reference_height = heights.iter().sum::<f64>() / heights.len() as f64;
        let mut bone = vec![0.0; points];
        for (lengths, h) in lengths_per_clip.iter().zip(&heights) {
            for (j, l) in lengths.iter().enumerate() {
                bone[j] += l.unwrap_or(0.0) * reference_height / h / clips.len() as f64;
            }
        }
        let mut lo = vec![f64::INFINITY; points * 3];
        let mut hi = vec![f64::NEG_INFINITY; points * 3];
        for (clip, h) in clips.iter().zip(&heights) {
            let mask = Mask::all_observed(clip.frames, clip.points);
            let tf = ClipTransform::from_observed(layout, clip, &mask, reference_height / h)?;
            for f in 0..clip.frames {
                for j in 0..points {
                    let q = tf.to_local(f, xyz(clip, f, j));
                    for a in 0..3 {
                        lo[j * 3 + a] = lo[j * 3 + a].min(q[a]);
                        hi[j * 3 + a] = hi[j * 3 + a].max(q[a]);
                    }
                }
            }
        }
        let floor = MIN_SCALE_FRACTION * reference_height;
        let centre = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| json_exact(0.5 * (l + h)))
            .collect();
        // The half-range is rounded up so the training data stays inside [-1, 1].
        let scale = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| json_exact((0.5 * (h - l)).max(floor) * (1.0 + 1e-11)))
            .collect();
        let reference_height = json_exact(reference_height);
        let bone = bone.into_iter().map(json_exact).collect();
        Ok(Normalisation {
            reference_height,
            centre,
            scale,
            bone_lengths: bone,
            root: String::new(),
            shoulders: [String::new(), String::new()],
            height_top: String::new(),
            height_feet: Vec::new(),
            prior: Prior::Zero,
            output_scale: Vec::new(),
            stacked: Vec::new(),
            stacked_scale: STACKED_SCALE,
            project_fills: false,
        }
        .with_names(layout, joints))
    }

    /// The fills of [`Normalisation::stacked`], parsed.
    pub fn stacked_methods(&self) -> Result<Vec<mab_motion::fill::Method>> {
        self.stacked
            .iter()
            .map(|s| {
                s.parse().map_err(|_| {
                    Error::Invalid(format!(
                        "normalisation stacks an unknown fill {s:?} (linear, spline, pca or blend)"
                    ))
                })
            })
            .collect()
    }

    /// Records the names (from `joints`) of the layout's frame and height points.
    fn with_names(mut self, layout: &Layout, joints: &[String]) -> Normalisation {
        let name = |i: usize| joints.get(i).cloned().unwrap_or_default();
        self.root = name(layout.root);
        self.shoulders = [name(layout.left_shoulder), name(layout.right_shoulder)];
        self.height_top = name(layout.top);
        self.height_feet = layout.feet.iter().map(|f| name(*f)).collect();
        self
    }

    /// What the network's output for a missing coordinate `c` is multiplied by (see
    /// [`Normalisation::output_scale`]); 1 without a residual prior.
    #[inline]
    pub fn output_gain(&self, c: usize) -> f64 {
        if self.prior.residual() {
            self.output_scale.get(c).copied().unwrap_or(1.0)
        } else {
            1.0
        }
    }

    /// Local coordinate `c` (0..points×3) → normalised.
    #[inline]
    pub fn encode(&self, c: usize, q: f64) -> f64 {
        (q - self.centre[c]) / self.scale[c]
    }

    /// Normalised coordinate `c` → local.
    #[inline]
    pub fn decode(&self, c: usize, n: f64) -> f64 {
        n * self.scale[c] + self.centre[c]
    }
}

/// The buffers hold what their shapes say, and agree with each other (the fields are public,
/// so this is not a given).
pub fn check_arrays(positions: &Positions, mask: &Mask) -> Result<()> {
    mask.check_shape(positions)?;
    // Past `check_shape` the two share frames and points.
    let (frames, points) = (positions.frames, positions.points);
    for (len, per_point, what, per) in [
        (positions.data.len(), 3, "position values", " x 3"),
        (mask.data.len(), 1, "mask values", ""),
    ] {
        if len != frames * points * per_point {
            return Err(Error::Shape(format!(
                "{len} {what} for {frames} frames x {points} points{per}"
            )));
        }
    }
    Ok(())
}

/// `v` rounded to 12 significant digits. The statistics go through JSON text in the model
/// file, and serde_json's default parser is not correctly rounded for every 17-digit number;
/// for numbers of at most 15 digits it is exact, so rounding them here makes save → load
/// bit-identical.
fn json_exact(v: f64) -> f64 {
    format!("{v:.11e}").parse().unwrap_or(v)
}

#[inline]
fn xyz(p: &Positions, f: usize, j: usize) -> [f64; 3] {
    let i = (f * p.points + j) * 3;
    [p.data[i], p.data[i + 1], p.data[i + 2]]
}

fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}

/// Each point's bone length (from its parent to it): the median over the frames where both
/// ends are observed (and finite); `None` for the root and for bones never seen whole.
pub fn bone_lengths(layout: &Layout, positions: &Positions, mask: &Mask) -> Vec<Option<f64>> {
    let mut out = vec![None; layout.points()];
    let mut buf = Vec::with_capacity(positions.frames);
    for (j, parent) in layout.parents.iter().enumerate() {
        let Some(p) = *parent else { continue };
        buf.clear();
        for f in 0..positions.frames {
            if mask.observed(f, j) && mask.observed(f, p) {
                let (a, b) = (xyz(positions, f, j), xyz(positions, f, p));
                let d =
                    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
                if d.is_finite() {
                    buf.push(d);
                }
            }
        }
        out[j] = median(&mut buf);
    }
    out
}

/// The height of step 1 from bone lengths. A chain bone that is `None` is estimated from
/// `reference` (the model's mean bone lengths at `H_ref`), scaled by the median ratio of this
/// clip's known bones to the reference; without a reference every chain bone must be known.
pub fn chain_height(
    layout: &Layout,
    lengths: &[Option<f64>],
    reference: Option<&[f64]>,
) -> Result<f64> {
    let ratio = reference.and_then(|r| {
        let mut ratios: Vec<f64> = lengths
            .iter()
            .zip(r)
            .filter_map(|(l, r)| match l {
                Some(l) if *r > 0.0 => Some(l / r),
                _ => None,
            })
            .collect();
        median(&mut ratios)
    });
    let bone = |j: usize| -> Result<f64> {
        if let Some(l) = lengths.get(j).copied().flatten() {
            return Ok(l);
        }
        match (ratio, reference.and_then(|r| r.get(j))) {
            (Some(k), Some(r)) => Ok(k * r),
            _ => Err(Error::Invalid(format!(
                "cannot find the actor's height: no frame observes both ends of the bone to \
                 point {j}, nor any other bone"
            ))),
        }
    };
    let path = |j: usize| -> Result<f64> { layout.path_to_root(j).into_iter().map(bone).sum() };
    let top = path(layout.top)?;
    let mut legs = 0.0;
    for f in &layout.feet {
        legs += path(*f)?;
    }
    let height = top + legs / layout.feet.len() as f64;
    if !(height.is_finite() && height > 0.0) {
        return Err(Error::Invalid(format!(
            "actor height {height} is not positive"
        )));
    }
    Ok(height)
}

/// Fills the unknown entries of a track of `dims`-vectors by linear interpolation between the
/// known ones, holding the first/last known value before/after them. `false` when no entry
/// is known (the track is left as it was).
fn interpolate_track(values: &mut [f64], dims: usize, known: &[bool]) -> bool {
    let frames = known.len();
    let Some(first) = known.iter().position(|k| *k) else {
        return false;
    };
    let mut prev = first;
    for f in 0..first {
        for d in 0..dims {
            values[f * dims + d] = values[first * dims + d];
        }
    }
    for f in first + 1..frames {
        if !known[f] {
            continue;
        }
        if f > prev + 1 {
            let span = (f - prev) as f64;
            for g in prev + 1..f {
                let t = (g - prev) as f64 / span;
                for d in 0..dims {
                    let (a, b) = (values[prev * dims + d], values[f * dims + d]);
                    values[g * dims + d] = a + (b - a) * t;
                }
            }
        }
        prev = f;
    }
    for f in prev + 1..frames {
        for d in 0..dims {
            values[f * dims + d] = values[prev * dims + d];
        }
    }
    true
}

/// The per-clip scale and per-frame facing frames of steps 1–2.
#[derive(Clone, Debug, PartialEq)]
pub struct ClipTransform {
    /// `s = H_ref / H`.
    pub scale: f64,
    /// Per frame: the origin (the root, observed or interpolated), metres.
    pub root: Vec<[f64; 3]>,
    /// Per frame: the heading θ (radians, unwrapped); local x = (cos θ, 0, −sin θ) in world.
    pub heading: Vec<f64>,
    cos: Vec<f64>,
    sin: Vec<f64>,
    /// Frames whose root was not observed (interpolated).
    pub root_filled: usize,
    /// Frames whose heading was not measurable (interpolated).
    pub heading_filled: usize,
}

impl ClipTransform {
    /// The transform of a clip from its observed entries only (see the module docs).
    pub fn from_observed(
        layout: &Layout,
        positions: &Positions,
        mask: &Mask,
        scale: f64,
    ) -> Result<ClipTransform> {
        check_arrays(positions, mask)?;
        if positions.points != layout.points() {
            return Err(Error::Shape(format!(
                "{} points, the layout has {}",
                positions.points,
                layout.points()
            )));
        }
        let frames = positions.frames;
        let finite = |f: usize, j: usize| xyz(positions, f, j).iter().all(|v| v.is_finite());
        let seen = |f: usize, j: usize| mask.observed(f, j) && finite(f, j);

        let mut root = vec![0.0; frames * 3];
        let mut known = vec![false; frames];
        for f in 0..frames {
            if seen(f, layout.root) {
                root[f * 3..f * 3 + 3].copy_from_slice(&xyz(positions, f, layout.root));
                known[f] = true;
            }
        }
        let mut root_filled = known.iter().filter(|k| !**k).count();
        if !interpolate_track(&mut root, 3, &known) {
            // No root anywhere: the centroid of each frame's observed points stands in.
            for f in 0..frames {
                let mut sum = [0.0; 3];
                let mut n = 0usize;
                for j in 0..positions.points {
                    if seen(f, j) {
                        let p = xyz(positions, f, j);
                        for a in 0..3 {
                            sum[a] += p[a];
                        }
                        n += 1;
                    }
                }
                known[f] = n > 0;
                if n > 0 {
                    for a in 0..3 {
                        root[f * 3 + a] = sum[a] / n as f64;
                    }
                }
            }
            if !interpolate_track(&mut root, 3, &known) {
                return Err(Error::NothingObserved(
                    "nothing is observed in the clip: no frame has an observed point".into(),
                ));
            }
            root_filled = frames;
        }

        let mut heading = vec![0.0; frames];
        let mut known = vec![false; frames];
        let mut last: Option<f64> = None;
        for f in 0..frames {
            if !(seen(f, layout.left_shoulder) && seen(f, layout.right_shoulder)) {
                continue;
            }
            let (l, r) = (
                xyz(positions, f, layout.left_shoulder),
                xyz(positions, f, layout.right_shoulder),
            );
            let (dx, dz) = (r[0] - l[0], r[2] - l[2]);
            if dx.hypot(dz) < MIN_SHOULDER_SPAN {
                continue;
            }
            let mut theta = (-dz).atan2(dx);
            if let Some(prev) = last {
                theta += std::f64::consts::TAU * ((prev - theta) / std::f64::consts::TAU).round();
            }
            heading[f] = theta;
            known[f] = true;
            last = Some(theta);
        }
        let heading_filled = if interpolate_track(&mut heading, 1, &known) {
            known.iter().filter(|k| !**k).count()
        } else {
            frames
        };
        let cos = heading.iter().map(|t| t.cos()).collect();
        let sin = heading.iter().map(|t| t.sin()).collect();
        Ok(ClipTransform {
            scale,
            root: root.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            heading,
            cos,
            sin,
            root_filled,
            heading_filled,
        })
    }

    pub fn frames(&self) -> usize {
        self.root.len()
    }

    /// World point of frame `f` → local (scaled, root-centred, facing) coordinates.
    #[inline]
    pub fn to_local(&self, f: usize, p: [f64; 3]) -> [f64; 3] {
        let r = self.root[f];
        let (c, s) = (self.cos[f], self.sin[f]);
        let v = [p[0] - r[0], p[1] - r[1], p[2] - r[2]];
        [
            self.scale * (c * v[0] - s * v[2]),
            self.scale * v[1],
            self.scale * (s * v[0] + c * v[2]),
        ]
    }

    /// Local coordinates of frame `f` → world point; the exact inverse of [`Self::to_local`].
    #[inline]
    pub fn to_world(&self, f: usize, q: [f64; 3]) -> [f64; 3] {
        let r = self.root[f];
        let (c, s) = (self.cos[f], self.sin[f]);
        let v = [q[0] / self.scale, q[1] / self.scale, q[2] / self.scale];
        [
            r[0] + c * v[0] + s * v[2],
            r[1] + v[1],
            r[2] - s * v[0] + c * v[2],
        ]
    }
}

/// The per-clip part of the preprocessing of a clip under `mask`: the height scale from the
/// observed bone lengths and the facing frames from the observed root and shoulders.
pub fn clip_transform(
    layout: &Layout,
    norm: &Normalisation,
    positions: &Positions,
    mask: &Mask,
) -> Result<ClipTransform> {
    let lengths = bone_lengths(layout, positions, mask);
    let height = chain_height(layout, &lengths, Some(&norm.bone_lengths))?;
    ClipTransform::from_observed(layout, positions, mask, norm.reference_height / height)
}

/// What the network sees in a missing entry, and what its output there means.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prior {
    /// Zero, as in the paper: the network predicts the value.
    #[default]
    Zero,
    /// The linear interpolation, in normalised local coordinates, of the point's observed
    /// values just before and after the gap (held at the clip's ends; 0 for a point never
    /// observed); the network still predicts the value itself.
    Linear,
    /// The same linear interpolation, and the network's output is a correction added to it
    /// (it starts from the classical linear fill and learns what interpolation misses).
    LinearResidual,
    /// The classical `blend` fill of mab-motion (spline and PCA mixed with weights measured
    /// on the clip itself), computed on the whole clip in world coordinates and then
    /// preprocessed like the observed entries; the network's output is a correction added
    /// to it.
    Blend,
}

impl Prior {
    /// Whether missing entries hold the linear fill at the network's input.
    pub fn interpolates(self) -> bool {
        matches!(self, Prior::Linear | Prior::LinearResidual)
    }

    /// Whether the network's output for a missing entry is added to its input there.
    pub fn residual(self) -> bool {
        matches!(self, Prior::LinearResidual | Prior::Blend)
    }

    /// The whole-clip classical fill the prior is made from, if it is one.
    pub fn fill_method(self) -> Option<mab_motion::fill::Method> {
        (self == Prior::Blend).then_some(mab_motion::fill::Method::Blend)
    }
}

/// The whole-clip fills a clip's windows need: the prior's (when it has one) and the
/// stacked ones.
#[derive(Clone, Debug, Default)]
pub struct PriorFills {
    pub prior: Option<Positions>,
    pub stacked: Vec<Positions>,
}

impl PriorFills {
    /// The fills `norm` asks for, of one clip under `mask`. Each is made once: a blend prior
    /// reuses the stacked pca and spline fills it is mixed from.
    pub fn of(
        norm: &Normalisation,
        layout: &Layout,
        positions: &Positions,
        mask: &Mask,
    ) -> Result<PriorFills> {
        use mab_motion::fill::{self, blend, pca::PcaOptions, Method};
        let opts = fill::FillOptions {
            max_gap: 0,
            parents: Some(layout.parents.clone()),
        };
        let methods = norm.stacked_methods()?;
        let stacked = methods
            .iter()
            .map(|m| fill::fill(*m, positions, mask, &opts))
            .collect::<mab_motion::Result<Vec<_>>>()?;
        let made = |m: Method| -> mab_motion::Result<fill::Filled> {
            match methods.iter().position(|x| *x == m) {
                Some(i) => Ok(stacked[i].clone()),
                None => fill::fill(m, positions, mask, &opts),
            }
        };
        let prior = match norm.prior.fill_method() {
            None => None,
            Some(Method::Blend) => {
                let pca_opts = PcaOptions::default();
                let (f, _) = blend::mix(
                    positions,
                    mask,
                    &opts,
                    &pca_opts,
                    made(Method::Pca)?,
                    || made(Method::Spline),
                )?;
                Some(f.positions)
            }
            Some(m) => Some(made(m)?.positions),
        };
        let mut fills = PriorFills {
            prior,
            stacked: stacked.into_iter().map(|f| f.positions).collect(),
        };
        if norm.project_fills {
            for f in fills.prior.iter_mut().chain(fills.stacked.iter_mut()) {
                fill::bones::keep_observed_lengths(f, mask, &layout.parents)?;
            }
        }
        Ok(fills)
    }

    /// Whether `norm` needs whole-clip fills (made once per mask variant and kept).
    pub fn needed(norm: &Normalisation) -> bool {
        norm.prior.fill_method().is_some() || !norm.stacked.is_empty()
    }
}

/// Steps 1–3 for a whole clip under a mask, frame by frame: the network's input (normalised
/// coordinates, the prior where missing) and mask channels.
pub struct Encoder<'a> {
    norm: &'a Normalisation,
    tf: &'a ClipTransform,
    positions: &'a Positions,
    mask: &'a Mask,
    /// Per point, its runs of missing frames (only for the interpolating priors).
    gaps: Vec<Vec<(usize, usize)>>,
    /// The whole-clip fill of a [`Prior::fill_method`] prior, world coordinates.
    fill: Option<&'a Positions>,
    /// The fills of [`Normalisation::stacked`], world coordinates.
    stacked: &'a [Positions],
}

impl<'a> Encoder<'a> {
    pub fn new(
        norm: &'a Normalisation,
        tf: &'a ClipTransform,
        positions: &'a Positions,
        mask: &'a Mask,
    ) -> Encoder<'a> {
        let gaps = if norm.prior.interpolates() {
            (0..mask.points).map(|j| mask.gaps(j)).collect()
        } else {
            Vec::new()
        };
        Encoder {
            norm,
            tf,
            positions,
            mask,
            gaps,
            fill: None,
            stacked: &[],
        }
    }

    /// Uses `fills` (from [`PriorFills::of`]) for the stacked input channels.
    pub fn with_stacked(mut self, fills: &'a [Positions]) -> Encoder<'a> {
        self.stacked = fills;
        self
    }

    /// Writes frame `f`'s stacked channels (`stacked × points × 3`, fill-major) into `out`,
    /// given the frame's positions `x` from [`Encoder::encode_frame`]: where a point is
    /// missing, how far each fill lies from what `x` holds there, times
    /// [`Normalisation::stacked_scale`]; 0 where it is observed (every fill agrees with the
    /// observation) or the fill is not finite. As differences the fills' disagreement is of
    /// order one at the input instead of a few hundredths on top of the positions.
    pub fn encode_stacked(&self, f: usize, x: &[f32], out: &mut [f32]) {
        let c = self.positions.points * 3;
        let gain = self.norm.stacked_scale;
        for (k, fill) in self.stacked.iter().enumerate() {
            for j in 0..self.positions.points {
                let q = if self.mask.observed(f, j) {
                    None
                } else {
                    let p = xyz(fill, f, j);
                    p.iter()
                        .all(|v| v.is_finite())
                        .then(|| self.tf.to_local(f, p))
                };
                for a in 0..3 {
                    let i = j * 3 + a;
                    out[k * c + i] = q.map_or(0.0, |q| {
                        ((self.norm.encode(i, q[a]) - x[i] as f64) * gain) as f32
                    });
                }
            }
        }
    }

    /// Uses `fill` (world coordinates, the clip's shape; from [`PriorFills::of`]) for the
    /// missing entries.
    pub fn with_fill(mut self, fill: Option<&'a Positions>) -> Encoder<'a> {
        self.fill = fill;
        self
    }

    fn local(&self, f: usize, j: usize) -> [f64; 3] {
        self.tf.to_local(f, xyz(self.positions, f, j))
    }

    /// The prior of missing point `j` in frame `f`, local coordinates (`None`: never
    /// observed).
    fn prior(&self, f: usize, j: usize) -> Option<[f64; 3]> {
        let gaps = self.gaps.get(j)?;
        let k = gaps.partition_point(|g| g.1 < f);
        let (first, last) = *gaps.get(k)?;
        let before = first.checked_sub(1);
        let after = (last + 1 < self.positions.frames).then_some(last + 1);
        match (before, after) {
            (Some(a), Some(b)) => {
                let (pa, pb) = (self.local(a, j), self.local(b, j));
                let w = (f - a) as f64 / (b - a) as f64;
                Some([
                    pa[0] + (pb[0] - pa[0]) * w,
                    pa[1] + (pb[1] - pa[1]) * w,
                    pa[2] + (pb[2] - pa[2]) * w,
                ])
            }
            (Some(a), None) => Some(self.local(a, j)),
            (None, Some(b)) => Some(self.local(b, j)),
            (None, None) => None,
        }
    }

    /// Writes frame `f`'s `points × 3` inputs into `x` and its mask, repeated per coordinate,
    /// into `m` (1 = observed).
    pub fn encode_frame(&self, f: usize, x: &mut [f32], m: &mut [f32]) {
        for j in 0..self.positions.points {
            let observed = self.mask.observed(f, j);
            let q = if observed {
                Some(self.local(f, j))
            } else if let Some(fill) = self.fill {
                let p = xyz(fill, f, j);
                p.iter()
                    .all(|v| v.is_finite())
                    .then(|| self.tf.to_local(f, p))
            } else if self.norm.prior.interpolates() {
                self.prior(f, j)
            } else {
                None
            };
            for a in 0..3 {
                let c = j * 3 + a;
                x[c] = q.map_or(0.0, |q| self.norm.encode(c, q[a]) as f32);
                m[c] = if observed { 1.0 } else { 0.0 };
            }
        }
    }
}

/// The whole forward preprocessing in f64 (every entry, observed or not), `(frames, points,
/// 3)` normalised coordinates.
pub fn forward(norm: &Normalisation, tf: &ClipTransform, positions: &Positions) -> Positions {
    let mut out = Positions::zeros(positions.frames, positions.points);
    for f in 0..positions.frames {
        for j in 0..positions.points {
            let q = tf.to_local(f, xyz(positions, f, j));
            let i = (f * positions.points + j) * 3;
            for (a, qa) in q.iter().enumerate() {
                out.data[i + a] = norm.encode(j * 3 + a, *qa);
            }
        }
    }
    out
}

/// The exact inverse of [`forward`]: normalised coordinates → world positions.
pub fn inverse(norm: &Normalisation, tf: &ClipTransform, normalised: &Positions) -> Positions {
    let mut out = Positions::zeros(normalised.frames, normalised.points);
    for f in 0..normalised.frames {
        for j in 0..normalised.points {
            out.set_xyz(f, j, decode_point(norm, tf, f, j, xyz(normalised, f, j)));
        }
    }
    out
}

/// Normalised coordinates of point `j` in frame `f` → world position.
#[inline]
pub fn decode_point(
    norm: &Normalisation,
    tf: &ClipTransform,
    f: usize,
    j: usize,
    n: [f64; 3],
) -> [f64; 3] {
    let q = [
        norm.decode(j * 3, n[0]),
        norm.decode(j * 3 + 1, n[1]),
        norm.decode(j * 3 + 2, n[2]),
    ];
    tf.to_world(f, q)
}

trait SetXyz {
    fn set_xyz(&mut self, f: usize, j: usize, p: [f64; 3]);
}

impl SetXyz for Positions {
    #[inline]
    fn set_xyz(&mut self, f: usize, j: usize, p: [f64; 3]) {
        let i = (f * self.points + j) * 3;
        self.data[i..i + 3].copy_from_slice(&p);
    }
}
