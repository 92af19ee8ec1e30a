//! Pure motion data for mab: skeletons and clips, the ASF/AMC, BVH and C3D readers (and a BVH
//! writer), forward and inverse kinematics, occlusion masks, accuracy metrics and the classical
//! gap fillers.
//!
//! Conventions used throughout:
//! - a [`Skeleton`] keeps its lengths in the file's own units; [`Skeleton::metres_per_unit`]
//!   converts them, and forward kinematics answers in metres, y up;
//! - a [`Clip`] is one flat buffer of `frames × channels` values as the file stores them
//!   (degrees for rotations, file units for translations);
//! - world positions are a [`Positions`] array `(frames, points, 3)` in metres, and which
//!   entries are observed is a [`Mask`] `(frames, points)`, 1 = observed.
#![forbid(unsafe_code)]

pub mod amc;
pub mod asf;
pub mod bvh;
pub mod c3d;
pub mod cmu;
pub mod detect;
pub mod error;
pub mod fill;
pub mod io;
pub mod kinematics;
mod linalg;
pub mod masks;
pub mod metrics;
pub mod positions;
pub mod repair;
pub mod rotation;
pub mod skeleton;
mod text;

pub use error::{Error, Result};
pub use positions::{Mask, Positions};
pub use skeleton::{Axis, Channel, Clip, Joint, Point, PointKind, Skeleton, SourceFormat};
