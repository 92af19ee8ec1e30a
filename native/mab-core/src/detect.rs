//! The detection of a take's suspicious ranges, the one `mab repair --detect` and libmab's
//! `mab_detect_poses` (the Blender add-on's Detect) share: mab-motion's
//! [`detect_take`](mab_motion::detect::detect_take) on the take's poses, ranges on bones.

use crate::Result;
use mab_motion::kinematics::PoseSource;
use mab_motion::{Mask, Skeleton};

pub use mab_motion::detect::{BoneRange, DetectOptions, Kind};

/// The suspicious ranges of the take `poses` of `skel` captured at `fps`, read only where
/// `keyed` (`(frames, joints)`, `true` = the joint has its key there; `None` = every key)
/// says, sorted by joint, then first frame, then kind.
pub fn detect_take<P: PoseSource + ?Sized>(
    skel: &Skeleton,
    poses: &P,
    keyed: Option<&Mask>,
    fps: f64,
    opts: &DetectOptions,
) -> Result<Vec<BoneRange>> {
    Ok(mab_motion::detect::detect_take(
        skel, poses, keyed, fps, opts,
    )?)
}
