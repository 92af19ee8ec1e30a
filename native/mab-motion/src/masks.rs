//! Occlusion masks of the benchmark protocols (PROTOCOL.md, protocols A, B and C), the CMU
//! 31-joint layout they refer to, and the seeded generator that draws them.
//!
//! Everything here is part of the published figures: a mask depends only on the clip name,
//! the protocol, the setting and the number of frames and points, through [`mask_seed`] and
//! [`Rng`]. Changing the hash, the generator or the order in which draws are made changes
//! every figure in the README, so treat them as frozen; add a new protocol rather than
//! editing one.

use crate::{Error, Mask, Result};
use std::fmt;
use std::str::FromStr;

/// The 31 CMU joints in the order used everywhere (PROTOCOL.md): the root, then the ASF
/// `:bonedata` order. A joint's position is the root's position or its bone's end.
pub const CMU_JOINTS: [&str; 31] = [
    "root",
    "lhipjoint",
    "lfemur",
    "ltibia",
    "lfoot",
    "ltoes",
    "rhipjoint",
    "rfemur",
    "rtibia",
    "rfoot",
    "rtoes",
    "lowerback",
    "upperback",
    "thorax",
    "lowerneck",
    "upperneck",
    "head",
    "lclavicle",
    "lhumerus",
    "lradius",
    "lwrist",
    "lhand",
    "lfingers",
    "lthumb",
    "rclavicle",
    "rhumerus",
    "rradius",
    "rwrist",
    "rhand",
    "rfingers",
    "rthumb",
];

/// Parent of each of [`CMU_JOINTS`], from the CMU ASF `:hierarchy` (identical in every
/// subject's file). Bone `j` runs from its parent's position to joint `j`'s position.
pub const CMU_PARENTS: [Option<usize>; 31] = [
    None,     // root
    Some(0),  // lhipjoint
    Some(1),  // lfemur
    Some(2),  // ltibia
    Some(3),  // lfoot
    Some(4),  // ltoes
    Some(0),  // rhipjoint
    Some(6),  // rfemur
    Some(7),  // rtibia
    Some(8),  // rfoot
    Some(9),  // rtoes
    Some(0),  // lowerback
    Some(11), // upperback
    Some(12), // thorax
    Some(13), // lowerneck
    Some(14), // upperneck
    Some(15), // head
    Some(13), // lclavicle
    Some(17), // lhumerus
    Some(18), // lradius
    Some(19), // lwrist
    Some(20), // lhand
    Some(21), // lfingers
    Some(20), // lthumb
    Some(13), // rclavicle
    Some(24), // rhumerus
    Some(25), // rradius
    Some(26), // rwrist
    Some(27), // rhand
    Some(28), // rfingers
    Some(27), // rthumb
];

/// Frames per block in protocol A.
pub const BLOCK_FRAMES: usize = 10;
/// Frames per segment in protocol B.
pub const SEGMENT_FRAMES: usize = 120;
/// Joints dropped per segment in protocol B.
pub const JOINTS_PER_SEGMENT: usize = 6;

/// FNV-1a, 64 bits, over `clip`, a zero byte, `protocol`, a zero byte, `setting` (UTF-8).
/// The zero bytes keep `("ab", "c")` and `("a", "bc")` apart.
pub fn mask_seed(clip: &str, protocol: &str, setting: &str) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut h = OFFSET;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= u64::from(*b);
            h = h.wrapping_mul(PRIME);
        }
    };
    eat(clip.as_bytes());
    eat(&[0]);
    eat(protocol.as_bytes());
    eat(&[0]);
    eat(setting.as_bytes());
    h
}

