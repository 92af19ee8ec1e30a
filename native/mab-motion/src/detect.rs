//! Occlusion detectors on world positions: ranges of frames where a point looks wrong.
//!
//! Three kinds, each judged against the take itself rather than fixed physical limits (a
//! boxing take and a walk have very different accelerations):
//! - [`Kind::Spike`]: the point jumps off its own smooth path: its distance from the cubic
//!   through the two frames on either side is far above its distribution in the take, as a
//!   robust z-score `(r − median) / (1.4826 · MAD)`, and the distance is at least
//!   `spike_min_jump` metres. (A plain acceleration threshold flags
//!   every heel strike of a walk; this residual is a fourth difference, near zero for any
//!   smooth motion and about the jump's size for a glitch.)
//!   The spread is floored at a tenth of the whole take's, so a point that barely moves (MAD
//!   near 0) does not turn its sensor noise into spikes.
//! - [`Kind::Frozen`]: the point stands still (speed under `frozen_speed`) for at least
//!   `frozen_min_frames` frames while every skeleton neighbour (parent and children) moves
//!   faster than `neighbour_speed`: a marker that a tracker kept at its last position. Requiring
//!   all neighbours to move keeps a planted foot (whose toes stand still too) from counting.
//! - [`Kind::BoneLength`]: the distance to the parent point departs from its median over the
//!   take by more than both `bone_relative` (a fraction) and `bone_absolute` (metres).
//!
//! Missing entries (mask 0) are never read and never flagged. Ranges are `(point, first, last)`
//! with frames 0-based and inclusive (DESIGN.md's range form); consecutive flagged frames of
//! one point and kind merge, and a range's score is the largest score inside it (z-score for
//! spikes, the neighbours' mean speed over the point's for frozen points, the relative
//! deviation for bone lengths).
//!
//! [`detect_take`] is the detection of a take in rotation form, the one use case that
//! `mab repair --detect` and libmab's `mab_detect_poses` (the Blender add-on's Detect) share:
//! positions by forward kinematics, the rules of which points count, and ranges on bones.

use crate::kinematics::{self, Forward, Pose, PoseSource};
use crate::skeleton::{PointKind, Skeleton};
use crate::{Error, Mask, Positions, Result};

#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Kind {
    Spike,
    Frozen,
    BoneLength,
}

named_enum!(
    /// The name used in DESIGN.md's JSON range form.
    Kind {
        Spike => "spike",
        Frozen => "frozen",
        BoneLength => "bone_length",
    }
);

/// Thresholds; the defaults are what the tests on CMU takes were tuned against.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectOptions {
    pub spikes: bool,
    /// Robust z-score of the off-path distance above which a frame is a spike...
    pub spike_threshold: f64,
    /// ...when the point is also this many metres off its smooth path (sensor jitter is far
    /// below; a glitch worth repairing is not).
    pub spike_min_jump: f64,
    pub frozen: bool,
    /// Metres per second under which a point counts as still.
    pub frozen_speed: f64,
    /// Metres per second every neighbour must exceed for a still point to count as frozen.
    pub neighbour_speed: f64,
    /// Shortest run of still frames that counts.
    pub frozen_min_frames: usize,
    pub bone_lengths: bool,
    /// Fraction of the median length a bone may depart from.
    pub bone_relative: f64,
    /// Metres a bone may depart from its median length.
    pub bone_absolute: f64,
}

impl Default for DetectOptions {
    fn default() -> Self {
        DetectOptions {
            spikes: true,
            spike_threshold: 12.0,
            spike_min_jump: 0.02,
            frozen: true,
            frozen_speed: 0.01,
            neighbour_speed: 0.3,
            frozen_min_frames: 8,
            bone_lengths: true,
            bone_relative: 0.1,
            bone_absolute: 0.01,
        }
    }
}

impl DetectOptions {
    pub fn validate(&self) -> Result<()> {
        let checks = [
            ("spike_threshold", self.spike_threshold),
            ("spike_min_jump", self.spike_min_jump),
            ("frozen_speed", self.frozen_speed),
            ("neighbour_speed", self.neighbour_speed),
            ("bone_relative", self.bone_relative),
            ("bone_absolute", self.bone_absolute),
        ];
        for (name, v) in checks {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::Invalid(format!(
                    "detect option {name} must be finite and not negative, not {v}"
                )));
            }
        }
        if self.frozen_min_frames < 2 {
            return Err(Error::Invalid(format!(
                "detect option frozen_min_frames must be at least 2, not {}",
                self.frozen_min_frames
            )));
        }
        Ok(())
    }
}

