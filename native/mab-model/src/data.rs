//! The CMU training data: every AMC clip of the shared data folder as world positions, split
//! into training and validation clips (the suggested test clips of PROTOCOL.md are never
//! loaded), and the windows the network trains on.
//!
//! Windows are cut the way inference sees a clip: a whole clip is masked, its per-clip
//! preprocessing (height scale, facing frames from the observed root and shoulders) is
//! computed from that mask, and then windows are cut from it. The mask mixes protocols A, B
//! and C: each clip is cut into chunks of [`MASK_CHUNK`] frames and every chunk draws one
//! of the ten benchmark settings (A: 0.1/0.3/0.5, B: 40/80/120, C: limb/root/edges/dense) at
//! random, with a seed of its own ([`MaskFamily::PaperOnly`]: the six of A and B only).

use std::path::{Path, PathBuf};

use mab_motion::masks::{self, HardCase, Rng};
use mab_motion::{amc, asf, cmu, kinematics, Mask, Positions};

use crate::error::{Error, Result};
use crate::preprocess::{bone_lengths, clip_transform, Encoder, Layout, Normalisation, PriorFills};

/// Validation clips: whole clips, about 10% of the non-test clips, spread over the subjects
/// and motion types (playground, walking/running/jumping, uneven terrain, modern dance,
/// running, obstacle courses and martial arts, everyday tasks, basketball signals, dance and
/// gymnastics). Subjects with a single clip are left to training. Every choice (settings,
/// checkpoints, fallback rules) is made on these, never on the test clips.
pub const VALIDATION_CLIPS: [&str; 16] = [
    "01_02", "02_05", "03_03", "05_06", "09_05", "127_07", "127_20", "127_33", "13_30", "135_04",
    "14_06", "16_11", "16_35", "29_03", "49_05", "93_05",
];

/// Frames per chunk of one mask setting in training masks (two protocol-B segments).
pub const MASK_CHUNK: usize = 240;

/// One clip's world positions at the model's frame rate.
#[derive(Clone, Debug)]
pub struct ClipData {
    pub name: String,
    pub positions: Positions,
}

/// What a mirrored training clip's name ends with.
pub const MIRRORED: &str = " mirrored";

/// `clip` seen in a mirror: every x coordinate negated (the plane x = 0; y stays up) and each
/// left point swapped with its right twin (CMU names `l…` and `r…`), so the result is a
/// motion a person could make, with the same bone lengths. Training with it (`mab train
/// --mirror`) doubles the clips the network learns from; its masks are its own, since they
/// are seeded by the name.
pub fn mirrored(clip: &ClipData) -> ClipData {
    let names = masks::CMU_JOINTS;
    let twin: Vec<usize> = (0..names.len())
        .map(|j| {
            let other = match names[j].as_bytes().first() {
                Some(b'l') => format!("r{}", &names[j][1..]),
                Some(b'r') => format!("l{}", &names[j][1..]),
                _ => String::new(),
            };
            names.iter().position(|n| *n == other).unwrap_or(j)
        })
        .collect();
    let p = &clip.positions;
    let mut out = p.clone();
    if p.points == names.len() {
        for f in 0..p.frames {
            for (j, &t) in twin.iter().enumerate() {
                let v = p.xyz(f, t);
                let i = (f * p.points + j) * 3;
                out.data[i..i + 3].copy_from_slice(&[-v[0], v[1], v[2]]);
            }
        }
    }
    ClipData {
        name: format!("{}{MIRRORED}", clip.name),
        positions: out,
    }
}

/// `clip` played `speed` times as fast (0.8: slower, longer; 1.25: faster, shorter), resampled
/// linearly at the same frame rate: the same poses on another time course. Training with it
/// (`mab train --speeds`) gives the network motions no capture holds; its masks are its own,
/// since they are seeded by the name.
pub fn at_speed(clip: &ClipData, speed: f64) -> ClipData {
    ClipData {
        name: format!("{} at {speed}x", clip.name),
        positions: resample(&clip.positions, speed, 1.0),
    }
}

/// Training and validation clips.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub train: Vec<ClipData>,
    pub validation: Vec<ClipData>,
}

/// The data folder of the options, else `$MAB_DATA`, else `<repo>/../shared/data`.
pub fn data_dir(explicit: Option<&Path>) -> PathBuf {
    explicit
        .map(Path::to_path_buf)
        .unwrap_or_else(cmu::data_dir)
}

