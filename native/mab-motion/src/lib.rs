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

/// Names for an enum of unit variants: `ALL` (the variants in the order given), `name()`
/// (`$doc` says what the name is for) and `Display` by that name; with `parse "WHAT"`, also
/// `FromStr` by name, refusing others with "unknown WHAT "s" (a, b or c)".
macro_rules! named_enum {
    ($(#[$doc:meta])* $ty:ident { $($variant:ident => $name:literal),+ $(,)? }) => {
        impl $ty {
            /// Every value, in declaration order.
            pub const ALL: [$ty; [$($name),+].len()] = [$($ty::$variant),+];

            $(#[$doc])*
            pub fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
    ($(#[$doc:meta])* $ty:ident parse $what:literal { $($body:tt)+ }) => {
        named_enum!($(#[$doc])* $ty { $($body)+ });

        impl std::str::FromStr for $ty {
            type Err = $crate::Error;
            fn from_str(s: &str) -> $crate::Result<Self> {
                $ty::ALL.into_iter().find(|v| v.name() == s).ok_or_else(|| {
                    let names: Vec<&str> = $ty::ALL.iter().map(|v| v.name()).collect();
                    let (last, rest) = names.split_last().expect("a named enum has variants");
                    $crate::Error::Invalid(format!(
                        "unknown {} {s:?} ({} or {last})",
                        $what,
                        rest.join(", ")
                    ))
                })
            }
        }
    };
}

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
