//! The reference poses inside gaps that inverse kinematics starts from: [`interpolate_reference`]
//! over a whole clip, [`GapReference`] frame by frame (with [`PoseCache`]).

use super::*;

/// A reference for [`inverse`] in which the poses that are not `known` come from the frames
/// around them. `known` is `(frames, joints)`, `true` = that joint's pose in that frame is
/// trusted. Inside each run of unknown frames a joint's rotation is slerped between the known
/// frames just before and after it (its per-frame offset lerped); a run that touches the first
/// or last frame holds the nearest known pose; a joint never known keeps what `poses` hold.
/// The root translation follows the root joint.
pub fn interpolate_reference(poses: &[Pose], known: &Mask) -> Result<Vec<Pose>> {
    let joints = poses.first().map_or(0, |p| p.rotations.len());
    if known.frames != poses.len()
        || known.points != joints
        || known.data.len() != known.frames * joints
    {
        return Err(Error::Shape(format!(
            "known-pose mask is {} x {}, poses are {} frames x {joints} joints",
            known.frames,
            known.points,
            poses.len()
        )));
    }
    if let Some(f) = poses
        .iter()
        .position(|p| p.rotations.len() != joints || p.offsets.len() != joints)
    {
        return Err(Error::Shape(format!(
            "pose of frame {f} does not have {joints} joints like frame 0"
        )));
    }
    let mut out = poses.to_vec();
    for j in 0..joints {
        for (first, last) in known.gaps(j) {
            let before = first.checked_sub(1);
            let after = (last + 1 < poses.len()).then_some(last + 1);
            for (f, pose) in out.iter_mut().enumerate().take(last + 1).skip(first) {
                let (a, b, t) = match (before, after) {
                    (Some(a), Some(b)) => (a, b, (f - a) as f64 / (b - a) as f64),
                    (Some(a), None) => (a, a, 0.0),
                    (None, Some(b)) => (b, b, 0.0),
                    (None, None) => continue,
                };
                blend_joint(pose, &poses[a], &poses[b], j, t);
            }
        }
    }
    Ok(out)
}

/// Joint `j` of `pose` between `pa` (t = 0) and `pb` (t = 1): the one formula of
/// [`interpolate_reference`] and [`GapReference`], so that both give the same bits.
fn blend_joint(pose: &mut Pose, pa: &Pose, pb: &Pose, j: usize, t: f64) {
    pose.rotations[j] = pa.rotations[j].slerp(pb.rotations[j], t).normalize();
    pose.offsets[j] = pa.offsets[j].lerp(pb.offsets[j], t);
    if j == 0 {
        pose.root_translation = pa.root_translation.lerp(pb.root_translation, t);
    }
}

/// Poses read one frame at a time. A clip's `Vec<Pose>` costs about 1.8 KB a frame for 31
/// joints, more than every other per-frame array of a repair together, so callers that hold
/// the motion in another form (the C ABI's float arrays) hand poses out on demand instead.
pub trait PoseSource {
    fn frames(&self) -> usize;
    /// Frame `f`'s pose, written into `out` (its buffers reused).
    fn pose_into(&self, f: usize, out: &mut Pose) -> Result<()>;
}

impl PoseSource for [Pose] {
    fn frames(&self) -> usize {
        self.len()
    }

    fn pose_into(&self, f: usize, out: &mut Pose) -> Result<()> {
        let p = self
            .get(f)
            .ok_or_else(|| Error::Shape(format!("frame {f} of a {}-frame motion", self.len())))?;
        out.root_translation = p.root_translation;
        out.rotations.clone_from(&p.rotations);
        out.offsets.clone_from(&p.offsets);
        Ok(())
    }
}

/// A few recently read poses, so that the frames around a gap are not read again for every
/// frame inside it.
pub struct PoseCache {
    slots: Vec<(usize, Pose)>,
    next: usize,
}

impl PoseCache {
    const SLOTS: usize = 8;

    pub fn new() -> PoseCache {
        PoseCache {
            slots: Vec::with_capacity(Self::SLOTS),
            next: 0,
        }
    }

    /// The slots holding frames `a` and `b`, read from `poses` where they are not there.
    fn pair<P: PoseSource + ?Sized>(
        &mut self,
        poses: &P,
        a: usize,
        b: usize,
    ) -> Result<(usize, usize)> {
        let sa = self.slot(poses, a, None)?;
        let sb = self.slot(poses, b, Some(sa))?;
        Ok((sa, sb))
    }

