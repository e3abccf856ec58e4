//! Writing one demo: messages step by step into `*.mcap.partial`, renamed when finished.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use foxglove::messages::{
    CameraCalibration, CompressedImage, FrameTransform, FrameTransforms, JointState, JointStates,
    Pose, PoseInFrame, Quaternion, RawImage, Timestamp, Vector3,
};
use foxglove::Encode;
use prost::Message as _;

use crate::messages::{ImageEncoding, TaskState, Topics};
use crate::reader::DemoMetadata;
use crate::DataError;

/// Bytes of a chunk before it is compressed and flushed: an image or two per chunk keeps a
/// random frame read to one small decompression. Measured for #18 (4 demos, 128 px, five
/// cameras, CPU time per random frame read): 256 KiB chunks made files 8 % smaller but reads
/// 1.9x slower, 1 MiB 28 % smaller and 4.7x slower; zstd level 9 instead of the default 3 made
/// them 9.5 % smaller at equal read speed but generation 15 % slower. Training reads random
/// frames every epoch, so the reads won.
const CHUNK_SIZE: u64 = 64 * 1024;

/// Names of the joints in `/robot/joint_states`.
pub(crate) const JOINT_NAMES: [&str; 9] = [
    "panda_joint1",
    "panda_joint2",
    "panda_joint3",
    "panda_joint4",
    "panda_joint5",
    "panda_joint6",
    "panda_joint7",
    "panda_finger_joint1",
    "panda_finger_joint2",
];

/// Everything recorded at one control step.
pub struct StepRecord<'a> {
    pub step: u32,
    /// Simulated time of the step, nanoseconds. Every message of the step is logged at the
    /// writer's time origin plus this (see [`DemoWriter::with_time_origin`]).
    pub time_ns: u64,
    /// RGB bytes (`height x width x 3`) per camera, in the writer's camera order.
    pub images: &'a [&'a [u8]],
    /// Robot state; `None` for image-only demos (real videos).
    pub robot: Option<RobotRecord>,
    /// Frame poses for `/tf` (needs [`DemoWriter::with_calibrations`]); empty without.
    pub frames: &'a [FramePose],
}

/// A frame's pose in its parent frame at one step: a robot link, a camera's optical frame
/// (x right, y down, z forward, as `foxglove.CameraCalibration` wants), the box.
#[derive(Debug, Clone, PartialEq)]
pub struct FramePose {
    pub parent: String,
    pub frame: String,
    pub translation: [f32; 3],
    /// Quaternion `x, y, z, w`.
    pub rotation: [f32; 4],
}

/// A pinhole camera's intrinsics in pixels (the principal point with pixel centres at
/// integer coordinates, as in OpenCV and ROS), written as `foxglove.CameraCalibration`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraIntrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// The robot and object state of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotRecord {
    pub joint_positions: [f32; 7],
    pub joint_velocities: [f32; 7],
    pub finger_positions: [f32; 2],
    pub tcp: ([f32; 3], [f32; 4]),
    pub box_pose: ([f32; 3], [f32; 4]),
    pub goal_pose: ([f32; 3], [f32; 4]),
    pub task: TaskState,
}

/// Writes one demo file. Dropping it unfinished deletes the partial file.
pub struct DemoWriter {
    path: PathBuf,
    partial: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: HashMap<String, u16>,
    cameras: Vec<String>,
    width: u32,
    height: u32,
    encoding: ImageEncoding,
    sequence: u32,
    steps: usize,
    /// Added to every step's simulated time to give its log time.
    time_origin_ns: u64,
    /// Per camera (writer order), when calibrations and `/tf` are written.
    calibrations: Option<Vec<CameraIntrinsics>>,
}

fn vector(p: [f32; 3]) -> Vector3 {
    Vector3 {
        x: p[0] as f64,
        y: p[1] as f64,
        z: p[2] as f64,
    }
}

fn quaternion(q: [f32; 4]) -> Quaternion {
    Quaternion {
        x: q[0] as f64,
        y: q[1] as f64,
        z: q[2] as f64,
        w: q[3] as f64,
    }
}

fn pose_in_frame(time: Timestamp, (p, q): ([f32; 3], [f32; 4])) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(time),
        frame_id: "world".into(),
        pose: Some(Pose {
            position: Some(vector(p)),
            orientation: Some(quaternion(q)),
        }),
    }
}

