//! Errors of the datasets crate: each names the file and what is wrong with it.

use std::path::PathBuf;

/// A data-loading failure.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file or folder could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file's contents are not what its format requires.
    #[error("{path}: {problem}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, in words.
        problem: String,
    },
    /// A download failed.
    #[error("download of {url}: {problem}")]
    Download {
        /// The address.
        url: String,
        /// What went wrong.
        problem: String,
    },
    /// A setting is invalid.
    #[error("invalid value for `{field}`: {reason}")]
    Config {
        /// The field name.
        field: &'static str,
        /// Why.
        reason: String,
    },
    /// The background thread that prepares batches stopped before the epoch's end.
    #[error("batch preparation failed after {received} of {expected} batches: {reason}")]
    Producer {
        /// Batches received.
        received: usize,
        /// Batches the epoch has.
        expected: usize,
        /// The thread's panic message, or why it stopped.
        reason: String,
    },
    /// An error from candle while building tensors.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl DataError {
    pub(crate) fn format(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        DataError::Format {
            path: path.into(),
            problem: problem.into(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }
}

/// `Result` with [`DataError`].
pub type Result<T> = std::result::Result<T, DataError>;
