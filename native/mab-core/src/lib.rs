//! The use cases of mab, each implemented once: filling with a method made ready ([`fill`]:
//! the classical fillers and the network over `mab_model::methods::fill`, the one dispatch),
//! the detection of a take's suspicious ranges ([`detect`]: mab-motion's detection on bones),
//! the repair of a take ([`repair`]: the filler's joints, the joint map, mab-motion's repair),
//! training and fine-tuning ([`train`]: mab-model's one training loop), and the benchmark
//! ([`bench`]: a split's clips, filled and scored under PROTOCOL.md's settings). `mab`
//! (mab-cli) and libmab (mab-ffi) are adapters over them: they parse arguments or pointers,
//! report progress and write output, and hold no algorithm of their own.
//!
//! The data path: files → mab-motion → mab-model → mab-core → { mab-cli, mab-ffi }.

#![forbid(unsafe_code)]

pub mod bench;
pub mod detect;
pub mod fill;
pub mod repair;
pub mod train;

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What went wrong, by kind: the front ends turn kinds into exit messages or `mab_status`
/// codes, never by reading the message.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Motion(#[from] mab_motion::Error),
    #[error(transparent)]
    Model(#[from] mab_model::error::Error),
    /// The network was asked for without a model.
    #[error("{0}")]
    ModelRequired(String),
    /// A joint name or index that the rig or the joint set does not have, or a joint map that
    /// maps nothing.
    #[error("{0}")]
    UnknownJoint(String),
    /// None of the filler's `joints` maps onto the rig by the built-in rules.
    #[error(
        "none of the model's {joints} joints maps onto this rig's points by the built-in rules \
         (CMU ASF names, cgspeed BVH names, point names)"
    )]
    NothingMapped { joints: usize },
    /// Sizes that do not fit together.
    #[error("{0}")]
    Shape(String),
    /// A value that is not acceptable.
    #[error("{0}")]
    Invalid(String),
    /// Nothing to work from (no usable clip, nothing observed).
    #[error("{0}")]
    NothingObserved(String),
    /// The caller's progress callback stopped the work.
    #[error("{0}")]
    Cancelled(String),
}