fn encode_png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header().map_err(|e| e.to_string())?;
    writer.write_image_data(rgb).map_err(|e| e.to_string())?;
    writer.finish().map_err(|e| e.to_string())?;
    Ok(out)
}

impl DemoWriter {
    /// Starts `path`, written as `path.<pid>-<n>.partial` (a name no other writer, in this
    /// process or another, uses) until [`DemoWriter::finish`] renames it into place.
    pub fn create(
        path: &Path,
        cameras: &[String],
        width: u32,
        height: u32,
        encoding: ImageEncoding,
        with_robot: bool,
    ) -> Result<Self, DataError> {
        if width == 0 || height == 0 {
            return Err(DataError::InvalidInput(format!(
                "image size {width}x{height}"
            )));
        }
        static WRITERS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = WRITERS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let partial = path.with_extension(format!("mcap.{}-{n}.partial", std::process::id()));
        // create_new: a planted file or link of that name is refused, never written through.
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&partial)
            .map_err(|e| DataError::io(&partial, e))?;
        let mcap_error = |e: mcap::McapError| DataError::writing(&partial, e);
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(CHUNK_SIZE))
            .profile("")
            .library(format!("clfd-data {}", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(mcap_error)?;
        let mut channels = HashMap::new();
        let mut add = |writer: &mut mcap::Writer<_>, topic: String, name: &str, data: &[u8]| {
            let schema = writer.add_schema(name, "protobuf", data)?;
            let id = writer.add_channel(schema, &topic, "protobuf", &BTreeMap::new())?;
            channels.insert(topic, id);
            Ok::<_, mcap::McapError>(())
        };
        let schema_of = |s: Option<foxglove::Schema>| s.map(|s| (s.name, s.data.into_owned()));
        let (image_name, image_schema) = match encoding {
            ImageEncoding::Raw => schema_of(RawImage::get_schema()),
            ImageEncoding::Png => schema_of(CompressedImage::get_schema()),
        }
        .unwrap_or_default();
        for camera in cameras {
            add(
                &mut writer,
                Topics::camera(camera),
                &image_name,
                &image_schema,
            )
            .map_err(mcap_error)?;
        }
        if with_robot {
            let (joints_name, joints_schema) =
                schema_of(JointStates::get_schema()).unwrap_or_default();
            add(
                &mut writer,
                Topics::JOINT_STATES.into(),
                &joints_name,
                &joints_schema,
            )
            .map_err(mcap_error)?;
            let (pose_name, pose_schema) = schema_of(PoseInFrame::get_schema()).unwrap_or_default();
            for topic in [Topics::TCP_POSE, Topics::BOX_POSE, Topics::GOAL_POSE] {
                add(&mut writer, topic.into(), &pose_name, &pose_schema).map_err(mcap_error)?;
            }
            add(
                &mut writer,
                Topics::TASK_STATE.into(),
                TaskState::SCHEMA_NAME,
                &TaskState::schema(),
            )
            .map_err(mcap_error)?;
        }
        Ok(Self {
            path: path.into(),
            partial,
            writer: Some(writer),
            channels,
            cameras: cameras.to_vec(),
            width,
            height,
            encoding,
            sequence: 0,
            steps: 0,
            time_origin_ns: 0,
            calibrations: None,
        })
    }

    /// Starts demo `index` of the data set in `dir` with `manifest`: its cameras, image size,
    /// encoding and time origin. `with_robot` adds the robot and task state topics.
    pub fn for_demo(
        dir: &Path,
        manifest: &crate::Manifest,
        index: usize,
        with_robot: bool,
    ) -> Result<Self, DataError> {
        let writer = Self::create(
            &crate::DemoStore::demo_path(dir, index),
            &manifest.cameras,
            manifest.width,
            manifest.height,
            manifest.image_encoding,
            with_robot,
        )?;
        Ok(writer.with_time_origin(manifest.time_origin_ns))
    }

    /// Logs every message at `origin_ns` (nanoseconds since the Unix epoch, e.g. when the
    /// generation started) plus the step's simulated time, so viewers show a real date; the
    /// origin is recorded in the metadata (`time_origin_ns`), so simulated time stays
    /// `log_time - time_origin_ns`. Without it log times are simulated time (from 1970).
    pub fn with_time_origin(mut self, origin_ns: u64) -> Self {
        self.time_origin_ns = origin_ns;
        self
    }

    /// Writes, at every step, `foxglove.CameraCalibration` on `/camera/<name>/calibration`
    /// (one per camera, in the writer's camera order, frame = the camera name) and
    /// `foxglove.FrameTransforms` on `/tf` (the step's [`StepRecord::frames`]).
    pub fn with_calibrations(
        mut self,
        calibrations: Vec<CameraIntrinsics>,
    ) -> Result<Self, DataError> {
        if calibrations.len() != self.cameras.len() {
            return Err(DataError::InvalidInput(format!(
                "{} calibrations for {} cameras",
                calibrations.len(),
                self.cameras.len()
            )));
        }
        if let Some(bad) = calibrations
            .iter()
            .find(|c| ![c.fx, c.fy, c.cx, c.cy].iter().all(|v| v.is_finite()) || c.fx <= 0.0)
        {
            return Err(DataError::InvalidInput(format!(
                "camera intrinsics {bad:?}: need finite values and fx > 0"
            )));
        }
        let partial = self.partial.clone();
        let writer = self
            .writer
            .as_mut()
            .ok_or_else(|| DataError::InvalidInput("demo already finished".into()))?;
        let mcap_error = |e: mcap::McapError| DataError::writing(&partial, e);
        let mut add = |topic: String, schema: Option<foxglove::Schema>| {
            let schema = schema
                .ok_or_else(|| DataError::InvalidInput(format!("{topic}: no Foxglove schema")))?;
            let id = writer
                .add_schema(&schema.name, "protobuf", &schema.data)
                .and_then(|id| writer.add_channel(id, &topic, "protobuf", &BTreeMap::new()))
                .map_err(mcap_error)?;
            self.channels.insert(topic, id);
            Ok::<_, DataError>(())
        };
        for camera in &self.cameras {
            add(Topics::calibration(camera), CameraCalibration::get_schema())?;
        }
        add(Topics::TRANSFORMS.into(), FrameTransforms::get_schema())?;
        self.calibrations = Some(calibrations);
        Ok(self)
    }

    fn write(&mut self, topic: &str, time_ns: u64, data: &[u8]) -> Result<(), DataError> {
        let (Some(writer), Some(&channel_id)) = (self.writer.as_mut(), self.channels.get(topic))
        else {
            return Err(DataError::InvalidInput(format!(
                "{}: no channel {topic}",
                self.partial.display()
            )));
        };
        self.sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        writer
            .write_to_known_channel(&header, data)
            .map_err(|e| DataError::writing(&self.partial, e))
    }

    /// Appends one control step.
    pub fn write_step(&mut self, record: &StepRecord<'_>) -> Result<(), DataError> {
        if record.images.len() != self.cameras.len() {
            return Err(DataError::InvalidInput(format!(
                "step {}: {} images for {} cameras",
                record.step,
                record.images.len(),
                self.cameras.len()
            )));
        }
        if !record.frames.is_empty() && self.calibrations.is_none() {
            return Err(DataError::InvalidInput(format!(
                "step {}: frame poses for a writer without calibrations and /tf",
                record.step
            )));
        }
        let expected = (self.width * self.height * 3) as usize;
        let log_ns = self
            .time_origin_ns
            .checked_add(record.time_ns)
            .filter(|t| t / 1_000_000_000 <= u64::from(u32::MAX))
            .ok_or_else(|| {
                DataError::InvalidInput(format!(
                    "step {}: time origin {} ns + step time {} ns is past 2106",
                    record.step, self.time_origin_ns, record.time_ns
                ))
            })?;
        let time = Timestamp::new(
            (log_ns / 1_000_000_000) as u32,
            (log_ns % 1_000_000_000) as u32,
        );
        for (camera, rgb) in self.cameras.clone().iter().zip(record.images) {
            if rgb.len() != expected {
                return Err(DataError::InvalidInput(format!(
                    "step {}, camera {camera}: {} bytes, expected {}x{}x3 = {expected}",
                    record.step,
                    rgb.len(),
                    self.height,
                    self.width
                )));
            }
            let data = match self.encoding {
                ImageEncoding::Raw => RawImage {
                    timestamp: Some(time),
                    frame_id: camera.clone(),
                    width: self.width,
                    height: self.height,
                    encoding: "rgb8".into(),
                    step: self.width * 3,
                    data: rgb.to_vec().into(),
                }
                .encode_to_vec(),
                ImageEncoding::Png => CompressedImage {
                    timestamp: Some(time),
                    frame_id: camera.clone(),
                    data: encode_png(rgb, self.width, self.height)
                        .map_err(|e| DataError::corrupt(&self.partial, e))?
                        .into(),
                    format: "png".into(),
                }
                .encode_to_vec(),
            };
            self.write(&Topics::camera(camera), log_ns, &data)?;
        }
        if let Some(robot) = &record.robot {
            let joint = |name: &str, position: f32, velocity: f32| JointState {
                name: name.into(),
                position: Some(position as f64),
                velocity: Some(velocity as f64),
                ..Default::default()
            };
            let mut joints: Vec<JointState> = (0..7)
                .map(|j| {
                    joint(
                        JOINT_NAMES[j],
                        robot.joint_positions[j],
                        robot.joint_velocities[j],
                    )
                })
                .collect();
            joints.push(joint(JOINT_NAMES[7], robot.finger_positions[0], 0.0));
            joints.push(joint(JOINT_NAMES[8], robot.finger_positions[1], 0.0));
            let states = JointStates {
                timestamp: Some(time),
                joints,
            };
            self.write(Topics::JOINT_STATES, log_ns, &states.encode_to_vec())?;
            for (topic, pose) in [
                (Topics::TCP_POSE, robot.tcp),
                (Topics::BOX_POSE, robot.box_pose),
                (Topics::GOAL_POSE, robot.goal_pose),
            ] {
                self.write(topic, log_ns, &pose_in_frame(time, pose).encode_to_vec())?;
            }
            self.write(Topics::TASK_STATE, log_ns, &robot.task.encode_to_vec())?;
        }
        if let Some(calibrations) = self.calibrations.clone() {
            for (camera, c) in self.cameras.clone().iter().zip(&calibrations) {
                let calibration = CameraCalibration {
                    timestamp: Some(time),
                    frame_id: camera.clone(),
                    width: self.width,
                    height: self.height,
                    distortion_model: "plumb_bob".into(),
                    d: vec![0.0; 5],
                    k: vec![c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
                    r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    p: vec![
                        c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
                    ],
                };
                self.write(
                    &Topics::calibration(camera),
                    log_ns,
                    &calibration.encode_to_vec(),
                )?;
            }
            let transforms = FrameTransforms {
                transforms: record
                    .frames
                    .iter()
                    .map(|f| FrameTransform {
                        timestamp: Some(time),
                        parent_frame_id: f.parent.clone(),
                        child_frame_id: f.frame.clone(),
                        translation: Some(vector(f.translation)),
                        rotation: Some(quaternion(f.rotation)),
                    })
                    .collect(),
            };
            self.write(Topics::TRANSFORMS, log_ns, &transforms.encode_to_vec())?;
        }
        self.steps += 1;
        Ok(())
    }

    /// Steps written so far.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Writes the metadata record (its `time_origin_ns` set to the writer's), the summary and
    /// the indexes, syncs, and renames the file to its final name.
    pub fn finish(mut self, metadata: &DemoMetadata) -> Result<PathBuf, DataError> {
        let Some(mut writer) = self.writer.take() else {
            return Err(DataError::InvalidInput("demo already finished".into()));
        };
        let partial = self.partial.clone();
        let mcap_error = |e: mcap::McapError| DataError::writing(&partial, e);
        let metadata = DemoMetadata {
            time_origin_ns: self.time_origin_ns,
            ..metadata.clone()
        };
        writer
            .write_metadata(&mcap::records::Metadata {
                name: DemoMetadata::RECORD.into(),
                metadata: metadata.to_map(),
            })
            .map_err(mcap_error)?;
        writer.finish().map_err(mcap_error)?;
        let file = writer
            .into_inner()
            .into_inner()
            .map_err(|e| DataError::io(&partial, e.into_error()))?;
        file.sync_all().map_err(|e| DataError::io(&partial, e))?;
        std::fs::rename(&partial, &self.path).map_err(|e| DataError::io(&self.path, e))?;
        Ok(self.path.clone())
    }
}

impl Drop for DemoWriter {
    fn drop(&mut self) {
        if self.writer.take().is_some() {
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}
