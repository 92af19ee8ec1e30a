//! The motion-level repair of DESIGN.md ("Data flow of one repair"), shared by `mab repair` and
//! the C ABI: a rig's poses and a per-joint occlusion mask in, repaired poses for the masked
//! ranges and a bone-length report out. The filler is a parameter, so the same code runs with
//! the classical fillers and with the network.
//!
//! 1. Which of the rig's points are unknown: a point is unknown in a frame when a masked
//!    joint's rotation moves it. With [`RepairOptions::mask_descendants`] (the default) that is
//!    every point below a masked joint; without, only the points at the masked bone's end.
//! 2. The rig's points are mapped onto the filler's joints ([`map_joints`]): a model joint is a
//!    point (an ASF bone's end = the next BVH joint's origin, or an End Site). Model joints whose
//!    point sits on the point of their model parent (the zeroed offsets of cgspeed BVH files)
//!    are *degenerate*: never observed, never written back.
//! 3. The filler fills the model's positions; gaps it leaves open (too long, or at an edge under
//!    [`EdgePolicy::Leave`]) keep the original poses.
//! 4. Inverse kinematics ([`kinematics::repair_poses`]) turns filled points back into rotations;
//!    rig points no model joint stands for aim at where the rotations interpolated across the
//!    gap put them, and rig joints that no mapped point pins are left as they were and
//!    reported.
//! 5. The report: per model bone with filled frames (and per run of filled frames), how far the
//!    filled bone lengths depart from the clip's own (the median over frames where both ends are observed; the rest length when
//!    there are none), in millimetres and per cent.

use crate::fill::Filled;
use crate::kinematics::{self, Pose, PoseSource};
use crate::masks::{CMU_JOINTS, CMU_PARENTS};
use crate::skeleton::{Channel, PointKind, Skeleton, SourceFormat};
use crate::{Error, Mask, Positions, Result};
use glam::DVec3;

/// What happens to a gap that touches the first or last frame.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub enum EdgePolicy {
    /// The filler's own rule (the classical fillers hold the nearest observed value; the
    /// network fills from the frames it has).
    #[default]
    Fill,
    /// Left unfilled and unmarked, like a gap longer than the maximum.
    Leave,
}

/// Reopens the gaps a caller does not want filled: longer than `max_gap` frames (0 = no limit),
/// or touching an edge under [`EdgePolicy::Leave`]. Reopened entries become NaN and unmarked.
pub fn open_gaps(filled: &mut Filled, mask: &Mask, max_gap: usize, edge: EdgePolicy) {
    let points = mask.points;
    for p in 0..points {
        for (first, last) in mask.gaps(p) {
            let long = max_gap > 0 && last - first + 1 > max_gap;
            let at_edge = first == 0 || last + 1 == mask.frames;
            if long || (edge == EdgePolicy::Leave && at_edge) {
                for f in first..=last {
                    filled.filled.set(f, p, false);
                    filled.positions.set(f, p, DVec3::splat(f64::NAN));
                }
            }
        }
    }
}

/// How a rig's points stand for a model's joints.
#[derive(Clone, Debug, PartialEq)]
pub struct JointMap {
    /// The model's joint names and parents, in its order.
    pub names: Vec<String>,
    pub parents: Vec<Option<usize>>,
    /// Per model joint, the rig point (index into [`Skeleton::points`]) that is that joint.
    pub points: Vec<Option<usize>>,
    /// Per model joint: its point coincides at rest with its model parent's point, so it gives
    /// no position of its own.
    pub degenerate: Vec<bool>,
    /// Which rule made the map: `asf`, `cgspeed-motionbuilder`, `cgspeed-3dsmax`,
    /// `cmu-bone-names`, `point-names`, `rig-points` or `caller`.
    pub scheme: String,
}

impl JointMap {
    pub fn mapped(&self) -> usize {
        self.points.iter().flatten().count()
    }
}

/// CMU ASF bone → cgspeed BVH joint, "MotionBuilder-friendly" names.
const MOTIONBUILDER: [(&str, &str); 31] = [
    ("root", "Hips"),
    ("lhipjoint", "LHipJoint"),
    ("lfemur", "LeftUpLeg"),
    ("ltibia", "LeftLeg"),
    ("lfoot", "LeftFoot"),
    ("ltoes", "LeftToeBase"),
    ("rhipjoint", "RHipJoint"),
    ("rfemur", "RightUpLeg"),
    ("rtibia", "RightLeg"),
    ("rfoot", "RightFoot"),
    ("rtoes", "RightToeBase"),
    ("lowerback", "LowerBack"),
    ("upperback", "Spine"),
    ("thorax", "Spine1"),
    ("lowerneck", "Neck"),
    ("upperneck", "Neck1"),
    ("head", "Head"),
    ("lclavicle", "LeftShoulder"),
    ("lhumerus", "LeftArm"),
    ("lradius", "LeftForeArm"),
    ("lwrist", "LeftHand"),
    ("lhand", "LeftFingerBase"),
    ("lfingers", "LeftHandIndex1"),
    ("lthumb", "LThumb"),
    ("rclavicle", "RightShoulder"),
    ("rhumerus", "RightArm"),
    ("rradius", "RightForeArm"),
    ("rwrist", "RightHand"),
    ("rhand", "RightFingerBase"),
    ("rfingers", "RightHandIndex1"),
    ("rthumb", "RThumb"),
];