/// Reads one CMU clip (`NN_MM`) as positions at `fps`: ASF + AMC, blank frames dropped,
/// forward kinematics, then a linear resample when `fps` is not CMU's 120.
pub fn load_clip(data: &Path, name: &str, fps: f64) -> Result<Positions> {
    if cmu::is_test_clip(name) {
        return Err(Error::Invalid(format!(
            "{name} is a suggested test clip of PROTOCOL.md and never used for training"
        )));
    }
    let (asf_path, amc_path) = cmu::clip_paths(data, name);
    let skel = asf::read_asf(&asf_path)?;
    let clip = amc::read_amc(&amc_path, &skel)?.without_blank_frames();
    let positions = kinematics::forward(&skel, &clip)?;
    Ok(resample(&positions, cmu::CMU_FPS, fps))
}

/// Loads the clips of a data folder: every clip that is not a test clip, `validation` ones
/// apart. `only` restricts training to the named clips (tests, fine-tuning).
pub fn load_dataset(
    data: &Path,
    fps: f64,
    validation: &[&str],
    only: Option<&[String]>,
) -> Result<Dataset> {
    let names = cmu::all_clips(data).map_err(|e| Error::io(data.join("cmu/subjects"), e))?;
    if names.is_empty() {
        return Err(Error::Invalid(format!(
            "no AMC clips under {}",
            data.join("cmu/subjects").display()
        )));
    }
    let mut train = Vec::new();
    let mut val = Vec::new();
    for name in names {
        if cmu::is_test_clip(&name) {
            continue;
        }
        let is_val = validation.contains(&name.as_str());
        if !is_val && only.is_some_and(|o| !o.contains(&name)) {
            continue;
        }
        let positions = load_clip(data, &name, fps)?;
        if positions.frames == 0 {
            continue;
        }
        let c = ClipData { name, positions };
        if is_val {
            val.push(c);
        } else {
            train.push(c);
        }
    }
    if train.is_empty() {
        return Err(Error::Invalid("no training clips were found".into()));
    }
    Ok(Dataset {
        train,
        validation: val,
    })
}

/// Linear resampling from `from` to `to` frames per second over the same time span (frame 0
/// stays at time 0; the last output frame is the last one inside the clip).
pub fn resample(positions: &Positions, from: f64, to: f64) -> Positions {
    if from == to || positions.frames <= 1 {
        return positions.clone();
    }
    let duration = (positions.frames - 1) as f64 / from;
    let frames = (duration * to + 1e-9).floor() as usize + 1;
    resample_to(positions, from, to, frames)
}

/// Samples a clip at `from` fps onto `frames` frames at `to` fps (linear, held at the end).
pub fn resample_to(positions: &Positions, from: f64, to: f64, frames: usize) -> Positions {
    let n = positions.points * 3;
    let mut out = Positions::zeros(frames, positions.points);
    for f in 0..frames {
        let t = f as f64 * from / to;
        let i = (t.floor() as usize).min(positions.frames - 1);
        let j = (i + 1).min(positions.frames - 1);
        let w = (t - i as f64).clamp(0.0, 1.0);
        let (a, b) = (positions.frame(i), positions.frame(j));
        let dst = &mut out.data[f * n..(f + 1) * n];
        for k in 0..n {
            dst[k] = a[k] + (b[k] - a[k]) * w;
        }
    }
    out
}

/// Which benchmark settings training masks are drawn from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MaskFamily {
    /// All ten: A (0.1/0.3/0.5), B (40/80/120) and C (limb/root/edges/dense).
    #[default]
    Mixed,
    /// The paper's six: A and B only.
    PaperOnly,
    /// Protocol B's three long-gap settings only.
    LongGaps,
}

impl MaskFamily {
    pub fn name(self) -> &'static str {
        match self {
            MaskFamily::Mixed => "mixed",
            MaskFamily::PaperOnly => "ab",
            MaskFamily::LongGaps => "b",
        }
    }

    pub fn parse(s: &str) -> Option<MaskFamily> {
        [
            MaskFamily::Mixed,
            MaskFamily::PaperOnly,
            MaskFamily::LongGaps,
        ]
        .into_iter()
        .find(|f| f.name() == s)
    }

    /// The first of [`draw_chunk_mask`]'s settings the family draws from and how many (A
    /// and B come first there, then C).
    fn settings(self) -> (usize, usize) {
        match self {
            MaskFamily::Mixed => (0, 10),
            MaskFamily::PaperOnly => (0, 6),
            MaskFamily::LongGaps => (3, 3),
        }
    }
}