/// xoshiro256** (Blackman & Vigna, 2018), its state seeded from one `u64` by four steps of
/// splitmix64 (the seeding its authors recommend; it never yields the all-zero state).
///
/// Written out here rather than taken from a crate so that the masks, and with them the
/// benchmark figures, can never move with a dependency's version.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Rng { s }
    }

    /// The full state, for checkpoints that must resume the same sequence.
    pub fn state(&self) -> [u64; 4] {
        self.s
    }

    /// A generator continuing from a saved [`Rng::state`]. The all-zero state (which would
    /// only ever yield zeros) becomes `Rng::new(0)`.
    pub fn from_state(s: [u64; 4]) -> Self {
        if s == [0; 4] {
            return Rng::new(0);
        }
        Rng { s }
    }

    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)`, from the top 53 bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `0..n` without modulo bias (Lemire's multiply-and-reject); `0` when `n` is 0.
    pub fn below(&mut self, n: usize) -> usize {
        let n = n as u64;
        if n == 0 {
            return 0;
        }
        let threshold = n.wrapping_neg() % n;
        loop {
            let m = u128::from(self.next_u64()) * u128::from(n);
            if (m as u64) >= threshold {
                return (m >> 64) as usize;
            }
        }
    }

    /// `k` distinct items of `items` in random order (a partial Fisher–Yates shuffle, which
    /// reorders `items`); all of them when `k >= items.len()`.
    pub fn choose<T: Copy>(&mut self, items: &mut [T], k: usize) -> Vec<T> {
        let k = k.min(items.len());
        for i in 0..k {
            let j = i + self.below(items.len() - i);
            items.swap(i, j);
        }
        items[..k].to_vec()
    }
}

fn non_root_points(points: usize) -> Vec<usize> {
    (1..points.max(1)).collect()
}

/// Marks `point` missing in `start..start + len` (clipped to the mask).
fn drop_run(mask: &mut Mask, point: usize, start: usize, len: usize) {
    let end = (start + len).min(mask.frames);
    for f in start..end {
        mask.set(f, point, false);
    }
}

/// Protocol A: blocks of [`BLOCK_FRAMES`] frames (the last may be shorter); each (block,
/// non-root point) is dropped for the whole block with probability `rate`.
///
/// Draws: one [`Rng::next_f64`] per pair, blocks in time order, points in index order within a
/// block; a pair is dropped when the draw is below `rate` (so a rate ≤ 0 or NaN drops nothing,
/// a rate ≥ 1 everything but the root). Point 0 is the root and is never dropped.
pub fn protocol_a(frames: usize, points: usize, rate: f64, seed: u64) -> Mask {
    let mut mask = Mask::all_observed(frames, points);
    let mut rng = Rng::new(seed);
    for start in (0..frames).step_by(BLOCK_FRAMES) {
        for p in non_root_points(points) {
            if rng.next_f64() < rate {
                drop_run(&mut mask, p, start, BLOCK_FRAMES);
            }
        }
    }
    mask
}

/// Protocol B: segments of [`SEGMENT_FRAMES`] frames (the last may be shorter); in each,
/// [`JOINTS_PER_SEGMENT`] distinct non-root points (all of them when there are fewer) are each
/// dropped for one run of `min(gap, segment length)` frames starting uniformly at random such
/// that the run fits in the segment.
///
/// Draws per segment, in time order: the points ([`Rng::choose`] over `1..points`, a fresh
/// list each segment), then one start per chosen point in the order chosen.
pub fn protocol_b(frames: usize, points: usize, gap: usize, seed: u64) -> Mask {
    let mut mask = Mask::all_observed(frames, points);
    let mut rng = Rng::new(seed);
    for start in (0..frames).step_by(SEGMENT_FRAMES) {
        let len = SEGMENT_FRAMES.min(frames - start);
        let run = gap.min(len);
        let mut candidates = non_root_points(points);
        let chosen = rng.choose(&mut candidates, JOINTS_PER_SEGMENT);
        for p in chosen {
            let offset = rng.below(len - run + 1);
            drop_run(&mut mask, p, start + offset, run);
        }
    }
    mask
}

/// The hard cases of protocol C, for the CMU 31-joint layout.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum HardCase {
    /// One limb from its middle joint outwards missing for [`HardCase::LIMB_FRAMES`] frames.
    Limb,
    /// The root and 3 other joints missing together for [`HardCase::ROOT_FRAMES`] frames.
    Root,
    /// 4 joints missing over the first [`HardCase::EDGE_FRAMES`] frames, 4 others over the
    /// last.
    Edges,
    /// 24 of the 30 non-root joints missing together for [`HardCase::DENSE_FRAMES`] frames.
    Dense,
}

named_enum!(HardCase parse "hard case" {
    Limb => "limb",
    Root => "root",
    Edges => "edges",
    Dense => "dense",
});

impl HardCase {
    pub const LIMB_FRAMES: usize = 60;
    pub const ROOT_FRAMES: usize = 30;
    pub const EDGE_FRAMES: usize = 30;
    pub const DENSE_FRAMES: usize = 20;
    /// The limbs of the `limb` case, in the order the draw indexes them: left arm, right arm
    /// (elbow to fingertips), left leg, right leg (knee to toes).
    pub const LIMBS: [[usize; 6]; 2] = [[18, 19, 20, 21, 22, 23], [25, 26, 27, 28, 29, 30]];
    pub const LEGS: [[usize; 4]; 2] = [[2, 3, 4, 5], [7, 8, 9, 10]];
}

/// Protocol C: one mask of `case` for a clip of `frames` frames of the 31 CMU joints.
///
/// Draws: `limb`: the limb (`below(4)`: left arm, right arm, left leg, right leg), then the
/// start; `root`: 3 points ([`Rng::choose`] over 1..31), then the start; `edges`: one
/// [`Rng::choose`] of 8 points over 1..31, the first 4 for the start of the clip and the other
/// 4 for its end; `dense`: 24 points by [`Rng::choose`] over 1..31, then the start. Starts are
/// uniform over the positions where the run fits.
///
/// Short clips: a run longer than the clip covers the whole clip. In `edges`, when the clip has
/// fewer than 60 frames the two windows (each `min(30, frames)` long) overlap; they still hold
/// different joints. The edge joints are drawn among the non-root joints, as in A and B.
pub fn protocol_c(frames: usize, case: HardCase, seed: u64) -> Mask {
    let points = CMU_JOINTS.len();
    let mut mask = Mask::all_observed(frames, points);
    let mut rng = Rng::new(seed);
    let mut candidates = non_root_points(points);
    let random_run = |rng: &mut Rng, mask: &mut Mask, joints: &[usize], len: usize| {
        let run = len.min(frames);
        let start = rng.below(frames - run + 1);
        for p in joints {
            drop_run(mask, *p, start, run);
        }
    };
    match case {
        HardCase::Limb => {
            let limb = rng.below(4);
            let joints: Vec<usize> = match limb {
                0 | 1 => HardCase::LIMBS[limb].to_vec(),
                _ => HardCase::LEGS[limb - 2].to_vec(),
            };
            random_run(&mut rng, &mut mask, &joints, HardCase::LIMB_FRAMES);
        }
        HardCase::Root => {
            let mut joints = rng.choose(&mut candidates, 3);
            joints.push(0);
            random_run(&mut rng, &mut mask, &joints, HardCase::ROOT_FRAMES);
        }
        HardCase::Edges => {
            let joints = rng.choose(&mut candidates, 8);
            let run = HardCase::EDGE_FRAMES.min(frames);
            for (i, p) in joints.iter().enumerate() {
                let start = if i < 4 { 0 } else { frames - run };
                drop_run(&mut mask, *p, start, run);
            }
        }
        HardCase::Dense => {
            let joints = rng.choose(&mut candidates, 24);
            random_run(&mut rng, &mut mask, &joints, HardCase::DENSE_FRAMES);
        }
    }
    mask
}

/// The benchmark's three protocols.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Protocol {
    A,
    B,
    C,
}

named_enum!(
    /// `"A"`, `"B"` or `"C"`; part of the mask seed.
    Protocol {
        A => "A",
        B => "B",
        C => "C",
    }
);

impl Protocol {
    pub fn description(self) -> &'static str {
        match self {
            Protocol::A => "random missing joints (10-frame blocks)",
            Protocol::B => "long gaps (6 joints per 120-frame segment)",
            Protocol::C => "hard cases",
        }
    }

    /// The settings the benchmark runs, in report order.
    pub fn settings(self) -> Vec<Setting> {
        match self {
            Protocol::A => [0.1, 0.3, 0.5]
                .into_iter()
                .map(|rate| Setting::Random { rate })
                .collect(),
            Protocol::B => [40, 80, 120]
                .into_iter()
                .map(|gap| Setting::LongGap { gap })
                .collect(),
            Protocol::C => HardCase::ALL.into_iter().map(Setting::Hard).collect(),
        }
    }

    /// Whether the protocol only exists for the CMU 31-joint layout.
    pub fn needs_cmu_layout(self) -> bool {
        self == Protocol::C
    }
}

impl FromStr for Protocol {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "A" | "a" => Ok(Protocol::A),
            "B" | "b" => Ok(Protocol::B),
            "C" | "c" => Ok(Protocol::C),
            _ => Err(Error::Invalid(format!(
                "unknown protocol {s:?} (A, B or C)"
            ))),
        }
    }
}

/// One setting of one protocol.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum Setting {
    /// Protocol A with drop probability `rate`.
    Random { rate: f64 },
    /// Protocol B with runs of `gap` frames.
    LongGap { gap: usize },
    /// Protocol C.
    Hard(HardCase),
}

impl Setting {
    pub fn protocol(&self) -> Protocol {
        match self {
            Setting::Random { .. } => Protocol::A,
            Setting::LongGap { .. } => Protocol::B,
            Setting::Hard(_) => Protocol::C,
        }
    }

    /// The name used in reports and in the mask seed: `"10%"`, `"30%"`, `"50%"` for A (the
    /// rate rounded to a whole percent), the gap in frames (`"40"`, `"80"`, `"120"`) for B, the
    /// case (`"limb"`, ...) for C.
    pub fn name(&self) -> String {
        match self {
            Setting::Random { rate } => format!("{:.0}%", rate * 100.0),
            Setting::LongGap { gap } => gap.to_string(),
            Setting::Hard(case) => case.name().to_string(),
        }
    }

    /// The mask of this setting for the clip called `clip` (its name, e.g. `"02_01"`, which
    /// with the protocol and the setting name seeds the draw).
    pub fn mask(&self, clip: &str, frames: usize, points: usize) -> Result<Mask> {
        let seed = mask_seed(clip, self.protocol().name(), &self.name());
        match *self {
            Setting::Random { rate } => {
                if !(0.0..=1.0).contains(&rate) {
                    return Err(Error::Invalid(format!("drop rate {rate} is not in [0, 1]")));
                }
                Ok(protocol_a(frames, points, rate, seed))
            }
            Setting::LongGap { gap } => Ok(protocol_b(frames, points, gap, seed)),
            Setting::Hard(case) => {
                if points != CMU_JOINTS.len() {
                    return Err(Error::Invalid(format!(
                        "protocol C is defined for the 31 CMU joints, not {points} points"
                    )));
                }
                Ok(protocol_c(frames, case, seed))
            }
        }
    }
}

impl fmt::Display for Setting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// The mask for `setting` of `protocol` (which must be the setting's own protocol).
pub fn mask_for(
    protocol: Protocol,
    setting: &Setting,
    clip: &str,
    frames: usize,
    points: usize,
) -> Result<Mask> {
    if setting.protocol() != protocol {
        return Err(Error::Invalid(format!(
            "setting {} belongs to protocol {}, not {}",
            setting.name(),
            setting.protocol(),
            protocol
        )));
    }
    setting.mask(clip, frames, points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_and_xoshiro_match_reference_values() {
        // splitmix64 from state 0: first output of Vigna's reference implementation.
        let mut s = 0u64;
        assert_eq!(splitmix64(&mut s), 0xe220_a839_7b1d_cdaf);
        // xoshiro256** with state (1, 2, 3, 4): reference outputs 11520, 0, 1509978240.
        let mut r = Rng { s: [1, 2, 3, 4] };
        assert_eq!(r.next_u64(), 11520);
        assert_eq!(r.next_u64(), 0);
        assert_eq!(r.next_u64(), 1_509_978_240);
    }

    #[test]
    fn fnv1a_matches_reference_value() {
        // FNV-1a 64 of "a" is 0xaf63dc4c8601ec8c; our layout adds two zero bytes.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in b"a" {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x100_0000_01b3);
        }
        assert_eq!(h, 0xaf63_dc4c_8601_ec8c);
        assert_ne!(mask_seed("ab", "c", ""), mask_seed("a", "bc", ""));
    }

    #[test]
    fn below_stays_in_range_and_covers_it() {
        let mut r = Rng::new(7);
        let mut seen = [0usize; 5];
        for _ in 0..5000 {
            let v = r.below(5);
            assert!(v < 5);
            seen[v] += 1;
        }
        assert!(seen.iter().all(|c| *c > 850 && *c < 1150), "{seen:?}");
        assert_eq!(r.below(0), 0);
    }

    #[test]
    fn cmu_parents_precede_children() {
        for (j, p) in CMU_PARENTS.iter().enumerate() {
            match p {
                None => assert_eq!(j, 0),
                Some(p) => assert!(*p < j),
            }
        }
    }
}
