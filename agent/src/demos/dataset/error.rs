//! The one error type of a dataset: every variant names the file.

use std::path::{Path, PathBuf};

/// Everything that can go wrong with a dataset; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file is not what the dataset format says it must be.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

pub(super) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.to_path_buf(), source }
}

pub(super) fn invalid(path: &Path, reason: impl std::fmt::Display) -> DatasetError {
    DatasetError::Invalid { path: path.to_path_buf(), reason: reason.to_string() }
}