/// CMU ASF bone → cgspeed BVH joint, "3dsMax-friendly" names (`131_*`).
const MAX3DS: [(&str, &str); 31] = [
    ("root", "Hips"),
    ("lhipjoint", "LHipJoint"),
    ("lfemur", "LeftHip"),
    ("ltibia", "LeftKnee"),
    ("lfoot", "LeftAnkle"),
    ("ltoes", "LeftToe"),
    ("rhipjoint", "RHipJoint"),
    ("rfemur", "RightHip"),
    ("rtibia", "RightKnee"),
    ("rfoot", "RightAnkle"),
    ("rtoes", "RightToe"),
    ("lowerback", "lowerback"),
    ("upperback", "Chest"),
    ("thorax", "Chest2"),
    ("lowerneck", "lowerneck"),
    ("upperneck", "Neck"),
    ("head", "Head"),
    ("lclavicle", "LeftCollar"),
    ("lhumerus", "LeftShoulder"),
    ("lradius", "LeftElbow"),
    ("lwrist", "LeftWrist"),
    ("lhand", "lhand"),
    ("lfingers", "LFingers"),
    ("lthumb", "LThumb"),
    ("rclavicle", "RightCollar"),
    ("rhumerus", "RightShoulder"),
    ("rradius", "RightElbow"),
    ("rwrist", "RightWrist"),
    ("rhand", "rhand"),
    ("rfingers", "RFingers"),
    ("rthumb", "RThumb"),
];

/// The CMU bones as joints of a BVH-style rig (an ASF converted by [`crate::bvh::from_asf`],
/// or an armature that kept CMU's bone names).
fn cmu_names() -> Vec<(&'static str, &'static str)> {
    CMU_JOINTS.iter().map(|n| (*n, *n)).collect()
}

/// Model joints as points of a BVH-style rig whose joints are CMU's bones under `table`'s
/// names: the root is the root joint's origin; a bone's end is its first child's origin, or
/// the End Site of a leaf.
fn map_cmu_bones(skel: &Skeleton, table: &[(&str, &str)]) -> Vec<Option<usize>> {
    let points = skel.points();
    let find = |name: &str, kind: PointKind| -> Option<usize> {
        let j = skel.joint_index(name)?;
        points.iter().position(|p| p.joint == j && p.kind == kind)
    };
    let bvh_name = |cmu: &str| table.iter().find(|(c, _)| *c == cmu).map(|(_, b)| *b);
    (0..CMU_JOINTS.len())
        .map(|m| {
            let own = bvh_name(CMU_JOINTS[m])?;
            if CMU_PARENTS[m].is_none() {
                return find(own, PointKind::Origin);
            }
            let child = (0..CMU_JOINTS.len()).find(|&c| CMU_PARENTS[c] == Some(m));
            match child {
                Some(c) => find(bvh_name(CMU_JOINTS[c])?, PointKind::Origin),
                None => find(own, PointKind::End),
            }
        })
        .collect()
}

/// The built-in maps from `skel`'s points onto the joints `model` (names in the model's
/// order; `parents` likewise), the one that maps the most joints winning:
/// - an ASF skeleton's points are its bones' ends, named by bone: matched by name;
/// - for CMU's 31 joints on a BVH-style rig, the two cgspeed naming schemes and CMU's own bone
///   names, matched by position as the module docs say;
/// - for any model, point names equal to joint names (a model trained on this rig's points).
///
/// Degenerate joints are marked from the rest pose.
pub fn map_joints(
    skel: &Skeleton,
    model: &[String],
    parents: &[Option<usize>],
) -> Result<JointMap> {
    if parents.len() != model.len() {
        return Err(Error::Shape(format!(
            "{} parents for {} model joints",
            parents.len(),
            model.len()
        )));
    }
    let points = skel.points();
    let by_name: Vec<Option<usize>> = model
        .iter()
        .map(|n| points.iter().position(|p| &p.name == n))
        .collect();
    let mut candidates: Vec<(Vec<Option<usize>>, &str)> = Vec::new();
    let is_cmu =
        model.len() == CMU_JOINTS.len() && model.iter().zip(CMU_JOINTS).all(|(a, b)| a == b);
    if skel.source == SourceFormat::Asf {
        candidates.push((by_name.clone(), "asf"));
    } else if is_cmu {
        candidates.push((map_cmu_bones(skel, &MOTIONBUILDER), "cgspeed-motionbuilder"));
        candidates.push((map_cmu_bones(skel, &MAX3DS), "cgspeed-3dsmax"));
        candidates.push((map_cmu_bones(skel, &cmu_names()), "cmu-bone-names"));
    }
    candidates.push((by_name, "point-names"));
    // Earlier candidates win ties: they match by position, the name rule only by name.
    let mut best: (Vec<Option<usize>>, &str) = (vec![None; model.len()], "point-names");
    let mut best_count = 0;
    for (c, scheme) in candidates {
        let n = c.iter().flatten().count();
        if n > best_count {
            best_count = n;
            best = (c, scheme);
        }
    }
    let (best, scheme) = best;
    finish_map(skel, best, model, parents, scheme)
}