/// One suspicious range: `point` in frames `first..=last`.
#[derive(Clone, Debug, PartialEq)]
pub struct Range {
    pub point: usize,
    pub first: usize,
    pub last: usize,
    pub kind: Kind,
    pub score: f64,
}

/// Runs the enabled detectors (see the module docs). `parents` has one entry per point;
/// `mask` (`None` = all observed) has the shape of `positions`; `fps` converts per-frame
/// motion into metres per second. Ranges come sorted by point, then first frame, then kind.
pub fn detect(
    positions: &Positions,
    mask: Option<&Mask>,
    parents: &[Option<usize>],
    fps: f64,
    opts: &DetectOptions,
) -> Result<Vec<Range>> {
    opts.validate()?;
    let (frames, points) = (positions.frames, positions.points);
    if positions.data.len() != frames * points * 3 {
        return Err(Error::Shape(format!(
            "{} position values for {frames} frames x {points} points x 3",
            positions.data.len()
        )));
    }
    if parents.len() != points {
        return Err(Error::Shape(format!(
            "{} parents for {points} points",
            parents.len()
        )));
    }
    for (i, p) in parents.iter().enumerate() {
        if let Some(p) = *p {
            if p >= points || p == i {
                return Err(Error::Invalid(format!(
                    "point {i} has parent {p}, out of range or itself"
                )));
            }
        }
    }
    if !(fps.is_finite() && fps > 0.0) {
        return Err(Error::Invalid(format!("frame rate {fps} must be positive")));
    }
    let all = Mask::all_observed(frames, points);
    let mask = mask.unwrap_or(&all);
    mask.check_shape(positions)?;
    for f in 0..frames {
        for p in 0..points {
            if mask.observed(f, p) {
                if let Some(v) = positions.xyz(f, p).iter().find(|v| !v.is_finite()) {
                    return Err(Error::Invalid(format!(
                        "observed point {p} in frame {f} holds {v}"
                    )));
                }
            }
        }
    }
    let mut out = Vec::new();
    if opts.spikes {
        spikes(positions, mask, opts, &mut out);
    }
    if opts.frozen {
        frozen(positions, mask, parents, fps, opts, &mut out);
    }
    if opts.bone_lengths {
        bone_lengths(positions, mask, parents, opts, &mut out);
    }
    out.sort_by(|a, b| {
        (a.point, a.first, a.kind as u8)
            .cmp(&(b.point, b.first, b.kind as u8))
            .then(a.last.cmp(&b.last))
    });
    Ok(out)
}

/// One suspicious range of a take, on the bone (joint) whose rotation moves the point that
/// looks wrong: `joint` in frames `first..=last`.
#[derive(Clone, Debug, PartialEq)]
pub struct BoneRange {
    pub joint: usize,
    pub first: usize,
    pub last: usize,
    pub kind: Kind,
    pub score: f64,
}

/// Points nearer their parent point than this at rest (metres) sit on it: the zeroed offsets
/// of cgspeed files. Such a point repeats its parent and measures nothing of its own.
const ON_PARENT: f64 = 1e-6;

/// The joint whose rotation moves each of the skeleton's points: an end point's own joint, a
/// joint origin's parent (the root's origin: the root, by its translation).
pub fn moving_joints(skel: &Skeleton) -> Vec<usize> {
    skel.points()
        .iter()
        .map(|p| match p.kind {
            PointKind::End => p.joint,
            PointKind::Origin => skel.joints[p.joint].parent.unwrap_or(p.joint),
        })
        .collect()
}