/// One of the family's benchmark settings, drawn uniformly.
fn draw_chunk_mask(frames: usize, points: usize, family: MaskFamily, rng: &mut Rng) -> Mask {
    let seed = rng.next_u64();
    let (first, count) = family.settings();
    match first + rng.below(count) {
        0 => masks::protocol_a(frames, points, 0.1, seed),
        1 => masks::protocol_a(frames, points, 0.3, seed),
        2 => masks::protocol_a(frames, points, 0.5, seed),
        3 => masks::protocol_b(frames, points, 40, seed),
        4 => masks::protocol_b(frames, points, 80, seed),
        5 => masks::protocol_b(frames, points, 120, seed),
        k if points == masks::CMU_JOINTS.len() => {
            masks::protocol_c(frames, HardCase::ALL[(k - 6).min(3)], seed)
        }
        _ => masks::protocol_a(frames, points, 0.3, seed),
    }
}

/// A training mask of a whole clip: chunks of [`MASK_CHUNK`] frames, each with a setting of
/// its own.
pub fn mixed_mask(frames: usize, points: usize, rng: &mut Rng) -> Mask {
    family_mask(frames, points, MaskFamily::Mixed, rng)
}

/// [`mixed_mask`] with the settings of `family`.
pub fn family_mask(frames: usize, points: usize, family: MaskFamily, rng: &mut Rng) -> Mask {
    let mut mask = Mask::all_observed(frames, points);
    for start in (0..frames).step_by(MASK_CHUNK) {
        let len = MASK_CHUNK.min(frames - start);
        let chunk = draw_chunk_mask(len, points, family, rng);
        let n = len * points;
        mask.data[start * points..start * points + n].copy_from_slice(&chunk.data);
    }
    mask
}

/// Windows ready for the network, row-major `(count, window, points × 3)`.
#[derive(Clone, Debug, Default)]
pub struct Windows {
    pub window: usize,
    pub channels: usize,
    pub points: usize,
    /// Normalised inputs, 0 where missing.
    pub x: Vec<f32>,
    /// 1 = observed, per coordinate.
    pub mask: Vec<f32>,
    /// The ground truth, normalised in the same (observation-derived) frame as `x`.
    pub target: Vec<f32>,
    /// Per window and point: the clip's bone length to that point (0 for the root), in the
    /// local (height-scaled) units of the window.
    pub bones: Vec<f32>,
    /// Per window: metres per local unit (1 / the clip's height scale), for reporting errors
    /// in millimetres.
    pub metres_per_unit: Vec<f32>,
    /// Per window: the clip it came from.
    pub clip: Vec<usize>,
    /// Stacked fill groups per frame ([`Normalisation::stacked`]).
    pub stacked: usize,
    /// The stacked fills' channels, `(count, window, stacked × points × 3)`.
    pub extra: Vec<f32>,
}

