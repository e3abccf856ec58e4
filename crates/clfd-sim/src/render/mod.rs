//! Headless rendering of the world's cameras with wgpu: no window, no display server.
//!
//! The whole scene is one static vertex buffer in which every vertex carries the index of the
//! visual it belongs to; each frame uploads one transform per visual and one view-projection
//! per camera, and draws all requested cameras into stacked viewports of one colour + depth
//! target in a single render pass, with a single copy and a single readback. On llvmpipe the
//! cost is geometry, so the robot is drawn at a level of detail ([`crate::Lod`]).

mod camera;
mod frame;
mod gpu;
mod image;
mod mesh;

pub(crate) use camera::MIN_ACCEPTANCE;
pub use frame::{PendingFrame, MAX_RESOLUTION};
pub use gpu::{ensure_runtime_dir, Renderer};
pub use image::{contact_sheet, Image};