/// Which points of a take are measurements, `(frames, points)`: a point is read only in frames
/// where the joint that moves it and every joint above that one are keyed (`keyed` is
/// `(frames, joints)`, `true` = keyed; `None` = all keyed), and never when it sits on its
/// parent point at rest.
pub fn measured_points(skel: &Skeleton, keyed: Option<&Mask>, frames: usize) -> Result<Mask> {
    let joints = skel.joints.len();
    if let Some(k) = keyed {
        if k.frames != frames || k.points != joints || k.data.len() != frames * joints {
            return Err(Error::Shape(format!(
                "key mask is {} frames x {} joints ({} values); the take has {frames} frames \
                 x {joints} joints",
                k.frames,
                k.points,
                k.data.len()
            )));
        }
    }
    let moved_by = moving_joints(skel);
    let rest = kinematics::rest_point_lengths(skel)?;
    let parents: Vec<Option<usize>> = skel.points().iter().map(|p| p.parent).collect();
    let mut out = Mask::all_observed(frames, moved_by.len());
    // Per frame, whether each joint and all joints above it are keyed (parents come first).
    let mut chain = vec![true; joints];
    for f in 0..frames {
        for (j, joint) in skel.joints.iter().enumerate() {
            let own = keyed.is_none_or(|k| k.observed(f, j));
            chain[j] = own && joint.parent.is_none_or(|p| chain[p]);
        }
        for (p, &j) in moved_by.iter().enumerate() {
            let on_parent = parents[p].is_some() && rest[p] < ON_PARENT;
            out.set(f, p, chain[j] && !on_parent);
        }
    }
    Ok(out)
}

/// The detection of a take in rotation form (what `mab repair --detect` and the Blender
/// add-on's Detect run):
/// - held keys (with `opts.frozen`): a joint whose rotation repeats bit for bit from one keyed
///   frame to the next for at least `opts.frozen_min_frames` frames is [`Kind::Frozen`] there,
///   scored by its length (captured motion never repeats a float for long: noise alone moves
///   it; a solver holding its last good value does). A joint that holds for 90% of the take or
///   more is unanimated rather than frozen and is left out;
/// - the detectors of [`detect`] on the skeleton's points by forward kinematics of `poses`,
///   read only where [`measured_points`] says so (`keyed`: `(frames, joints)`, `true` = the
///   joint has its key in that frame, `None` = every key there), each range reported on the
///   joint that moves its point ([`moving_joints`]). Such a range is dropped where the same
///   joint or one above it holds its keys over overlapping frames (the edges of a held value
///   jolt every point below), or has a range of the same kind (a wrong forearm moves every
///   point of the hand; two points moved by one bone give one range). Where these overlap, the
///   one higher up the chain is kept, then the earlier, the longer, the higher scored.
///
/// Ranges come sorted by joint, then first frame, then kind.
pub fn detect_take<P: PoseSource + ?Sized>(
    skel: &Skeleton,
    poses: &P,
    keyed: Option<&Mask>,
    fps: f64,
    opts: &DetectOptions,
) -> Result<Vec<BoneRange>> {
    opts.validate()?;
    let frames = poses.frames();
    let measured = measured_points(skel, keyed, frames)?;
    let mut fk = Forward::new(skel)?;
    let mut positions = Positions::zeros(frames, fk.points());
    let joints = skel.joints.len();
    let is_keyed = |f: usize, j: usize| keyed.is_none_or(|k| k.observed(f, j));
    // Per joint, per step f-1 -> f (index f-1): both frames keyed and the rotation unchanged.
    let mut held = vec![vec![false; frames.saturating_sub(1)]; joints];
    let (mut pose, mut previous) = (Pose::rest(skel), Pose::rest(skel));
    for f in 0..frames {
        poses.pose_into(f, &mut pose)?;
        fk.points_into(&pose, positions.frame_mut(f))
            .map_err(|e| Error::Shape(format!("frame {f}: {e}")))?;
        if f > 0 {
            for (j, steps) in held.iter_mut().enumerate() {
                steps[f - 1] = is_keyed(f - 1, j)
                    && is_keyed(f, j)
                    && pose.rotations[j] == previous.rotations[j];
            }
        }
        std::mem::swap(&mut pose, &mut previous);
    }
    let mut holds: Vec<BoneRange> = Vec::new();
    if opts.frozen {
        for (j, steps) in held.iter().enumerate() {
            let count = steps.iter().filter(|h| **h).count();
            if count as f64 >= 0.9 * steps.len().max(1) as f64 {
                continue;
            }
            // A run of held steps `first..=last` covers frames `first..=last + 1`.
            let mut runs = Vec::new();
            let scores: Vec<Option<f64>> = steps.iter().map(|h| h.then_some(0.0)).collect();
            push_runs(
                j,
                Kind::Frozen,
                &scores,
                opts.frozen_min_frames - 1,
                &mut runs,
            );
            holds.extend(runs.into_iter().map(|r| BoneRange {
                joint: j,
                first: r.first,
                last: r.last + 1,
                kind: Kind::Frozen,
                score: (r.last + 2 - r.first) as f64,
            }));
        }
    }
    let points = skel.points();
    let parents: Vec<Option<usize>> = points.iter().map(|p| p.parent).collect();
    let moved_by = moving_joints(skel);
    let found = detect(&positions, Some(&measured), &parents, fps, opts)?;
    let mut depth = vec![0usize; skel.joints.len()];
    for (j, joint) in skel.joints.iter().enumerate() {
        depth[j] = joint.parent.map_or(0, |p| depth[p] + 1);
    }
    let mut ranges: Vec<BoneRange> = found
        .into_iter()
        .map(|r| BoneRange {
            joint: moved_by[r.point],
            first: r.first,
            last: r.last,
            kind: r.kind,
            score: r.score,
        })
        .collect();
    // Higher up the chain first, then earlier, then longer, then higher scored: which range
    // stands for overlapping ones does not depend on the order of the skeleton's points (a
    // rig read from a file and the same rig in Blender list children differently).
    ranges.sort_by(|a, b| {
        (depth[a.joint], a.first, std::cmp::Reverse(a.last))
            .cmp(&(depth[b.joint], b.first, std::cmp::Reverse(b.last)))
            .then(b.score.total_cmp(&a.score))
    });
    let overlap = |a: &BoneRange, b: &BoneRange| a.first <= b.last && b.first <= a.last;
    let mut kept: Vec<BoneRange> = Vec::new();
    for r in ranges {
        let shadowed = holds
            .iter()
            .any(|h| overlap(h, &r) && is_at_or_above(skel, h.joint, r.joint))
            || kept.iter().any(|k| {
                k.kind == r.kind && overlap(k, &r) && is_at_or_above(skel, k.joint, r.joint)
            });
        if !shadowed {
            kept.push(r);
        }
    }
    kept.extend(holds);
    kept.sort_by(|a, b| {
        (a.joint, a.first, a.kind as u8, a.last).cmp(&(b.joint, b.first, b.kind as u8, b.last))
    });
    Ok(kept)
}