    /// The slot holding frame `f`, read from `poses` if it is not there; slot `keep` is not
    /// the one evicted.
    fn slot<P: PoseSource + ?Sized>(
        &mut self,
        poses: &P,
        f: usize,
        keep: Option<usize>,
    ) -> Result<usize> {
        if let Some(i) = self.slots.iter().position(|(g, _)| *g == f) {
            return Ok(i);
        }
        if self.slots.len() < Self::SLOTS {
            let mut pose = Pose {
                root_translation: DVec3::ZERO,
                rotations: Vec::new(),
                offsets: Vec::new(),
            };
            poses.pose_into(f, &mut pose)?;
            self.slots.push((f, pose));
            return Ok(self.slots.len() - 1);
        }
        if keep == Some(self.next) {
            self.next = (self.next + 1) % Self::SLOTS;
        }
        let i = self.next;
        self.next = (self.next + 1) % Self::SLOTS;
        // Marked empty first, so that a failed read leaves no stale frame behind.
        self.slots[i].0 = usize::MAX;
        poses.pose_into(f, &mut self.slots[i].1)?;
        self.slots[i].0 = f;
        Ok(i)
    }
}

impl Default for PoseCache {
    fn default() -> Self {
        PoseCache::new()
    }
}

/// [`interpolate_reference`] one frame at a time: the gaps of a `known` mask, kept per joint,
/// and the reference pose of any frame computed from the poses around its gaps when asked.
/// Same arithmetic, same bits; memory is the gap list, not a copy of the clip.
pub struct GapReference {
    frames: usize,
    /// Per joint, its runs of unknown frames `(first, last)`, in order.
    gaps: Vec<Vec<(usize, usize)>>,
}

impl GapReference {
    /// `known` is `(frames, joints)` as for [`interpolate_reference`].
    pub fn new(known: &Mask) -> Result<GapReference> {
        if known.data.len() != known.frames * known.points {
            return Err(Error::Shape(format!(
                "known-pose mask has {} entries for {} x {}",
                known.data.len(),
                known.frames,
                known.points
            )));
        }
        Ok(GapReference {
            frames: known.frames,
            gaps: (0..known.points).map(|j| known.gaps(j)).collect(),
        })
    }

    /// Frame `f` of [`interpolate_reference`]`(poses, known)`, into `out`.
    pub fn reference_into<P: PoseSource + ?Sized>(
        &self,
        poses: &P,
        f: usize,
        cache: &mut PoseCache,
        out: &mut Pose,
    ) -> Result<()> {
        if poses.frames() != self.frames {
            return Err(Error::Shape(format!(
                "known-pose mask is {} frames, poses are {}",
                self.frames,
                poses.frames()
            )));
        }
        poses.pose_into(f, out)?;
        if out.rotations.len() != self.gaps.len() || out.offsets.len() != self.gaps.len() {
            return Err(Error::Shape(format!(
                "pose of frame {f} does not have the mask's {} joints",
                self.gaps.len()
            )));
        }
        for (j, gaps) in self.gaps.iter().enumerate() {
            let i = gaps.partition_point(|g| g.1 < f);
            let Some(&(first, last)) = gaps.get(i).filter(|g| g.0 <= f) else {
                continue;
            };
            let before = first.checked_sub(1);
            let after = (last + 1 < self.frames).then_some(last + 1);
            let (a, b, t) = match (before, after) {
                (Some(a), Some(b)) => (a, b, (f - a) as f64 / (b - a) as f64),
                (Some(a), None) => (a, a, 0.0),
                (None, Some(b)) => (b, b, 0.0),
                (None, None) => continue,
            };
            let (sa, sb) = cache.pair(poses, a, b)?;
            let (pa, pb) = (&cache.slots[sa].1, &cache.slots[sb].1);
            if pa.rotations.len() != out.rotations.len()
                || pb.rotations.len() != out.rotations.len()
                || pa.offsets.len() != out.offsets.len()
                || pb.offsets.len() != out.offsets.len()
            {
                return Err(Error::Shape(format!(
                    "poses of frames {a} and {b} do not have frame {f}'s joints"
                )));
            }
            blend_joint(out, pa, pb, j, t);
        }
        Ok(())
    }
}
