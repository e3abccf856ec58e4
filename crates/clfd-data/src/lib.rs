//! The MCAP demonstration store.
//!
//! A data set is a directory: `manifest.json` (what the set is meant to hold: cameras,
//! resolution, splits, format version) and one MCAP file per completed demo
//! (`demo_00042.mcap`). Every message uses a Foxglove schema where one exists
//! (`foxglove.RawImage` or `foxglove.CompressedImage` on `/camera/<name>/image`,
//! `foxglove.JointStates` on `/robot/joint_states`, `foxglove.PoseInFrame` on `/box/pose`,
//! `/goal/pose` and `/robot/tcp_pose`) and `clfd.TaskState` (stage, phase, success, grasp, action)
//! on `/task/state`, and for Foxglove's 3D panel `foxglove.CameraCalibration` on
//! `/camera/<name>/calibration` and `foxglove.FrameTransforms` on `/tf`; every message of one
//! control step carries the same log time (a real date: the data set's time origin plus the
//! step's simulated time). A demo is
//! written to `*.mcap.partial` and renamed when complete, so a crash loses only the demo in
//! progress. [`DemoFile`] reads any frame through the MCAP summary and message indexes with a
//! cache of decompressed chunks; [`DemoStore`] reads batches in parallel.

mod error;
mod messages;
mod reader;
mod store;
mod writer;

pub use error::DataError;
pub use messages::{ImageEncoding, TaskState, Topics, PHASES};
pub use reader::{DemoFile, DemoMetadata, DemoStates};
pub use store::{
    demo_file_name, is_safe_name, time_origin_now, DemoInfo, DemoStore, Manifest, RobotInfo, Split,
    FORMAT_VERSION, MAX_DEMOS,
};
pub use writer::{CameraIntrinsics, DemoWriter, FramePose, RobotRecord, StepRecord};

/// The largest image side a data set may declare. Sizes come from files: a manifest of
/// 65536 x 65536 overflowed a multiply and asked for 2 TB; one of 0 divided by zero.
pub const MAX_IMAGE_SIDE: u32 = 16384;

/// Why `width x height` images cannot be in a data set, if they cannot.
pub(crate) fn check_image_size(width: u32, height: u32) -> Result<(), String> {
    if !(1..=MAX_IMAGE_SIDE).contains(&width) || !(1..=MAX_IMAGE_SIDE).contains(&height) {
        return Err(format!(
            "images of {width}x{height}: each side must be in 1..={MAX_IMAGE_SIDE}"
        ));
    }
    Ok(())
}

/// Helpers for tests of this crate and its users: a deterministic robot record per step.
#[doc(hidden)]
pub mod writer_support {
    use crate::{RobotRecord, TaskState};

    /// A made-up but deterministic robot state for step `step`.
    pub fn robot_record(step: usize) -> RobotRecord {
        let t = step as f32 * 0.1;
        RobotRecord {
            joint_positions: std::array::from_fn(|j| t + j as f32),
            joint_velocities: std::array::from_fn(|j| -t * j as f32),
            finger_positions: [0.04 - t * 0.001, 0.04 - t * 0.001],
            tcp: ([0.3, 0.0, 0.4 - t * 0.01], [1.0, 0.0, 0.0, 0.0]),
            box_pose: ([0.5, 0.1, 0.025 + t * 0.001], [0.0, 0.0, 0.0, 1.0]),
            goal_pose: ([0.4, -0.2, 0.002], [0.0, 0.0, 0.0, 1.0]),
            task: TaskState {
                step: step as u32,
                stage: if step >= 5 {
                    "place".into()
                } else {
                    "pick".into()
                },
                success: false,
                grasped: step >= 3,
                picked: step >= 5,
                phase: crate::PHASES[(step / 2).min(7)].into(),
                gripper_command: 1.0,
                action: if step == 0 { vec![] } else { vec![0.1; 8] },
            },
        }
    }
}