impl Windows {
    pub fn len(&self) -> usize {
        self.metres_per_unit.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn new(window: usize, points: usize, norm: &Normalisation) -> Windows {
        Windows {
            window,
            channels: points * 3,
            points,
            stacked: norm.stacked.len(),
            ..Windows::default()
        }
    }

    /// Cuts a masked clip into windows starting at `starts` (each must fit in the clip),
    /// keeping only windows where something is missing (nothing else trains).
    #[allow(clippy::too_many_arguments)]
    fn push_clip(
        &mut self,
        layout: &Layout,
        norm: &Normalisation,
        clip_index: usize,
        positions: &Positions,
        mask: &Mask,
        fills: &PriorFills,
        starts: impl Iterator<Item = usize>,
    ) -> Result<()> {
        let tf = clip_transform(layout, norm, positions, mask)?;
        let full = Mask::all_observed(positions.frames, positions.points);
        let lengths = bone_lengths(layout, positions, &full);
        let bones: Vec<f32> = lengths
            .iter()
            .map(|l| (l.unwrap_or(0.0) * tf.scale) as f32)
            .collect();
        let c = self.channels;
        let mut x = vec![0f32; c];
        let mut m = vec![0f32; c];
        let mut t = vec![0f32; c];
        let mut t_mask = vec![0f32; c];
        let mut e = vec![0f32; self.stacked * c];
        let input = Encoder::new(norm, &tf, positions, mask)
            .with_fill(fills.prior.as_ref())
            .with_stacked(&fills.stacked);
        let truth = Encoder::new(norm, &tf, positions, &full);
        for start in starts {
            if mask.data[start * mask.points..(start + self.window) * mask.points]
                .iter()
                .all(|o| *o)
            {
                continue;
            }
            for f in start..start + self.window {
                input.encode_frame(f, &mut x, &mut m);
                truth.encode_frame(f, &mut t, &mut t_mask);
                self.x.extend_from_slice(&x);
                self.mask.extend_from_slice(&m);
                self.target.extend_from_slice(&t);
                if self.stacked > 0 {
                    input.encode_stacked(f, &x, &mut e);
                    self.extra.extend_from_slice(&e);
                }
            }
            self.bones.extend_from_slice(&bones);
            self.metres_per_unit.push((1.0 / tf.scale) as f32);
            self.clip.push(clip_index);
        }
        Ok(())
    }

    /// Copies windows `indices` into a batch of their own.
    pub fn gather(&self, indices: &[usize]) -> Batch {
        let per = self.window * self.channels;
        let n = indices.len();
        let mut b = Batch {
            window: self.window,
            channels: self.channels,
            points: self.points,
            x: Vec::with_capacity(n * per),
            mask: Vec::with_capacity(n * per),
            target: Vec::with_capacity(n * per),
            bones: Vec::with_capacity(n * self.points),
            metres_per_unit: Vec::with_capacity(n),
            clip: Vec::with_capacity(n),
            stacked: self.stacked,
            extra: Vec::with_capacity(n * per * self.stacked),
        };
        let per_extra = per * self.stacked;
        for &i in indices {
            b.x.extend_from_slice(&self.x[i * per..(i + 1) * per]);
            b.mask.extend_from_slice(&self.mask[i * per..(i + 1) * per]);
            b.target
                .extend_from_slice(&self.target[i * per..(i + 1) * per]);
            b.bones
                .extend_from_slice(&self.bones[i * self.points..(i + 1) * self.points]);
            b.metres_per_unit.push(self.metres_per_unit[i]);
            b.clip.push(self.clip[i]);
            b.extra
                .extend_from_slice(&self.extra[i * per_extra..(i + 1) * per_extra]);
        }
        b
    }
}

/// One batch of windows, gathered from a [`Windows`] by [`Windows::gather`].
pub type Batch = Windows;

/// splitmix-style mixing of a seed with a stream number, so each epoch (and each purpose)
/// draws from a generator of its own that depends on nothing else.
pub fn stream_seed(seed: u64, purpose: u64, index: u64) -> u64 {
    let mut z = seed
        ^ purpose.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ index.wrapping_mul(0xd1b5_4a32_d192_ed69);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Mask variants a whole-clip prior cycles through (its fill costs more than an epoch's
/// training steps, so it is computed once per variant and kept).
pub const PRIOR_VARIANTS: u64 = 8;

/// One clip under one training mask, with its whole-clip fills.
#[derive(Clone, Debug)]
pub struct MaskedClip {
    pub mask: Mask,
    pub fills: PriorFills,
}

/// The training masks (and prior fills) of each mask variant, made when first needed.
/// By default a whole-clip prior cycles through [`PRIOR_VARIANTS`] variants and any other
/// prior gives every epoch a variant of its own (and nothing is kept); [`MaskCache::cycling`]
/// sets the cycle's length for any prior.
#[derive(Default)]
pub struct MaskCache {
    variants: std::collections::HashMap<u64, Vec<MaskedClip>>,
    cycle: Option<u64>,
    family: MaskFamily,
}

impl MaskCache {
    /// A cache whose epochs cycle through `n` (at least 1) mask variants: epoch `e` uses
    /// variant `e mod n`, with every prior. The masks are those the default draws for the
    /// same variants.
    pub fn cycling(n: u64) -> MaskCache {
        MaskCache {
            variants: Default::default(),
            cycle: Some(n.max(1)),
            family: MaskFamily::Mixed,
        }
    }

    /// The same cache drawing its masks from `family`.
    pub fn with_family(mut self, family: MaskFamily) -> MaskCache {
        self.family = family;
        self
    }

    /// The variant an epoch uses.
    fn variant_of(&self, norm: &Normalisation, epoch: usize) -> u64 {
        match self.cycle {
            Some(n) => epoch as u64 % n,
            None if PriorFills::needed(norm) => epoch as u64 % PRIOR_VARIANTS,
            None => epoch as u64,
        }
    }

    /// Whether made variants are kept (else only the last one is).
    fn keeps(&self, norm: &Normalisation) -> bool {
        self.cycle.is_some() || PriorFills::needed(norm)
    }

    fn masked(
        &mut self,
        clips: &[ClipData],
        layout: &Layout,
        norm: &Normalisation,
        seed: u64,
        variant: u64,
    ) -> Result<&[MaskedClip]> {
        if !self.variants.contains_key(&variant) {
            let mut rng = Rng::new(stream_seed(seed, 4, variant));
            let masks: Vec<Mask> = clips
                .iter()
                .map(|c| {
                    family_mask(
                        c.positions.frames,
                        c.positions.points,
                        self.family,
                        &mut rng,
                    )
                })
                .collect();
            let fills = parallel_fills(clips, &masks, layout, norm)?;
            let made = masks
                .into_iter()
                .zip(fills)
                .map(|(mask, fills)| MaskedClip { mask, fills })
                .collect();
            if !self.keeps(norm) {
                self.variants.clear();
            }
            self.variants.insert(variant, made);
        }
        Ok(self.variants.get(&variant).map_or(&[], Vec::as_slice))
    }
}

/// The prior fills of clips under their masks, spread over the machine's cores.
fn parallel_fills(
    clips: &[ClipData],
    masks: &[Mask],
    layout: &Layout,
    norm: &Normalisation,
) -> Result<Vec<PriorFills>> {
    if !PriorFills::needed(norm) {
        return Ok(vec![PriorFills::default(); clips.len()]);
    }
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<Result<PriorFills>>>> = (0..clips.len())
        .map(|_| std::sync::Mutex::new(None))
        .collect();
    std::thread::scope(|scope| {
        for _ in 0..threads.min(clips.len()) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(c) = clips.get(i) else { break };
                let r = PriorFills::of(norm, layout, &c.positions, &masks[i])
                    .map_err(|e| Error::Invalid(format!("prior fill of clip {}: {e}", c.name)));
                if let Ok(mut slot) = results[i].lock() {
                    *slot = Some(r);
                }
            });
        }
    });
    results
        .into_iter()
        .zip(clips)
        .map(|(r, c)| {
            r.into_inner().ok().flatten().unwrap_or_else(|| {
                Err(Error::Invalid(format!("no prior fill for clip {}", c.name)))
            })
        })
        .collect()
}

