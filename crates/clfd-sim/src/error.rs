//! The one error type of the simulation crate.

use std::path::PathBuf;

/// Why the world could not be built or stepped.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("cannot read URDF {path}: {reason}")]
    Urdf { path: PathBuf, reason: String },
    #[error("URDF {urdf}: mesh {mesh} cannot be used: {reason}")]
    Mesh {
        urdf: PathBuf,
        mesh: String,
        reason: String,
    },
    #[error("URDF {path} is not Panda-like: {reason}")]
    NotPandaLike { path: PathBuf, reason: String },
    #[error("invalid action: {0}")]
    InvalidAction(String),
    #[error("invalid scene config: {0}")]
    Config(String),
    #[error("cannot read scene config {path}: {reason}")]
    ConfigFile { path: PathBuf, reason: String },
    #[error("snapshot cannot be restored: {0}")]
    Snapshot(String),
}
