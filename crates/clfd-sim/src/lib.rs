//! The Panda pick-and-place world, its scripted demonstrator and its headless renderer.
//!
//! [`World`] owns the Rapier simulation: a Franka Panda multibody on a table, a red box and a
//! green goal plane, stepped with joint-velocity [`Action`]s at the control rate. The
//! [`Demonstrator`] drives it through pick and place with inverse kinematics. [`Renderer`]
//! draws the world's [`Scene`] from five cameras with wgpu, offscreen, on any adapter
//! (llvmpipe included). Everything is set by a [`SceneConfig`].

mod config;
mod demonstrator;
mod error;
mod generate;
mod render;
mod robot;
mod scene;
pub mod throughput;
mod world;

pub use config::{
    CameraConfig, CameraMount, CubeConfig, DomainRandomization, GoalConfig, PhysicsConfig,
    PlacementConfig, RandomCameras, RenderConfig, RobotConfig, SceneConfig, TableConfig,
};
pub use demonstrator::{record_demo, DemoSummary, Demonstrator, Phase};
pub use error::SimError;
pub use generate::{generate, GenerateOptions, GenerateReport, GENERATOR_VERSION};
pub use render::{
    contact_sheet, ensure_runtime_dir, Image, PendingFrame, Renderer, MAX_RESOLUTION,
};
pub use robot::{
    bundled_panda_urdf, python_site_packages, resolve_robot_urdf, robot_choice, robot_info,
    ARM_JOINTS, EXAMPLE_ROBOT_DATA_PANDA,
};
pub use scene::{Attachment, Lod, Scene, Visual, VisualShape};
pub use world::{Action, Snapshot, Stage, State, World, LIFT_CLEARANCE};

/// Rapier's math types, re-exported so callers need not depend on rapier3d.
pub use rapier3d::math::{Pose, Real, Rotation, Vector};
