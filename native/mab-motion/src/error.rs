//! One error type for the whole crate. Parse errors say where (file, line) and what was expected.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A text or binary file does not follow its format. `line` is 1-based; 0 means "not tied
    /// to a line" (binary formats use `line` 0 and say the byte offset in `message`).
    #[error("{}{}: {message}", file.display(), if *line > 0 { format!(":{line}") } else { String::new() })]
    Parse {
        file: PathBuf,
        line: usize,
        message: String,
    },
    /// Arrays whose shapes do not agree.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// Values that are not acceptable (NaN in observed entries, unknown joints, ...).
    #[error("invalid input: {0}")]
    Invalid(String),
    /// Input with no observed value to work from (the message says what was empty). A kind of
    /// its own so that front ends can tell it apart without reading the message.
    #[error("invalid input: {0}")]
    NothingObserved(String),
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    pub fn parse(file: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        Error::Parse {
            file: file.into(),
            line,
            message: message.into(),
        }
    }
}