/// Whether joint `upper` is `joint` or one of its ancestors.
fn is_at_or_above(skel: &Skeleton, upper: usize, joint: usize) -> bool {
    let mut at = Some(joint);
    while let Some(j) = at {
        if j == upper {
            return true;
        }
        at = skel.joints[j].parent;
    }
    false
}

/// The median of `values` (sorted in place), 0 for none.
fn median(values: &mut [f64]) -> f64 {
    match values.is_empty() {
        true => 0.0,
        false => crate::metrics::median(values),
    }
}

/// Median and median absolute deviation.
fn median_mad(values: &[f64]) -> (f64, f64) {
    let mut v = values.to_vec();
    let m = median(&mut v);
    let mut dev: Vec<f64> = values.iter().map(|x| (x - m).abs()).collect();
    (m, median(&mut dev))
}

/// Turns per-frame scores (`None` = not flagged) into ranges of consecutive flagged frames.
fn push_runs(
    point: usize,
    kind: Kind,
    scores: &[Option<f64>],
    min_len: usize,
    out: &mut Vec<Range>,
) {
    let mut run: Option<(usize, f64)> = None;
    for (f, s) in scores.iter().enumerate() {
        match (s, run) {
            (Some(s), None) => run = Some((f, *s)),
            (Some(s), Some((start, best))) => run = Some((start, best.max(*s))),
            (None, Some((start, best))) => {
                if f - start >= min_len {
                    out.push(Range {
                        point,
                        first: start,
                        last: f - 1,
                        kind,
                        score: best,
                    });
                }
                run = None;
            }
            (None, None) => {}
        }
    }
    if let Some((start, best)) = run {
        if scores.len() - start >= min_len {
            out.push(Range {
                point,
                first: start,
                last: scores.len() - 1,
                kind,
                score: best,
            });
        }
    }
}

