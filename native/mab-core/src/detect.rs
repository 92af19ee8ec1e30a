//! The detection of a take's suspicious ranges, the one `mab repair --detect` and libmab's
//! `mab_detect_poses` (the Blender add-on's Detect) share: mab-motion's
//! [`detect_take`] on the take's poses (positions by forward kinematics, the rules of which
//! points count, ranges on bones). It is mab-motion's function itself, named here so that
//! the front ends reach every use case through mab-core; its errors are `mab_motion::Error`,
//! which [`crate::Error::Motion`] carries.

pub use mab_motion::detect::{detect_take, BoneRange, DetectOptions, Kind};