/// The rig's own points as the joints (for fillers that work on any point set): every point
/// stands for itself, with the skeleton's point parents.
pub fn map_identity(skel: &Skeleton) -> Result<JointMap> {
    let points = skel.points();
    let names: Vec<String> = points.iter().map(|p| p.name.clone()).collect();
    let parents: Vec<Option<usize>> = points.iter().map(|p| p.parent).collect();
    let indices: Vec<Option<usize>> = (0..points.len()).map(Some).collect();
    finish_map(skel, indices, &names, &parents, "rig-points")
}

/// A map given by the caller: `indices[m]` is the rig point of model joint `m`, or `None`.
pub fn map_from_indices(
    skel: &Skeleton,
    indices: &[Option<usize>],
    model: &[String],
    parents: &[Option<usize>],
) -> Result<JointMap> {
    let n = skel.points().len();
    if indices.len() != parents.len() || model.len() != parents.len() {
        return Err(Error::Shape(format!(
            "a joint map of {} entries for {} model joints ({} parents)",
            indices.len(),
            model.len(),
            parents.len()
        )));
    }
    if let Some((m, p)) = indices
        .iter()
        .enumerate()
        .find_map(|(m, p)| p.filter(|p| *p >= n).map(|p| (m, p)))
    {
        return Err(Error::Invalid(format!(
            "joint map entry {m} names rig point {p}; the rig has {n} points"
        )));
    }
    finish_map(skel, indices.to_vec(), model, parents, "caller")
}

fn finish_map(
    skel: &Skeleton,
    points: Vec<Option<usize>>,
    model: &[String],
    parents: &[Option<usize>],
    scheme: &str,
) -> Result<JointMap> {
    let rest = kinematics::forward_pose(skel, &Pose::rest(skel))?;
    let tiny = 1e-6;
    let degenerate = points
        .iter()
        .enumerate()
        .map(|(m, p)| {
            let (Some(p), Some(Some(q))) = (
                p,
                parents
                    .get(m)
                    .map(|q| q.and_then(|q| points.get(q).copied().flatten())),
            ) else {
                return false;
            };
            match (rest.get(*p), rest.get(q)) {
                (Some(a), Some(b)) => a.distance(*b) < tiny,
                _ => false,
            }
        })
        .collect();
    Ok(JointMap {
        names: model.to_vec(),
        parents: parents.to_vec(),
        points,
        degenerate,
        scheme: scheme.to_string(),
    })
}

#[derive(Clone, Debug, PartialEq)]
pub struct RepairOptions {
    /// A masked joint hides every point below it (a wrong forearm moves the hand too), not
    /// only the points at its bone's end.
    pub mask_descendants: bool,
    /// Gaps longer than this many frames (in model joints) are left as they were; 0 = no limit.
    pub max_gap: usize,
    pub edge: EdgePolicy,
}

impl Default for RepairOptions {
    fn default() -> Self {
        RepairOptions {
            mask_descendants: true,
            max_gap: 0,
            edge: EdgePolicy::Fill,
        }
    }
}

/// Bone-length deviation of one model bone over its filled frames.
#[derive(Clone, Debug, PartialEq)]
pub struct BoneReport {
    /// The model joint at the bone's end.
    pub joint: usize,
    pub name: String,
    pub frames_filled: usize,
    /// The bone's own length in this clip, metres.
    pub reference_m: f64,
    pub mean_mm: f64,
    pub max_mm: f64,
    pub mean_percent: f64,
    pub max_percent: f64,
    /// The same per run of consecutive filled frames.
    pub ranges: Vec<RangeDeviation>,
}

/// Bone-length deviation over one run of filled frames `first..=last`.
#[derive(Clone, Debug, PartialEq)]
pub struct RangeDeviation {
    pub first: usize,
    pub last: usize,
    pub mean_mm: f64,
    pub max_mm: f64,
}

#[derive(Clone, Debug)]
pub struct RepairOutcome {
    /// One pose per frame; only masked ranges differ from the input.
    pub poses: Vec<Pose>,
    pub report: RepairReport,
}

/// Joints each point's position depends on: the joints whose rotation moves it directly.
fn direct_joint(skel: &Skeleton, joint: usize, kind: PointKind) -> usize {
    match kind {
        PointKind::End => joint,
        PointKind::Origin => skel.joints[joint].parent.unwrap_or(joint),
    }
}

/// Repairs `poses` where `trusted` (`(frames, rig joints)`, `true` = keep) is false; see the
/// module docs; the filler's joints are `map`'s. `filler`
/// receives `(frames, model joints, 3)` positions in metres with NaN under the mask, and the
/// mask; it returns filled positions and which entries it filled.
pub fn repair(
    skel: &Skeleton,
    poses: &[Pose],
    trusted: &Mask,
    map: &JointMap,
    opts: &RepairOptions,
    filler: &mut dyn FnMut(&Positions, &Mask) -> Result<Filled>,
) -> Result<RepairOutcome> {
    let mut repaired = poses.to_vec();
    let report = repair_with(skel, poses, trusted, map, opts, filler, &mut |f, pose| {
        match repaired.get_mut(f) {
            Some(slot) => *slot = pose,
            None => return Err(Error::Shape(format!("repaired frame {f} is past the end"))),
        }
        Ok(())
    })?;
    Ok(RepairOutcome {
        poses: repaired,
        report,
    })
}