fn spikes(positions: &Positions, mask: &Mask, opts: &DetectOptions, out: &mut Vec<Range>) {
    let (frames, points) = (positions.frames, positions.points);
    if frames < 3 {
        return;
    }
    // Per point and frame, how far the point sits from the cubic through its two neighbours on
    // each side: smooth motion of any speed or acceleration leaves almost nothing (a fourth
    // difference), a one- or two-frame jump leaves about its own size.
    let mut accel: Vec<Vec<Option<f64>>> = vec![vec![None; frames]; points];
    let mut everything = Vec::new();
    if frames < 5 {
        return;
    }
    for (p, track) in accel.iter_mut().enumerate() {
        for (f, slot) in track.iter_mut().enumerate().take(frames - 2).skip(2) {
            if (f - 2..=f + 2).all(|k| mask.observed(k, p)) {
                let g = |k: usize| positions.get(k, p);
                let smooth = (4.0 * (g(f - 1) + g(f + 1)) - g(f - 2) - g(f + 2)) / 6.0;
                let r = (g(f) - smooth).length();
                *slot = Some(r);
                everything.push(r);
            }
        }
    }
    let (_, global_mad) = median_mad(&everything);
    let floor = (0.1 * global_mad).max(1e-9);
    for (p, track) in accel.iter().enumerate() {
        let values: Vec<f64> = track.iter().flatten().copied().collect();
        if values.len() < 10 {
            continue;
        }
        let (m, mad) = median_mad(&values);
        let spread = 1.4826 * mad.max(floor);
        let scores: Vec<Option<f64>> = track
            .iter()
            .map(|a| {
                a.filter(|a| *a > opts.spike_min_jump)
                    .map(|a| (a - m) / spread)
                    .filter(|z| *z > opts.spike_threshold)
            })
            .collect();
        push_runs(p, Kind::Spike, &scores, 1, out);
    }
}

fn frozen(
    positions: &Positions,
    mask: &Mask,
    parents: &[Option<usize>],
    fps: f64,
    opts: &DetectOptions,
    out: &mut Vec<Range>,
) {
    let (frames, points) = (positions.frames, positions.points);
    if frames < 2 {
        return;
    }
    let mut neighbours: Vec<Vec<usize>> = vec![Vec::new(); points];
    for (i, p) in parents.iter().enumerate() {
        if let Some(p) = *p {
            neighbours[i].push(p);
            neighbours[p].push(i);
        }
    }
    // Speed at frame f from the step f-1 → f (frame 0 takes the first step's).
    let speed = |f: usize, p: usize| -> Option<f64> {
        let (a, b) = if f == 0 { (0, 1) } else { (f - 1, f) };
        (mask.observed(a, p) && mask.observed(b, p))
            .then(|| (positions.get(b, p) - positions.get(a, p)).length() * fps)
    };
    for (p, around) in neighbours.iter().enumerate() {
        if around.is_empty() {
            continue;
        }
        let scores: Vec<Option<f64>> = (0..frames)
            .map(|f| {
                let own = speed(f, p)?;
                if own >= opts.frozen_speed {
                    return None;
                }
                let mut sum = 0.0;
                for &n in around {
                    let s = speed(f, n)?;
                    if s <= opts.neighbour_speed {
                        return None;
                    }
                    sum += s;
                }
                Some(sum / around.len() as f64 / own.max(1e-4))
            })
            .collect();
        push_runs(p, Kind::Frozen, &scores, opts.frozen_min_frames, out);
    }
}

