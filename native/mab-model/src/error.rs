//! The crate's error type. Every fallible call in mab-model returns [`Result`]; candle's own
//! errors are wrapped so `?` works on tensor code, and the variants a caller can act on (a bad
//! configuration, input of the wrong shape or with non-finite values, a corrupt model file) are
//! kept apart from them.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor operation failed (usually a shape bug or an unsupported device).
    #[cfg(feature = "network")]
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    /// An error from the motion core (readers, kinematics, masks).
    #[error(transparent)]
    Motion(#[from] mab_motion::Error),
    /// A [`crate::config::Config`] whose sizes do not fit together.
    #[error("bad model configuration: {0}")]
    Config(String),
    /// Arrays whose shapes do not agree with the model or with each other.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// Values that are not acceptable (NaN in observed entries, a mask that is not 0/1, ...).
    #[error("invalid input: {0}")]
    Invalid(String),
    /// Input with no observed value to work from (the message says what was empty).
    #[error("invalid input: {0}")]
    NothingObserved(String),
    /// A model file (or byte buffer) that is not a valid mab model; the message says what is wrong.
    #[error("corrupt model file: {0}")]
    ModelFile(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
