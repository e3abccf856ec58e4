//! The Panda pick-and-place world, its scripted demonstrator and (to come) the headless renderer.
//!
//! [`World`] owns the Rapier simulation: a Franka Panda multibody on a table, a red box and a
//! green goal plane, stepped with joint-velocity [`Action`]s at the control rate. The
//! [`Demonstrator`] drives it through pick and place with inverse kinematics. Everything is
//! set by a [`SceneConfig`].

mod config;
mod demonstrator;
mod error;
mod robot;
mod world;

pub use config::{
    CubeConfig, GoalConfig, PhysicsConfig, PlacementConfig, RobotConfig, SceneConfig, TableConfig,
};
pub use demonstrator::{record_demo, DemoSummary, Demonstrator};
pub use error::SimError;
pub use robot::{bundled_panda_urdf, ARM_JOINTS};
pub use world::{Action, Snapshot, Stage, State, World};

/// Rapier's math types, re-exported so callers need not depend on rapier3d.
pub use rapier3d::math::{Pose, Real, Rotation, Vector};