/// The training windows of one epoch: each clip under its mask of the epoch's variant (a new
/// one every epoch, or one of [`PRIOR_VARIANTS`] with a whole-clip prior), cut into
/// non-overlapping windows from a random phase. Depends only on `(seed, epoch)` and the clips.
pub fn epoch_windows(
    clips: &[ClipData],
    cache: &mut MaskCache,
    layout: &Layout,
    norm: &Normalisation,
    window: usize,
    seed: u64,
    epoch: usize,
) -> Result<Windows> {
    let variant = cache.variant_of(norm, epoch);
    let masked = cache.masked(clips, layout, norm, seed, variant)?;
    let mut rng = Rng::new(stream_seed(seed, 1, epoch as u64));
    let mut out = Windows::new(window, layout.points(), norm);
    for (k, (c, m)) in clips.iter().zip(masked).enumerate() {
        let p = &c.positions;
        if p.frames < window {
            continue;
        }
        let phase = rng.below(window.min(p.frames - window + 1));
        let starts = (phase..=p.frames - window).step_by(window);
        out.push_clip(layout, norm, k, p, &m.mask, &m.fills, starts)
            .map_err(|e| Error::Invalid(format!("training clip {}: {e}", c.name)))?;
    }
    Ok(out)
}

/// The validation windows: fixed masks (seeded by the clip's name alone, not by the training
/// seed), non-overlapping windows from frame 0, so every run and epoch is scored alike.
pub fn validation_windows(
    clips: &[ClipData],
    layout: &Layout,
    norm: &Normalisation,
    window: usize,
) -> Result<Windows> {
    validation_windows_of(clips, layout, norm, window, MaskFamily::Mixed)
}