fn bone_lengths(
    positions: &Positions,
    mask: &Mask,
    parents: &[Option<usize>],
    opts: &DetectOptions,
    out: &mut Vec<Range>,
) {
    let frames = positions.frames;
    for (p, parent) in parents.iter().enumerate() {
        let Some(q) = *parent else { continue };
        let lengths: Vec<Option<f64>> = (0..frames)
            .map(|f| {
                (mask.observed(f, p) && mask.observed(f, q))
                    .then(|| positions.get(f, p).distance(positions.get(f, q)))
            })
            .collect();
        let mut seen: Vec<f64> = lengths.iter().flatten().copied().collect();
        if seen.is_empty() {
            continue;
        }
        let m = median(&mut seen);
        // A bone of no length (two points on one spot) has no length to keep.
        if m <= 1e-6 {
            continue;
        }
        let limit = (opts.bone_relative * m).max(opts.bone_absolute);
        let scores: Vec<Option<f64>> = lengths
            .iter()
            .map(|l| {
                l.map(|l| (l - m).abs())
                    .filter(|d| *d > limit)
                    .map(|d| d / m)
            })
            .collect();
        push_runs(p, Kind::BoneLength, &scores, 1, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    /// Three points in a chain walking along x at 1 m/s with a small sway, 120 fps.
    fn walk(frames: usize) -> Positions {
        let mut p = Positions::zeros(frames, 3);
        for f in 0..frames {
            let t = f as f64 / 120.0;
            let sway = 0.05 * (6.0 * t).sin();
            p.set(f, 0, DVec3::new(t, 1.0, sway));
            p.set(f, 1, DVec3::new(t + 0.1 * (3.0 * t).cos(), 0.6, sway));
            p.set(f, 2, DVec3::new(t + 0.2 * (3.0 * t).cos(), 0.2, 0.5 * sway));
        }
        p
    }

    const PARENTS: [Option<usize>; 3] = [None, Some(0), Some(1)];

    #[test]
    fn clean_motion_has_no_ranges() {
        let p = walk(600);
        let r = detect(&p, None, &PARENTS, 120.0, &DetectOptions::default()).unwrap();
        assert!(r.is_empty(), "{r:?}");
    }

    #[test]
    fn each_kind_is_found_where_it_was_put() {
        let mut p = walk(600);
        // A spike on point 2 at frame 100.
        let v = p.get(100, 2);
        p.set(100, 2, v + DVec3::new(0.0, 0.08, 0.0));
        // Point 1 held still for frames 300..=339 (its neighbours keep walking).
        let held = p.get(300, 1);
        for f in 300..340 {
            p.set(f, 1, held);
        }
        let r = detect(&p, None, &PARENTS, 120.0, &DetectOptions::default()).unwrap();
        let spike = r
            .iter()
            .find(|r| r.kind == Kind::Spike && r.point == 2)
            .expect("spike");
        assert!((99..=101).contains(&spike.first) && (99..=101).contains(&spike.last));
        let frozen = r.iter().find(|r| r.kind == Kind::Frozen).expect("frozen");
        assert_eq!(frozen.point, 1);
        assert!(frozen.first <= 302 && frozen.last >= 337, "{frozen:?}");
        // The held point also stretches its bones.
        assert!(r.iter().any(|r| r.kind == Kind::BoneLength && r.point == 1));
    }

    #[test]
    fn missing_entries_are_not_read() {
        let mut p = walk(200);
        let mut m = Mask::all_observed(200, 3);
        for f in 50..60 {
            p.set(f, 2, DVec3::splat(f64::NAN));
            m.set(f, 2, false);
        }
        let r = detect(&p, Some(&m), &PARENTS, 120.0, &DetectOptions::default()).unwrap();
        assert!(r.is_empty(), "{r:?}");
        m.set(55, 2, true);
        let e = detect(&p, Some(&m), &PARENTS, 120.0, &DetectOptions::default()).unwrap_err();
        assert!(e.to_string().contains("frame 55"), "{e}");
    }

    #[test]
    fn bad_options_and_shapes_are_errors() {
        let p = walk(20);
        let opts = DetectOptions {
            spike_threshold: f64::NAN,
            ..DetectOptions::default()
        };
        assert!(detect(&p, None, &PARENTS, 120.0, &opts).is_err());
        assert!(detect(&p, None, &PARENTS[..2], 120.0, &DetectOptions::default()).is_err());
        assert!(detect(
            &p,
            None,
            &[None, Some(1), Some(1)],
            120.0,
            &DetectOptions::default()
        )
        .is_err());
        assert!(detect(&p, None, &PARENTS, 0.0, &DetectOptions::default()).is_err());
    }

    /// A real walk: nothing is flagged on the clean take, and a 5 cm jump of one
    /// joint for one frame is found at that frame.
    #[test]
    fn real_take_with_an_injected_spike() {
        let path = crate::cmu::data_dir().join("cmu/subjects/02/02_01.amc");
        let (skel, clip) = crate::io::read_motion(&path, None).unwrap();
        let mut p = crate::kinematics::forward(&skel, &clip).unwrap();
        let parents: Vec<Option<usize>> = skel.points().iter().map(|q| q.parent).collect();
        let clean = detect(&p, None, &parents, 120.0, &DetectOptions::default()).unwrap();
        assert!(
            clean.is_empty(),
            "a clean take has nothing suspicious: {clean:?}"
        );
        let wrist = skel
            .points()
            .iter()
            .position(|q| q.name == "lwrist")
            .unwrap();
        let v = p.get(200, wrist);
        p.set(200, wrist, v + DVec3::new(0.05, 0.0, 0.0));
        let r = detect(&p, None, &parents, 120.0, &DetectOptions::default()).unwrap();
        assert!(
            r.iter().any(|r| r.kind == Kind::Spike
                && r.point == wrist
                && r.first <= 200
                && r.last >= 200),
            "{r:?}"
        );
    }

    fn cmu_take(file: &str) -> (Skeleton, Vec<Pose>, f64) {
        let (skel, clip) =
            crate::io::read_motion(&crate::cmu::data_dir().join(file), None).unwrap();
        let poses = kinematics::poses_from_clip(&skel, &clip).unwrap();
        (skel, poses, clip.fps)
    }

    /// A real walk with one bone turned 20 degrees for two frames: one range, on that bone
    /// (not on the forearm, hand and fingers its turn moves too, nor twice for its two
    /// points), and nothing on the clean take.
    #[test]
    fn take_ranges_sit_on_the_bone_that_moved() {
        let (skel, mut poses, fps) = cmu_take("cmu/subjects/02/02_01.amc");
        let opts = DetectOptions::default();
        let clean = detect_take(&skel, poses.as_slice(), None, fps, &opts).unwrap();
        assert!(clean.is_empty(), "{clean:?}");
        let arm = skel.joint_index("lhumerus").unwrap();
        for f in [200, 201] {
            poses[f].rotations[arm] = glam::DQuat::from_rotation_x(0.35) * poses[f].rotations[arm];
        }
        let found = detect_take(&skel, poses.as_slice(), None, fps, &opts).unwrap();
        assert!(
            found.iter().any(|r| r.joint == arm
                && r.kind == Kind::Spike
                && r.first <= 200
                && r.last >= 201),
            "{found:?}"
        );
        // Without the rules, the plain detector flags the points below the arm as well.
        let positions = kinematics::forward_poses(&skel, &poses).unwrap();
        let parents: Vec<Option<usize>> = skel.points().iter().map(|p| p.parent).collect();
        let raw = detect(&positions, None, &parents, fps, &opts).unwrap();
        let moved_by = moving_joints(&skel);
        let below: Vec<usize> = raw
            .iter()
            .filter(|r| r.kind == Kind::Spike && moved_by[r.point] != arm)
            .map(|r| moved_by[r.point])
            .collect();
        assert!(!below.is_empty(), "{raw:?}");
        for r in &found {
            assert!(
                !(r.kind == Kind::Spike
                    && below.contains(&r.joint)
                    && r.first <= 201
                    && r.last >= 200),
                "a range below the turned arm is kept: {r:?} of {found:?}"
            );
        }
        // Where the arm (or a joint above it) has no keys, the points it moves are not read.
        let mut keyed = Mask::all_observed(poses.len(), skel.joints.len());
        let clavicle = skel.joints[arm].parent.unwrap();
        for f in 190..=210 {
            keyed.set(f, clavicle, false);
        }
        let unread = detect_take(&skel, poses.as_slice(), Some(&keyed), fps, &opts).unwrap();
        assert!(
            unread.iter().all(|r| r.last < 190 || r.first > 210),
            "{unread:?}"
        );
    }

    /// cgspeed's zeroed offsets: the points that sit on their parent are never read; an
    /// unkeyed joint hides exactly the points it and the joints below it move.
    #[test]
    fn measured_points_follow_the_keys_and_the_rest_pose() {
        let (skel, poses, _) = cmu_take("cmu/bvh/08_01_1.bvh");
        let frames = poses.len();
        let points = skel.points();
        let rest = kinematics::rest_point_lengths(&skel).unwrap();
        let on_parent: Vec<usize> = (0..points.len())
            .filter(|&p| points[p].parent.is_some() && rest[p] < 1e-6)
            .collect();
        assert!(!on_parent.is_empty(), "08_01_1 has zeroed offsets");
        let arm = skel.joint_index("LeftArm").unwrap();
        let mut keyed = Mask::all_observed(frames, skel.joints.len());
        keyed.set(5, arm, false);
        let m = measured_points(&skel, Some(&keyed), frames).unwrap();
        let moved_by = moving_joints(&skel);
        for (p, point) in points.iter().enumerate() {
            let under_arm = is_at_or_above(&skel, arm, moved_by[p]);
            let counts = !on_parent.contains(&p);
            assert_eq!(m.observed(4, p), counts, "{}", point.name);
            assert_eq!(m.observed(5, p), counts && !under_arm, "{}", point.name);
        }
        // The forearm's origin is moved by the arm; the arm's own origin by the shoulder.
        let forearm = points.iter().position(|p| p.name == "LeftForeArm").unwrap();
        let arm_origin = points.iter().position(|p| p.name == "LeftArm").unwrap();
        assert!(!m.observed(5, forearm) && m.observed(5, arm_origin));
        let short = Mask::all_observed(frames - 1, skel.joints.len());
        let e = measured_points(&skel, Some(&short), frames).unwrap_err();
        assert!(e.to_string().contains("key mask"), "{e}");
    }

    /// A rotation held bit for bit is a frozen range on its joint, measured in keyed frames
    /// only; a joint that never moves is not frozen; the points' own ranges under a hold are
    /// not reported again.
    #[test]
    fn held_keys_are_frozen_ranges() {
        let (skel, mut poses, fps) = cmu_take("cmu/subjects/02/02_01.amc");
        let opts = DetectOptions::default();
        let arm = skel.joint_index("lhumerus").unwrap();
        let still = poses[100].rotations[arm];
        for pose in &mut poses[100..120] {
            pose.rotations[arm] = still;
        }
        let found = detect_take(&skel, poses.as_slice(), None, fps, &opts).unwrap();
        let on_arm: Vec<&BoneRange> = found.iter().filter(|r| r.joint == arm).collect();
        assert_eq!(on_arm.len(), 1, "{found:?}");
        assert_eq!(
            (on_arm[0].first, on_arm[0].last, on_arm[0].kind),
            (100, 119, Kind::Frozen)
        );
        assert_eq!(on_arm[0].score, 20.0);
        let below_arm = |r: &BoneRange| r.joint != arm && is_at_or_above(&skel, arm, r.joint);
        assert!(
            !found
                .iter()
                .any(|r| below_arm(r) && r.first <= 121 && r.last >= 98),
            "{found:?}"
        );
        // Only with the frozen detector on.
        let off = DetectOptions {
            frozen: false,
            ..DetectOptions::default()
        };
        let without = detect_take(&skel, poses.as_slice(), None, fps, &off).unwrap();
        assert!(
            !without.iter().any(|r| r.kind == Kind::Frozen),
            "{without:?}"
        );
        // A missing key splits the hold: 100..=109 and 111..=119 (both at least 8 frames).
        let mut keyed = Mask::all_observed(poses.len(), skel.joints.len());
        keyed.set(110, arm, false);
        let split = detect_take(&skel, poses.as_slice(), Some(&keyed), fps, &opts).unwrap();
        let held: Vec<(usize, usize)> = split
            .iter()
            .filter(|r| r.joint == arm && r.kind == Kind::Frozen)
            .map(|r| (r.first, r.last))
            .collect();
        assert_eq!(held, [(100, 109), (111, 119)]);
        // Held over the whole take: unanimated, not frozen.
        for pose in &mut poses {
            pose.rotations[arm] = still;
        }
        let fixed = detect_take(&skel, poses.as_slice(), None, fps, &opts).unwrap();
        assert!(!fixed.iter().any(|r| r.joint == arm), "{fixed:?}");
    }
}