/// What a repair says besides the poses ([`repair_with`] hands those out as it goes).
#[derive(Clone, Debug)]
pub struct RepairReport {
    /// `(frames, rig joints)`, `true` where the joint's pose was rewritten.
    pub changed: Mask,
    pub bones: Vec<BoneReport>,
    /// Rig joints that were masked somewhere but that no mapped point pins: left as they were.
    pub unmapped: Vec<String>,
    /// The model-space positions after filling `(frames, model joints, 3)`, NaN where unknown.
    pub filled: Filled,
    /// The model-space mask given to the filler.
    pub observed: Mask,
    pub map: JointMap,
}

/// Frames whose poses are solved together (their targets, input, reference and solved poses
/// are held at once: about 7 KB a frame for 31 joints).
const SOLVE_CHUNK: usize = 2048;

/// [`repair`] without a copy of the clip: `poses` are read frame by frame, and `out` receives
/// `(frame, repaired pose)` for every frame that can differ from its input (frames with a
/// hidden point), in increasing frame order; every other frame's repaired pose is its input
/// pose. Only those frames are solved, a chunk at a time, so beyond the filler's own arrays
/// the memory is per-frame masks. The results are [`repair`]'s, bit for bit.
pub fn repair_with<P: PoseSource + ?Sized>(
    skel: &Skeleton,
    poses: &P,
    trusted: &Mask,
    map: &JointMap,
    opts: &RepairOptions,
    filler: &mut dyn FnMut(&Positions, &Mask) -> Result<Filled>,
    out: &mut dyn FnMut(usize, Pose) -> Result<()>,
) -> Result<RepairReport> {
    let frames = poses.frames();
    let joints = skel.joints.len();
    if trusted.frames != frames || trusted.points != joints || trusted.data.len() != frames * joints
    {
        return Err(Error::Shape(format!(
            "the joint mask is {} x {}, the motion has {frames} frames of {joints} joints",
            trusted.frames, trusted.points
        )));
    }
    let (model_names, model_parents) = (&map.names, &map.parents);
    let models = model_parents.len();
    if map.points.len() != models || map.degenerate.len() != models || model_names.len() != models {
        return Err(Error::Shape(format!(
            "a joint map of {} entries and {} names for {models} model joints",
            map.points.len(),
            model_names.len()
        )));
    }
    let rig_points = skel.points();
    let points = rig_points.len();
    let mut fk = kinematics::Forward::new(skel)?;
    if let Some((m, p)) = map
        .points
        .iter()
        .enumerate()
        .find_map(|(m, p)| p.filter(|p| *p >= points).map(|p| (m, p)))
    {
        return Err(Error::Invalid(format!(
            "joint map entry {m} names rig point {p}; the rig has {points} points"
        )));
    }

    // 1. Unknown rig points.
    let mut observed = Mask::all_observed(frames, points);
    let mut bad = vec![false; joints];
    for f in 0..frames {
        for (j, joint) in skel.joints.iter().enumerate() {
            let above = joint.parent.is_some_and(|p| bad[p]);
            bad[j] = !trusted.observed(f, j) || (opts.mask_descendants && above);
        }
        for (k, p) in rig_points.iter().enumerate() {
            let d = direct_joint(skel, p.joint, p.kind);
            let hidden = if opts.mask_descendants {
                match p.kind {
                    PointKind::End => bad[p.joint],
                    PointKind::Origin => bad[d],
                }
            } else {
                !trusted.observed(f, d)
            };
            if hidden {
                observed.set(f, k, false);
            }
        }
    }

    // 2. Model space: the observed mapped points, by forward kinematics frame by frame.
    let mapped: Vec<(usize, usize)> = map
        .points
        .iter()
        .enumerate()
        .filter(|(m, _)| !map.degenerate[*m])
        .filter_map(|(m, p)| p.map(|p| (m, p)))
        .collect();
    let mut model_pos = Positions::from_vec(frames, models, vec![f64::NAN; frames * models * 3])?;
    let mut model_mask = Mask::from_vec(frames, models, vec![false; frames * models])?;
    let mut pose = Pose::rest(skel);
    let mut row = vec![0.0; 3 * points];
    for f in 0..frames {
        poses.pose_into(f, &mut pose)?;
        fk.points_into(&pose, &mut row)
            .map_err(|e| Error::Shape(format!("frame {f}: {e}")))?;
        for &(m, p) in &mapped {
            if observed.observed(f, p) {
                model_pos.set(f, m, DVec3::new(row[3 * p], row[3 * p + 1], row[3 * p + 2]));
                model_mask.set(f, m, true);
            }
        }
    }
    let nothing_hidden = observed.data.iter().all(|o| *o);
    if nothing_hidden || frames == 0 {
        let filled = Filled {
            positions: model_pos,
            filled: Mask::from_vec(frames, models, vec![false; frames * models])?,
        };
        return Ok(RepairReport {
            changed: Mask::from_vec(frames, joints, vec![false; frames * joints])?,
            bones: Vec::new(),
            unmapped: Vec::new(),
            filled,
            observed: model_mask,
            map: map.clone(),
        });
    }
    if model_mask.data.iter().all(|o| !o) {
        return Err(Error::NothingObserved(format!(
            "nothing is observed: no mapped model joint is visible in any frame ({} of {models} \
             model joints mapped onto the rig)",
            map.mapped()
        )));
    }

    // 3. Fill.
    let mut filled = filler(&model_pos, &model_mask)?;
    if filled.positions.frames != frames || filled.positions.points != models {
        return Err(Error::Shape(format!(
            "the filler answered {} x {} positions for {frames} x {models}",
            filled.positions.frames, filled.positions.points
        )));
    }
    open_gaps(&mut filled, &model_mask, opts.max_gap, opts.edge);

    // 5. (here, while the filler's input is at hand) Report; then the input goes.
    let bones = bone_report(skel, map, frames, &model_pos, &model_mask, &filled)?;
    drop(model_pos);

    // 4. Targets and inverse kinematics.
    let mut model_of_point: Vec<Option<usize>> = vec![None; points];
    for &(m, p) in &mapped {
        model_of_point[p] = Some(m);
    }
    let known = kinematics::known_joints(skel, &observed)?;
    // Where a gap was left open, the rotations that move the point stay as they were.
    let mut solve_mask = observed.clone();
    for f in 0..frames {
        for (k, model) in model_of_point.iter().enumerate() {
            if let Some(m) = *model {
                if !observed.observed(f, k) && !filled.filled.observed(f, m) {
                    solve_mask.set(f, k, true);
                }
            }
        }
    }
    let solve_known = kinematics::known_joints(skel, &solve_mask)?;
    drop(solve_mask);

    // Rig joints that no mapped point pins keep their own rotation.
    let mut pinned = vec![false; joints];
    let mut has_pins = vec![false; joints];
    for (k, p) in rig_points.iter().enumerate() {
        let d = direct_joint(skel, p.joint, p.kind);
        if p.kind == PointKind::Origin && skel.joints[p.joint].parent.is_none() {
            continue;
        }
        has_pins[d] = true;
        if model_of_point[k].is_some() {
            pinned[d] = true;
        }
    }
    let rotates: Vec<bool> = skel
        .joints
        .iter()
        .map(|j| j.channels.iter().any(|c| matches!(c, Channel::Rotation(_))))
        .collect();
    let mut unmapped = Vec::new();
    let mut kept_joints = Vec::new();
    for j in 0..joints {
        let orphan = rotates[j] && has_pins[j] && !pinned[j];
        let masked_somewhere = (0..frames).any(|f| !known.observed(f, j));
        if orphan && masked_somewhere {
            unmapped.push(skel.joints[j].name.clone());
            kept_joints.push(j);
        }
    }

    // Every other frame comes out as it went in: no point of it is hidden, so every joint
    // is known and keeps its pose.
    let work: Vec<usize> = (0..frames)
        .filter(|&f| (0..points).any(|k| !observed.observed(f, k)))
        .collect();
    let reference_of = kinematics::GapReference::new(&known)?;
    let solve_reference_of = kinematics::GapReference::new(&solve_known)?;
    let mut cache = kinematics::PoseCache::new();
    let mut changed = Mask::from_vec(frames, joints, vec![false; frames * joints])?;
    let mut reference = Pose::rest(skel);
    let mut reference_row = vec![0.0; 3 * points];
    for chunk in work.chunks(SOLVE_CHUNK) {
        let rows = chunk.len();
        let mut targets = Positions::zeros(rows, points);
        let mut originals = vec![Pose::rest(skel); rows];
        let mut references = vec![Pose::rest(skel); rows];
        let mut chunk_known = Mask::all_observed(rows, joints);
        for (r, &f) in chunk.iter().enumerate() {
            poses.pose_into(f, &mut originals[r])?;
            fk.points_into(&originals[r], targets.frame_mut(r))
                .map_err(|e| Error::Shape(format!("frame {f}: {e}")))?;
            let mut reference_ready = false;
            for (k, model) in model_of_point.iter().enumerate() {
                if observed.observed(f, k) {
                    continue;
                }
                match *model {
                    Some(m) if filled.filled.observed(f, m) => {
                        targets.set(r, k, filled.positions.get(f, m))
                    }
                    Some(_) => {}
                    None => {
                        if !reference_ready {
                            reference_of.reference_into(poses, f, &mut cache, &mut reference)?;
                            fk.points_into(&reference, &mut reference_row)?;
                            reference_ready = true;
                        }
                        let c = &reference_row[3 * k..3 * k + 3];
                        targets.set(r, k, DVec3::new(c[0], c[1], c[2]));
                    }
                }
            }
            solve_reference_of.reference_into(poses, f, &mut cache, &mut references[r])?;
            for j in 0..joints {
                chunk_known.set(r, j, solve_known.observed(f, j));
            }
        }
        let solved = kinematics::repair_poses_at(
            skel,
            &|r| chunk.get(r).copied().unwrap_or(r),
            &targets,
            &originals,
            &references,
            &chunk_known,
        )?;
        drop(references);
        for ((mut pose, a), &f) in solved.into_iter().zip(&originals).zip(chunk) {
            for &j in &kept_joints {
                pose.rotations[j] = a.rotations[j];
            }
            for j in 0..joints {
                let moved = a.rotations[j].dot(pose.rotations[j]).abs() < 1.0 - 1e-12
                    || (j == 0 && a.root_translation.distance(pose.root_translation) > 1e-12);
                changed.set(f, j, moved);
            }
            out(f, pose)?;
        }
    }

    Ok(RepairReport {
        changed,
        bones,
        unmapped,
        filled,
        observed: model_mask,
        map: map.clone(),
    })
}