/// [`validation_windows`] with masks of `family` (seeded by the clip's name and the family).
pub fn validation_windows_of(
    clips: &[ClipData],
    layout: &Layout,
    norm: &Normalisation,
    window: usize,
    family: MaskFamily,
) -> Result<Windows> {
    let mut out = Windows::new(window, layout.points(), norm);
    let masks: Vec<Mask> = clips
        .iter()
        .map(|c| {
            let mut rng = Rng::new(masks::mask_seed(&c.name, "validation", family.name()));
            family_mask(c.positions.frames, c.positions.points, family, &mut rng)
        })
        .collect();
    let fills = parallel_fills(clips, &masks, layout, norm)?;
    for (k, ((c, mask), fill)) in clips.iter().zip(&masks).zip(&fills).enumerate() {
        let p = &c.positions;
        if p.frames < window {
            continue;
        }
        let starts = (0..=p.frames - window).step_by(window);
        out.push_clip(layout, norm, k, p, mask, fill, starts)
            .map_err(|e| Error::Invalid(format!("validation clip {}: {e}", c.name)))?;
    }
    Ok(out)
}

/// A random order of `0..n` (Fisher–Yates).
pub fn shuffled(n: usize, rng: &mut Rng) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = rng.below(i + 1);
        v.swap(i, j);
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clip_at_another_speed_keeps_its_poses_on_another_time_course() {
        let clip = ClipData {
            name: "16_11".into(),
            positions: load_clip(&mab_motion::cmu::data_dir(), "16_11", 120.0).unwrap(),
        };
        let fast = at_speed(&clip, 1.25);
        assert_eq!(fast.name, "16_11 at 1.25x");
        let p = &clip.positions;
        assert_eq!(
            fast.positions.frames,
            ((p.frames - 1) as f64 / 1.25) as usize + 1
        );
        // Frame 4 of the fast clip is frame 5 of the clip; frame 1 lies a quarter of the way
        // from its frame 1 to its frame 2.
        assert_eq!(fast.positions.frame(4), p.frame(5));
        for (k, v) in fast.positions.frame(1).iter().enumerate() {
            let want = p.frame(1)[k] + 0.25 * (p.frame(2)[k] - p.frame(1)[k]);
            assert!((v - want).abs() < 1e-12);
        }
        let slow = at_speed(&clip, 0.8);
        assert_eq!(
            slow.positions.frames,
            ((p.frames - 1) as f64 / 0.8 + 1e-9) as usize + 1
        );
        assert_eq!(slow.positions.frame(5), p.frame(4));
    }

    #[test]
    fn a_mirrored_clip_swaps_sides_flips_x_and_keeps_bone_lengths() {
        let Ok(positions) = load_clip(&data_dir(None), "16_11", 120.0) else {
            panic!("the shared CMU data (16_11)");
        };
        let clip = ClipData {
            name: "16_11".into(),
            positions: positions.slice_frames(0, 50),
        };
        let m = mirrored(&clip);
        assert_eq!(m.name, "16_11 mirrored");
        let (l, r) = (20, 27); // lwrist, rwrist
        assert_eq!(masks::CMU_JOINTS[l], "lwrist");
        assert_eq!(masks::CMU_JOINTS[r], "rwrist");
        let flipped = |v: &[f64]| [-v[0], v[1], v[2]];
        assert_eq!(m.positions.xyz(7, l), flipped(clip.positions.xyz(7, r)));
        // The spine has no twin: it is only flipped.
        assert_eq!(m.positions.xyz(7, 11), flipped(clip.positions.xyz(7, 11)));
        let all = Mask::all_observed(50, 31);
        let parents = masks::CMU_PARENTS.to_vec();
        let before = mab_motion::metrics::median_bone_lengths(&clip.positions, &all, &parents);
        let after = mab_motion::metrics::median_bone_lengths(&m.positions, &all, &parents);
        // The same bones, the left ones now on the right.
        let sorted = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v
        };
        for (x, y) in sorted(before.unwrap()).iter().zip(sorted(after.unwrap())) {
            assert!((x - y).abs() < 1e-9, "{x} vs {y}");
        }
        let back = mirrored(&m);
        assert_eq!(back.positions, clip.positions);
    }

    #[test]
    fn long_gap_masks_hide_only_long_runs_and_names_parse() {
        let mut rng = Rng::new(11);
        let mask = family_mask(8 * MASK_CHUNK, 31, MaskFamily::LongGaps, &mut rng);
        assert!(mask.missing_count() > 0);
        for p in 0..31 {
            for (first, last) in mask.gaps(p) {
                assert!(
                    last - first + 1 >= 40,
                    "point {p}: a gap of {first}..={last}"
                );
            }
        }
        for f in [
            MaskFamily::Mixed,
            MaskFamily::PaperOnly,
            MaskFamily::LongGaps,
        ] {
            assert_eq!(MaskFamily::parse(f.name()), Some(f));
        }
        assert_eq!(MaskFamily::parse("c"), None);
    }
}
