//! Topics, and the one message type of our own (`clfd.TaskState`) with its protobuf schema.

use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};
use serde::{Deserialize, Serialize};

/// The topic names of a demo file.
pub struct Topics;

impl Topics {
    pub const JOINT_STATES: &'static str = "/robot/joint_states";
    pub const TCP_POSE: &'static str = "/robot/tcp_pose";
    pub const BOX_POSE: &'static str = "/box/pose";
    pub const GOAL_POSE: &'static str = "/goal/pose";
    pub const TASK_STATE: &'static str = "/task/state";
    /// `foxglove.FrameTransforms`: every frame's pose in `world` at the step (robot links,
    /// cameras, box, goal), what Foxglove's 3D panel places things with.
    pub const TRANSFORMS: &'static str = "/tf";

    /// `/camera/<name>/image`.
    pub fn camera(name: &str) -> String {
        format!("/camera/{name}/image")
    }

    /// `/camera/<name>/calibration` (`foxglove.CameraCalibration`).
    pub fn calibration(name: &str) -> String {
        format!("/camera/{name}/calibration")
    }

    /// The camera name of an image topic.
    pub fn camera_of(topic: &str) -> Option<&str> {
        topic.strip_prefix("/camera/")?.strip_suffix("/image")
    }
}

/// How images are stored: raw RGB in `foxglove.RawImage` (fast to read, zstd-compressed
/// chunks) or PNG in `foxglove.CompressedImage` (smaller).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageEncoding {
    Raw,
    Png,
}

/// The scripted demonstrator's phases, in the order it runs them: the values of
/// [`TaskState::phase`].
pub const PHASES: [&str; 8] = [
    "approach", "descend", "close", "lift", "carry", "lower", "open", "retreat",
];

/// Per-step task information that no Foxglove schema covers.
#[derive(Clone, PartialEq, prost::Message)]
pub struct TaskState {
    /// Control step since reset.
    #[prost(uint32, tag = "1")]
    pub step: u32,
    /// `pick` or `place`.
    #[prost(string, tag = "2")]
    pub stage: String,
    /// The box rests on the goal plane.
    #[prost(bool, tag = "3")]
    pub success: bool,
    /// Both fingers touch the box.
    #[prost(bool, tag = "4")]
    pub grasped: bool,
    /// Gripper command in [-1, 1] (-1 closed).
    #[prost(double, tag = "5")]
    pub gripper_command: f64,
    /// The action that led to this step (7 joint velocities, gripper); empty at step 0.
    #[prost(double, repeated, tag = "6")]
    pub action: Vec<f64>,
    /// The box is held and lifted clear of the table: the pick stage's success (absent, so
    /// false, in files written before it existed).
    #[prost(bool, tag = "7")]
    pub picked: bool,
    /// The demonstrator's phase (one of [`PHASES`]) whose command led to this step; empty in
    /// files written before it existed.
    #[prost(string, tag = "8")]
    pub phase: String,
}

impl TaskState {
    pub const SCHEMA_NAME: &'static str = "clfd.TaskState";

    /// The serialized `FileDescriptorSet` of `clfd.TaskState`, as MCAP's protobuf profile wants.
    pub fn schema() -> Vec<u8> {
        let field = |name: &str, number: i32, ty: Type, label: Label| FieldDescriptorProto {
            name: Some(name.into()),
            number: Some(number),
            r#type: Some(ty as i32),
            label: Some(label as i32),
            json_name: Some(name.into()),
            ..Default::default()
        };
        let file = FileDescriptorProto {
            name: Some("clfd/TaskState.proto".into()),
            package: Some("clfd".into()),
            syntax: Some("proto3".into()),
            message_type: vec![DescriptorProto {
                name: Some("TaskState".into()),
                field: vec![
                    field("step", 1, Type::Uint32, Label::Optional),
                    field("stage", 2, Type::String, Label::Optional),
                    field("success", 3, Type::Bool, Label::Optional),
                    field("grasped", 4, Type::Bool, Label::Optional),
                    field("gripper_command", 5, Type::Double, Label::Optional),
                    field("action", 6, Type::Double, Label::Repeated),
                    field("picked", 7, Type::Bool, Label::Optional),
                    field("phase", 8, Type::String, Label::Optional),
                ],
                ..Default::default()
            }],
            ..Default::default()
        };
        FileDescriptorSet { file: vec![file] }.encode_to_vec()
    }
}