/// Step 5: per model bone with filled frames, how far the filled lengths depart from the
/// clip's own (`model_pos`/`model_mask`: the filler's input).
fn bone_report(
    skel: &Skeleton,
    map: &JointMap,
    frames: usize,
    model_pos: &Positions,
    model_mask: &Mask,
    filled: &Filled,
) -> Result<Vec<BoneReport>> {
    let rest = kinematics::forward_pose(skel, &Pose::rest(skel))?;
    let mut bones = Vec::new();
    for (m, parent) in map.parents.iter().enumerate() {
        let Some(q) = *parent else { continue };
        let (Some(pm), Some(pq)) = (map.points[m], map.points.get(q).copied().flatten()) else {
            continue;
        };
        if map.degenerate[m] || map.degenerate.get(q).copied().unwrap_or(true) {
            continue;
        }
        let mut seen: Vec<f64> = (0..frames)
            .filter(|&f| model_mask.observed(f, m) && model_mask.observed(f, q))
            .map(|f| model_pos.get(f, m).distance(model_pos.get(f, q)))
            .collect();
        let reference_m = if seen.is_empty() {
            match (rest.get(pm), rest.get(pq)) {
                (Some(a), Some(b)) => a.distance(*b),
                _ => continue,
            }
        } else {
            seen.sort_by(f64::total_cmp);
            seen[seen.len() / 2]
        };
        if reference_m <= 1e-9 {
            continue;
        }
        let (mut n, mut sum, mut max) = (0usize, 0.0, 0.0f64);
        let mut ranges: Vec<RangeDeviation> = Vec::new();
        // Per range: (first, last, sum, count, max).
        let mut run: Option<(usize, usize, f64, usize, f64)> = None;
        let close = |run: &mut Option<(usize, usize, f64, usize, f64)>,
                     out: &mut Vec<RangeDeviation>| {
            if let Some((a, b, s, c, x)) = run.take() {
                out.push(RangeDeviation {
                    first: a,
                    last: b,
                    mean_mm: 1000.0 * s / c as f64,
                    max_mm: 1000.0 * x,
                });
            }
        };
        for f in 0..frames {
            let touched = filled.filled.observed(f, m) || filled.filled.observed(f, q);
            let known_now = (model_mask.observed(f, m) || filled.filled.observed(f, m))
                && (model_mask.observed(f, q) || filled.filled.observed(f, q));
            if touched && known_now {
                let d = (filled
                    .positions
                    .get(f, m)
                    .distance(filled.positions.get(f, q))
                    - reference_m)
                    .abs();
                n += 1;
                sum += d;
                max = max.max(d);
                run = Some(match run {
                    Some((a, _, s, c, x)) => (a, f, s + d, c + 1, x.max(d)),
                    None => (f, f, d, 1, d),
                });
            } else {
                close(&mut run, &mut ranges);
            }
        }
        close(&mut run, &mut ranges);
        if n == 0 {
            continue;
        }
        let mean = sum / n as f64;
        bones.push(BoneReport {
            joint: m,
            name: map.names[m].clone(),
            frames_filled: n,
            reference_m,
            mean_mm: mean * 1000.0,
            max_mm: max * 1000.0,
            mean_percent: 100.0 * mean / reference_m,
            max_percent: 100.0 * max / reference_m,
            ranges,
        });
    }
    Ok(bones)
}

