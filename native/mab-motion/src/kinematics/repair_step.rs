//! The repair step of DESIGN.md: which joints survive the missing points ([`known_joints`]) and
//! the poses rebuilt from filled positions inside the gaps ([`repair_poses`], [`repair_poses_at`]).

use super::*;

/// Which joints' poses survive a set of missing points: `(frames, joints)`, `true` where every
/// point that pins the joint's rotation (see [`inverse`]) is observed — and, for the root, the
/// root point too (it gives the translation). A joint that no point pins follows its children.
/// `observed` is `(frames, points)`, `true` = observed.
pub fn known_joints(skel: &Skeleton, observed: &Mask) -> Result<Mask> {
    let rig = Rig::new(skel)?;
    let (n, np) = (skel.joints.len(), rig.points.len());
    if observed.points != np || observed.data.len() != observed.frames * np {
        return Err(Error::Shape(format!(
            "mask has {} points per frame, skeleton {:?} has {np}",
            observed.points, skel.name
        )));
    }
    // Which points pin each joint does not depend on the pose, only on the structure.
    let rest = Pose::rest(skel);
    let (mut pins, mut stack) = (Vec::new(), Vec::new());
    let mut pinned_by: Vec<Vec<usize>> = vec![Vec::new(); n];
    for j in (0..n).rev() {
        let mut set: Vec<usize> = Vec::new();
        if rig.rotation_channels[j] > 0 {
            rig.pinning(&rest, j, &mut pins, &mut stack);
            set = pins.iter().map(|&(_, p)| p).collect();
        }
        if set.is_empty() {
            set = rig.children[j]
                .iter()
                .flat_map(|&c| pinned_by[c].iter().copied())
                .collect();
        }
        if j == 0 {
            set.extend(rig.origin_point[0]);
        }
        set.sort_unstable();
        set.dedup();
        pinned_by[j] = set;
    }
    let mut out = Mask::all_observed(observed.frames, n);
    for f in 0..observed.frames {
        for (j, set) in pinned_by.iter().enumerate() {
            if set.iter().any(|&p| !observed.observed(f, p)) {
                out.set(f, j, false);
            }
        }
    }
    Ok(out)
}

/// The rotation step of one repair (DESIGN.md, "Data flow of one repair"): poses that meet the
/// `filled` positions, with the twist inside each gap taken from the `original` poses around
/// it. `observed` is `(frames, points)`. A joint whose pose survives (see [`known_joints`]) in a
/// frame where all its ancestors' poses survive too keeps its original pose exactly; everything
/// else is solved, within each joint's channels (as [`inverse_within_dofs`]), so the result
/// writes back to the file's channels as it is.
pub fn repair_poses(
    skel: &Skeleton,
    filled: &Positions,
    original: &[Pose],
    observed: &Mask,
) -> Result<Vec<Pose>> {
    observed.check_shape(filled)?;
    let known = known_joints(skel, observed)?;
    let reference = interpolate_reference(original, &known)?;
    repair_poses_at(skel, &|f| f, filled, original, &reference, &known)
}

/// [`repair_poses`] for some frames of a clip, each row of the arguments one of them: row `r`
/// is frame `frame_of(r)` (errors name that frame). `reference` is [`interpolate_reference`]'s
/// pose of the frame and `known` [`known_joints`]' row of it (`(rows, joints)`). Frames are
/// solved independently, so a caller can solve only the frames with something to repair, a
/// chunk at a time, and get the bits the whole clip would.
pub fn repair_poses_at(
    skel: &Skeleton,
    frame_of: &dyn Fn(usize) -> usize,
    filled: &Positions,
    original: &[Pose],
    reference: &[Pose],
    known: &Mask,
) -> Result<Vec<Pose>> {
    let n = skel.joints.len();
    if original.len() != filled.frames
        || known.frames != filled.frames
        || known.points != n
        || known.data.len() != known.frames * n
    {
        return Err(Error::Shape(format!(
            "{} original poses and a {} x {} known-pose mask for {} frames of targets and \
             {n} joints",
            original.len(),
            known.frames,
            known.points,
            filled.frames
        )));
    }
    let mut solved = inverse_labelled(skel, filled, reference, frame_of)?;
    let mut untouched = vec![vec![false; n]; solved.len()];
    for (f, keep) in untouched.iter_mut().enumerate() {
        for (j, joint) in skel.joints.iter().enumerate() {
            let parent_ok = joint.parent.is_none_or(|p| keep[p]);
            keep[j] = parent_ok && known.observed(f, j);
        }
    }
    let restore = |pose: &mut Pose, keep: &[bool], original: &Pose| {
        for (j, _) in keep.iter().enumerate().filter(|(_, k)| **k) {
            pose.rotations[j] = original.rotations[j];
            pose.offsets[j] = original.offsets[j];
            if j == 0 {
                pose.root_translation = original.root_translation;
            }
        }
    };
    for (r, ((pose, keep), orig)) in solved.iter_mut().zip(&untouched).zip(original).enumerate() {
        orig.check(skel)
            .map_err(|e| Error::Shape(format!("frame {}: {e}", frame_of(r))))?;
        restore(pose, keep, orig);
    }
    // Joints with fewer than three rotation axes: fit the repaired joints within their
    // channels, the untouched ones held (see `inverse_within_dofs`).
    let rig = Rig::new(skel)?;
    let fit = ChannelFit::new(&rig);
    if !fit.exact {
        let inv_m = 1.0 / skel.metres_per_unit;
        let mut target = Vec::with_capacity(rig.points.len());
        for (f, pose) in solved.iter_mut().enumerate() {
            let keep = &untouched[f];
            if keep.iter().all(|k| *k) {
                continue;
            }
            let near = pose_to_frame(skel, &original[f])?;
            let start = pose_to_frame_near(skel, pose, Some(&near))?;
            target.clear();
            target.extend(
                filled
                    .frame(f)
                    .chunks_exact(3)
                    .map(|c| DVec3::new(c[0], c[1], c[2]) * inv_m),
            );
            let active: Vec<bool> = keep.iter().map(|k| !k).collect();
            let values = fit.refine(start, &target, Some(&active))?;
            *pose = pose_from_frame(skel, &values)?;
            restore(pose, keep, &original[f]);
        }
    }
    Ok(solved)
}
