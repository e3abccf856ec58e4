//! The one error type of the store: every variant names the file or argument at fault.

use std::path::PathBuf;

/// Why a data set or demo file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a readable MCAP demo: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Manifest { path: PathBuf, reason: String },
    #[error("{path}: no camera {camera:?} (this demo has {known})")]
    MissingCamera {
        path: PathBuf,
        camera: String,
        known: String,
    },
    #[error("{path}: step {step} is out of range (the demo has {steps} steps)")]
    MissingStep {
        path: PathBuf,
        step: usize,
        steps: usize,
    },
    #[error("demo {demo} is out of range (the data set has {demos} demos)")]
    MissingDemo { demo: usize, demos: usize },
    #[error("{0}")]
    InvalidInput(String),
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        // "No space left on device" reads as a generic I/O failure to many users.
        let source = if source.kind() == std::io::ErrorKind::StorageFull {
            std::io::Error::new(source.kind(), format!("the disk is full ({source})"))
        } else {
            source
        };
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// An error of the MCAP writer: I/O (a full disk, say) stays I/O, naming the file; only
    /// the writer's own complaints are format errors.
    pub(crate) fn writing(path: impl Into<PathBuf>, error: mcap::McapError) -> Self {
        match error {
            mcap::McapError::Io(source) => Self::io(path, source),
            other => Self::corrupt(path, other),
        }
    }

    pub(crate) fn corrupt(path: impl Into<PathBuf>, reason: impl std::fmt::Display) -> Self {
        Self::Corrupt {
            path: path.into(),
            reason: reason.to_string(),
        }
    }
}