/// The report as JSON: the bones, the unmapped rig joints and the map's scheme.
pub fn report_json(report: &RepairReport) -> serde_json::Value {
    report_json_of(
        &report.bones,
        &report.unmapped,
        &report.map,
        report.filled.filled.data.iter().filter(|f| **f).count(),
    )
}

/// [`report_json`] from its parts (for a caller that kept the report but not the filled
/// positions): `filled_samples` is the count of filled model-space samples.
pub fn report_json_of(
    bones: &[BoneReport],
    unmapped: &[String],
    map: &JointMap,
    filled_samples: usize,
) -> serde_json::Value {
    let bones: Vec<serde_json::Value> = bones
        .iter()
        .map(|b| {
            serde_json::json!({
                "bone": b.name,
                "frames_filled": b.frames_filled,
                "reference_mm": b.reference_m * 1000.0,
                "mean_mm": b.mean_mm,
                "max_mm": b.max_mm,
                "mean_percent": b.mean_percent,
                "max_percent": b.max_percent,
                "ranges": b.ranges.iter().map(|r| serde_json::json!({
                    "frame_start": r.first,
                    "frame_end": r.last,
                    "mean_mm": r.mean_mm,
                    "max_mm": r.max_mm,
                })).collect::<Vec<_>>(),
            })
        })
        .collect();
    serde_json::json!({
        "bones": bones,
        "unmapped": unmapped,
        "joint_map": map.scheme,
        "mapped_joints": map.mapped(),
        "degenerate_joints": map.degenerate.iter().filter(|d| **d).count(),
        "filled_samples": filled_samples,
    })
}

