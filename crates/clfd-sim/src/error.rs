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
    #[error(
        "no graphics adapter found (backends tried: {backends}: {reason}). On Debian install \
         mesa-vulkan-drivers libvulkan1 (Vulkan on the CPU) or libegl1 libgl1-mesa-dri (GL/EGL), \
         or set WGPU_BACKEND=vulkan|gl"
    )]
    NoAdapter { backends: String, reason: String },
    #[error("unknown camera {name:?}; the cameras are: {known}")]
    UnknownCamera { name: String, known: String },
    #[error("resolution {width}x{height} is out of range (1 to {max} per side)")]
    Resolution { width: u32, height: u32, max: u32 },
    #[error("rendering failed: {0}")]
    Render(String),
    #[error(transparent)]
    Data(#[from] clfd_data::DataError),
    #[error("snapshot cannot be restored: {0}")]
    Snapshot(String),
}