/// The CMU joint names as owned strings (the default model joints).
pub fn cmu_model_joints() -> (Vec<String>, Vec<Option<usize>>) {
    (
        CMU_JOINTS.iter().map(|s| s.to_string()).collect(),
        CMU_PARENTS.to_vec(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fill::{fill, FillOptions, Method};
    use crate::{bvh, cmu, io};

    fn data() -> std::path::PathBuf {
        cmu::data_dir()
    }

    /// CMU 02_01 (a walk) as poses, with the CMU model's joint names and their map onto it.
    fn walk_02_01() -> (Skeleton, Vec<Pose>, Vec<String>, JointMap) {
        let (names, parents) = cmu_model_joints();
        let (skel, clip) =
            io::read_motion(&data().join("cmu/subjects/02/02_01.amc"), None).unwrap();
        let poses = kinematics::poses_from_clip(&skel, &clip).unwrap();
        let map = map_joints(&skel, &names, &parents).unwrap();
        (skel, poses, names, map)
    }

    /// Every joint of `skel` trusted in every one of `frames` frames but those of `hidden`:
    /// `(joint, frames)`.
    fn trusted_but(
        skel: &Skeleton,
        frames: usize,
        hidden: &[(usize, std::ops::Range<usize>)],
    ) -> Mask {
        let mut trusted = Mask::all_observed(frames, skel.joints.len());
        for (j, range) in hidden {
            for f in range.clone() {
                trusted.set(f, *j, false);
            }
        }
        trusted
    }

    /// `repair` with the default options.
    fn repair_default(
        skel: &Skeleton,
        poses: &[Pose],
        trusted: &Mask,
        map: &JointMap,
        filler: &mut dyn FnMut(&Positions, &Mask) -> Result<Filled>,
    ) -> Result<RepairOutcome> {
        repair(skel, poses, trusted, map, &RepairOptions::default(), filler)
    }

    /// The spline fill with the default options.
    fn spline(p: &Positions, m: &Mask) -> Result<Filled> {
        fill(Method::Spline, p, m, &FillOptions::default())
    }

    #[test]
    fn both_cgspeed_schemes_and_asf_map_every_cmu_joint() {
        let (names, parents) = cmu_model_joints();
        let d = data();
        let (mb, _) = bvh::read_bvh(&d.join("cmu/bvh/08_01_1.bvh")).unwrap();
        let map = map_joints(&mb, &names, &parents).unwrap();
        assert_eq!(map.scheme, "cgspeed-motionbuilder");
        assert_eq!(map.mapped(), 31);
        // End Sites, Neck, shoulders, finger bases and thumbs are zeroed in these files.
        assert!(
            map.degenerate.iter().filter(|d| **d).count() >= 4,
            "{map:?}"
        );
        let (max, _) = bvh::read_bvh(&d.join("cmu/bvh/131_01.bvh")).unwrap();
        let map = map_joints(&max, &names, &parents).unwrap();
        assert_eq!(map.scheme, "cgspeed-3dsmax");
        assert_eq!(map.mapped(), 31);
        let (asf, _) = io::read_motion(&d.join("cmu/subjects/02/02_01.amc"), None).unwrap();
        let map = map_joints(&asf, &names, &parents).unwrap();
        assert_eq!((map.scheme.as_str(), map.mapped()), ("asf", 31));
    }

    /// An ASF take converted to a BVH-style rig maps by CMU bone names onto exactly the ASF
    /// joints; the 3dsMax-named cgspeed files are the performer's skeleton, so their mapped
    /// limb lengths are the ASF's.
    #[test]
    fn mapped_points_match_the_asf_joints_by_position() {
        let (names, parents) = cmu_model_joints();
        let d = data();
        let (askel, aclip) = io::read_motion(&d.join("cmu/subjects/131/131_04.amc"), None).unwrap();
        let (bskel, bclip) = bvh::from_asf(&askel, &aclip).unwrap();
        let bmap = map_joints(&bskel, &names, &parents).unwrap();
        assert_eq!(
            (bmap.scheme.as_str(), bmap.mapped()),
            ("cmu-bone-names", 31)
        );
        let apos = kinematics::forward(&askel, &aclip).unwrap();
        let bpos = kinematics::forward(&bskel, &bclip).unwrap();
        let mut worst: f64 = 0.0;
        for f in (0..apos.frames).step_by(7) {
            for (m, p) in bmap.points.iter().enumerate() {
                worst = worst.max(bpos.get(f, p.unwrap()).distance(apos.get(f, m)));
            }
        }
        assert!(
            worst < 1e-9,
            "a mapped point is {worst} m from its ASF joint"
        );

        let (cskel, cclip) = bvh::read_bvh(&d.join("cmu/bvh/131_01.bvh")).unwrap();
        let cmap = map_joints(&cskel, &names, &parents).unwrap();
        let cpos = kinematics::forward(&cskel, &cclip).unwrap();
        let rest = kinematics::rest_point_lengths(&askel).unwrap();
        for bone in [
            "lfemur", "ltibia", "rfemur", "rtibia", "lhumerus", "lradius", "rhumerus", "rradius",
        ] {
            let m = names.iter().position(|n| n == bone).unwrap();
            let q = parents[m].unwrap();
            let len = cpos
                .get(0, cmap.points[m].unwrap())
                .distance(cpos.get(0, cmap.points[q].unwrap()));
            assert!(
                (len - rest[m]).abs() < 0.02 * rest[m],
                "{bone}: {len} vs {}",
                rest[m]
            );
        }
    }

    #[test]
    fn repair_restores_a_masked_arm_and_reports_bones() {
        let (skel, poses, names, map) = walk_02_01();
        let frames = poses.len();
        let lradius = skel.joint_index("lradius").unwrap();
        let trusted = trusted_but(&skel, frames, &[(lradius, 100..130)]);
        let mut calls = 0;
        let mut filler = |p: &Positions, m: &Mask| {
            calls += 1;
            spline(p, m)
        };
        let out = repair_default(&skel, &poses, &trusted, &map, &mut filler).unwrap();
        assert_eq!(calls, 1);
        // Only the masked range changed.
        for f in 0..frames {
            for j in 0..skel.joints.len() {
                if out.report.changed.observed(f, j) {
                    assert!((100..130).contains(&f), "frame {f} joint {j} changed");
                }
            }
        }
        assert!((100..130).any(|f| out.report.changed.observed(f, lradius)));
        // The repaired wrist is near the truth (a 30-frame spline gap on a walk).
        let truth = kinematics::forward_poses(&skel, &poses).unwrap();
        let got = kinematics::forward_poses(&skel, &out.poses).unwrap();
        let lwrist = names.iter().position(|n| n == "lradius").unwrap();
        let worst = (100..130)
            .map(|f| truth.get(f, lwrist).distance(got.get(f, lwrist)))
            .fold(0.0, f64::max);
        assert!(worst < 0.1, "wrist off by {worst} m");
        let bone = out
            .report
            .bones
            .iter()
            .find(|b| b.name == "lradius")
            .expect("lradius bone");
        assert_eq!(bone.frames_filled, 30);
        assert_eq!(bone.ranges.len(), 1);
        assert_eq!((bone.ranges[0].first, bone.ranges[0].last), (100, 129));
        assert!((bone.ranges[0].max_mm - bone.max_mm).abs() < 1e-9);
        assert!(bone.max_mm >= bone.mean_mm && bone.mean_mm >= 0.0);
        assert!(out.report.unmapped.is_empty());
        let json = report_json(&out.report);
        assert_eq!(json["joint_map"], "asf");
    }

    /// `repair_with` hands out each frame with a hidden point once, in order, and no other;
    /// with the untouched frames being the input, that is `repair`'s motion.
    #[test]
    fn repair_with_hands_out_only_frames_with_hidden_points_in_order() {
        let (skel, poses, _, map) = walk_02_01();
        let frames = poses.len();
        let (lhumerus, rtibia) = (
            skel.joint_index("lhumerus").unwrap(),
            skel.joint_index("rtibia").unwrap(),
        );
        let hidden = [
            (lhumerus, 0..20),
            (lhumerus, 150..190),
            (rtibia, 170..frames),
        ];
        let trusted = trusted_but(&skel, frames, &hidden);
        let whole = repair_default(&skel, &poses, &trusted, &map, &mut spline).unwrap();
        let mut handed = Vec::new();
        let mut merged = poses.clone();
        let report = repair_with(
            &skel,
            poses.as_slice(),
            &trusted,
            &map,
            &RepairOptions::default(),
            &mut spline,
            &mut |f, pose| {
                handed.push(f);
                merged[f] = pose;
                Ok(())
            },
        )
        .unwrap();
        let expected: Vec<usize> = (0..20).chain(150..frames).collect();
        assert_eq!(handed, expected);
        assert_eq!(merged, whole.poses);
        assert_eq!(report.changed, whole.report.changed);
        assert_eq!(report.bones, whole.report.bones);
        assert!((0..frames).any(|f| whole.report.changed.observed(f, rtibia)));
    }

    #[test]
    fn nothing_masked_changes_nothing_and_bad_shapes_fail() {
        let (names, parents) = cmu_model_joints();
        let d = data();
        let (skel, clip) = bvh::read_bvh(&d.join("cmu/bvh/08_01_1.bvh")).unwrap();
        let poses = kinematics::poses_from_clip(&skel, &clip).unwrap();
        let map = map_joints(&skel, &names, &parents).unwrap();
        let trusted = trusted_but(&skel, poses.len(), &[]);
        let mut filler = |_: &Positions, _: &Mask| -> Result<Filled> { panic!("not called") };
        let out = repair_default(&skel, &poses, &trusted, &map, &mut filler).unwrap();
        assert_eq!(out.poses, poses);
        let short = trusted_but(&skel, poses.len() - 1, &[]);
        assert!(repair_default(&skel, &poses, &short, &map, &mut filler).is_err());
        // Everything masked: nothing for the filler to go on.
        let none = Mask::from_vec(
            poses.len(),
            skel.joints.len(),
            vec![false; poses.len() * skel.joints.len()],
        )
        .unwrap();
        let e = repair_default(&skel, &poses, &none, &map, &mut filler).unwrap_err();
        assert!(e.to_string().contains("nothing is observed"), "{e}");
    }

    #[test]
    fn open_gaps_reopens_long_and_edge_gaps() {
        let mut m = Mask::all_observed(20, 1);
        for f in (0..3).chain(8..10).chain(12..18) {
            m.set(f, 0, false);
        }
        let p = Positions::zeros(20, 1);
        let base = fill(Method::Linear, &p, &m, &FillOptions::default()).unwrap();
        let mut a = base.clone();
        open_gaps(&mut a, &m, 4, EdgePolicy::Fill);
        assert!(a.filled.observed(0, 0) && a.filled.observed(8, 0) && !a.filled.observed(12, 0));
        assert!(a.positions.get(12, 0).x.is_nan());
        let mut b = base;
        open_gaps(&mut b, &m, 0, EdgePolicy::Leave);
        assert!(!b.filled.observed(0, 0) && b.filled.observed(8, 0) && b.filled.observed(12, 0));
    }
}
