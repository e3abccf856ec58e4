//! Reading one demo file: metadata, any image by (step, camera), the state arrays.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use foxglove::messages::{CompressedImage, JointStates, PoseInFrame};
use mcap::records::{op, Record};
use prost::Message as _;
use serde::{Deserialize, Serialize};

use crate::messages::{ImageEncoding, TaskState, Topics};
use crate::DataError;

/// Decompressed chunks kept per open file.
const CHUNK_CACHE: usize = 16;
/// Largest chunk accepted (writers flush at 64 KiB plus one message).
const MAX_CHUNK_BYTES: u64 = 1 << 30;

/// Bytes of a message record's header before its payload.
const MESSAGE_HEADER_BYTES: usize = 2 + 4 + 8 + 8;

fn varint(buf: &[u8]) -> Option<(u64, usize)> {
    let mut value = 0u64;
    for (i, &b) in buf.iter().enumerate().take(10) {
        value |= u64::from(b & 0x7f) << (7 * i);
        if b & 0x80 == 0 {
            return Some((value, i + 1));
        }
    }
    None
}

/// Width, height and pixel bytes of a serialized `foxglove.RawImage`, read in place: the hot
/// path of training reads, where decoding with prost would copy every image twice.
fn raw_image_fields(buf: &[u8]) -> Option<(u32, u32, &[u8])> {
    const WIDTH: u64 = 2;
    const HEIGHT: u64 = 3;
    const DATA: u64 = 6;
    let (mut i, mut width, mut height, mut data) = (0usize, 0u32, 0u32, None);
    while i < buf.len() {
        let (key, n) = varint(&buf[i..])?;
        i += n;
        match key & 7 {
            0 => i += varint(&buf[i..])?.1,
            1 => i = i.checked_add(8)?,
            2 => {
                let (len, n) = varint(&buf[i..])?;
                let start = i + n;
                let end = start.checked_add(usize::try_from(len).ok()?)?;
                let bytes = buf.get(start..end)?;
                if key >> 3 == DATA {
                    data = Some(bytes);
                }
                i = end;
            }
            5 => {
                let v = u32::from_le_bytes(buf.get(i..i + 4)?.try_into().ok()?);
                match key >> 3 {
                    WIDTH => width = v,
                    HEIGHT => height = v,
                    _ => {}
                }
                i += 4;
            }
            _ => return None,
        }
    }
    Some((width, height, data?))
}

/// What a demo file says about itself (the `clfd.demo` metadata record).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoMetadata {
    pub format_version: u32,
    /// Index of the demo in its data set.
    pub index: usize,
    pub seed: u64,
    pub split: String,
    pub success: bool,
    pub cameras: Vec<String>,
    pub width: u32,
    pub height: u32,
    pub image_encoding: ImageEncoding,
    pub steps: usize,
    /// First step of the place stage, when the demo has stage labels.
    pub stage_boundary: Option<usize>,
    pub control_hz: f32,
    /// `true` when the demo has robot state (joint states, poses, task state); real videos
    /// have images only.
    pub has_robot_state: bool,
    /// The software that wrote it.
    pub software: String,
    /// Log time of simulated time 0, nanoseconds since the Unix epoch: a message's simulated
    /// time is its log time minus this (0 in files written before it existed, whose log times
    /// are simulated time).
    #[serde(default)]
    pub time_origin_ns: u64,
}

impl DemoMetadata {
    pub const RECORD: &'static str = "clfd.demo";

    /// The metadata of a successful demo `index`, `steps` long, of a data set with `manifest`
    /// (its split, cameras, image size, encoding, rate and time origin), without robot state,
    /// seed or stage labels: set what differs with `DemoMetadata { seed, ..new(...) }`.
    pub fn new(manifest: &crate::Manifest, index: usize, steps: usize) -> Self {
        Self {
            format_version: crate::FORMAT_VERSION,
            index,
            seed: 0,
            split: manifest.split_of(index).name().into(),
            success: true,
            cameras: manifest.cameras.clone(),
            width: manifest.width,
            height: manifest.height,
            image_encoding: manifest.image_encoding,
            steps,
            stage_boundary: None,
            control_hz: manifest.control_hz,
            has_robot_state: false,
            software: format!("clfd {}", env!("CARGO_PKG_VERSION")),
            time_origin_ns: manifest.time_origin_ns,
        }
    }

    pub(crate) fn to_map(&self) -> BTreeMap<String, String> {
        let value = serde_json::to_value(self).unwrap_or_default();
        let mut map = BTreeMap::new();
        if let serde_json::Value::Object(fields) = value {
            for (k, v) in fields {
                let text = match v {
                    serde_json::Value::String(s) => s,
                    other => other.to_string(),
                };
                map.insert(k, text);
            }
        }
        map
    }

    fn from_map(map: &BTreeMap<String, String>) -> Result<Self, String> {
        let mut object = serde_json::Map::new();
        for (k, v) in map {
            let parsed =
                serde_json::from_str(v).unwrap_or_else(|_| serde_json::Value::String(v.clone()));
            // Strings that look like numbers stay strings where the struct wants a string.
            let value = if k == "split" || k == "software" {
                serde_json::Value::String(v.clone())
            } else {
                parsed
            };
            object.insert(k.clone(), value);
        }
        serde_json::from_value(serde_json::Value::Object(object)).map_err(|e| e.to_string())
    }
}

/// The state arrays of a demo, one entry per step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DemoStates {
    pub joint_positions: Vec<[f32; 7]>,
    pub joint_velocities: Vec<[f32; 7]>,
    pub finger_positions: Vec<[f32; 2]>,
    pub tcp_position: Vec<[f32; 3]>,
    pub box_position: Vec<[f32; 3]>,
    pub box_rotation: Vec<[f32; 4]>,
    pub goal_position: Vec<[f32; 3]>,
    /// 0 = pick, 1 = place.
    pub stage: Vec<u8>,
    pub success: Vec<bool>,
    pub grasped: Vec<bool>,
    /// Held and lifted clear of the table (the pick stage's success).
    pub picked: Vec<bool>,
    /// The demonstrator's phase, a position in [`crate::PHASES`]; -1 where the file has none
    /// (written before phases were recorded).
    pub phase: Vec<i8>,
    pub gripper_command: Vec<f32>,
    /// The action that led to each step (zeros at step 0).
    pub action: Vec<[f32; 8]>,
}

/// Where one message lives: the chunk and the offset inside the decompressed chunk.
#[derive(Debug, Clone, Copy)]
struct Location {
    chunk: usize,
    offset: usize,
}

/// An open demo file: memory-mapped, its indexes read, chunks decompressed on demand.
pub struct DemoFile {
    path: PathBuf,
    /// Kept open to notice a file truncated under the map (reading there would be SIGBUS).
    file: File,
    mmap: memmap2::Mmap,
    summary: mcap::Summary,
    metadata: DemoMetadata,
    /// Per topic, the location of each step's message.
    locations: HashMap<String, Vec<Location>>,
    cache: Mutex<ChunkCache>,
}

/// Decompressed chunks by chunk number, and their insertion order for eviction.
type ChunkCache = (HashMap<usize, Arc<Vec<u8>>>, VecDeque<usize>);

impl DemoFile {
    /// Opens a demo and reads its summary, metadata and message indexes.
    pub fn open(path: &Path) -> Result<Self, DataError> {
        // A FIFO or device named like a demo would block or stream forever: regular files only.
        let kind = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?;
        if !kind.is_file() {
            return Err(DataError::corrupt(path, "not a regular file"));
        }
        let file = File::open(path).map_err(|e| DataError::io(path, e))?;
        // SAFETY: the file is opened read-only and demo files are never modified after they
        // are renamed into place (writers write `*.partial` files).
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| DataError::io(path, e))?;
        if mmap.len() < 8 || &mmap[..8] != mcap::MAGIC {
            return Err(DataError::corrupt(
                path,
                "not an MCAP file (bad magic at the start)",
            ));
        }
        if &mmap[mmap.len() - 8..] != mcap::MAGIC {
            return Err(DataError::corrupt(
                path,
                "truncated (no MCAP footer at the end)",
            ));
        }
        let summary = mcap::Summary::read(&mmap)
            .map_err(|e| DataError::corrupt(path, format!("summary: {e}")))?
            .ok_or_else(|| DataError::corrupt(path, "no summary section"))?;
        let index = summary
            .metadata_indexes
            .iter()
            .find(|m| m.name == DemoMetadata::RECORD)
            .ok_or_else(|| DataError::corrupt(path, "no clfd.demo metadata record"))?;
        // The mcap crate trusts these offsets (an overflow panics inside it): check them first.
        let fits = |offset: u64, length: u64| {
            offset
                .checked_add(length)
                .is_some_and(|end| end <= mmap.len() as u64)
        };
        if !fits(index.offset, index.length) {
            return Err(DataError::corrupt(
                path,
                "metadata index points outside the file",
            ));
        }
        let record = mcap::read::metadata(&mmap, index)
            .map_err(|e| DataError::corrupt(path, format!("metadata: {e}")))?;
        let metadata = DemoMetadata::from_map(&record.metadata)
            .map_err(|e| DataError::corrupt(path, format!("metadata: {e}")))?;
        crate::check_image_size(metadata.width, metadata.height)
            .map_err(|reason| DataError::corrupt(path, format!("metadata: {reason}")))?;
        if metadata.format_version != crate::FORMAT_VERSION {
            return Err(DataError::corrupt(
                path,
                format!(
                    "format version {} (this reader reads {})",
                    metadata.format_version,
                    crate::FORMAT_VERSION
                ),
            ));
        }
        let mut entries: HashMap<String, Vec<(u64, Location)>> = HashMap::new();
        for (chunk, chunk_index) in summary.chunk_indexes.iter().enumerate() {
            let inside = fits(chunk_index.chunk_start_offset, chunk_index.chunk_length)
                && chunk_index
                    .message_index_offsets
                    .values()
                    .all(|&o| fits(o, 15));
            if !inside {
                return Err(DataError::corrupt(
                    path,
                    format!("chunk index {chunk} points outside the file"),
                ));
            }
            let indexes = summary
                .read_message_indexes(&mmap, chunk_index)
                .map_err(|e| {
                    DataError::corrupt(path, format!("message index of chunk {chunk}: {e}"))
                })?;
            for (channel, list) in indexes {
                let topic = entries.entry(channel.topic.clone()).or_default();
                topic.extend(list.iter().map(|e| {
                    (
                        e.log_time,
                        Location {
                            chunk,
                            offset: e.offset as usize,
                        },
                    )
                }));
            }
        }
        let mut locations = HashMap::new();
        for (topic, mut list) in entries {
            list.sort_by_key(|(t, _)| *t);
            if list.len() != metadata.steps {
                return Err(DataError::corrupt(
                    path,
                    format!(
                        "{topic} has {} messages, the metadata says {} steps",
                        list.len(),
                        metadata.steps
                    ),
                ));
            }
            locations.insert(topic, list.into_iter().map(|(_, l)| l).collect());
        }
        for camera in &metadata.cameras {
            if !locations.contains_key(&Topics::camera(camera)) {
                return Err(DataError::corrupt(
                    path,
                    format!("no messages for camera {camera}"),
                ));
            }
        }
        Ok(Self {
            path: path.into(),
            file,
            mmap,
            summary,
            metadata,
            locations,
            cache: Mutex::new((HashMap::new(), VecDeque::new())),
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What the file says about itself.
    pub fn metadata(&self) -> &DemoMetadata {
        &self.metadata
    }

    /// Number of control steps.
    pub fn steps(&self) -> usize {
        self.metadata.steps
    }

    fn chunk(&self, chunk: usize) -> Result<Arc<Vec<u8>>, DataError> {
        if let Ok(cache) = self.cache.lock() {
            if let Some(data) = cache.0.get(&chunk) {
                return Ok(data.clone());
            }
        }
        let now = self.file.metadata().map_or(0, |m| m.len());
        if now < self.mmap.len() as u64 {
            return Err(DataError::corrupt(
                &self.path,
                format!(
                    "truncated to {now} bytes while open (it had {}); reopen the data set",
                    self.mmap.len()
                ),
            ));
        }
        let index = &self.summary.chunk_indexes[chunk];
        // Offsets come from the file: overflow means damage, not a bug.
        let start = index.chunk_start_offset as usize;
        let end = index
            .chunk_start_offset
            .checked_add(index.chunk_length)
            .map_or(usize::MAX, |e| e as usize);
        if end > self.mmap.len() || start.saturating_add(9) > end {
            return Err(DataError::corrupt(
                &self.path,
                format!("chunk {chunk} lies outside the file"),
            ));
        }
        let record = mcap::parse_record(op::CHUNK, &self.mmap[start + 9..end])
            .map_err(|e| DataError::corrupt(&self.path, format!("chunk {chunk}: {e}")))?;
        let Record::Chunk { header, data } = record else {
            return Err(DataError::corrupt(
                &self.path,
                format!("chunk {chunk}: not a chunk record"),
            ));
        };
        // A size read from a damaged file must not become a huge allocation.
        if header.uncompressed_size > MAX_CHUNK_BYTES {
            return Err(DataError::corrupt(
                &self.path,
                format!(
                    "chunk {chunk} claims {} bytes uncompressed",
                    header.uncompressed_size
                ),
            ));
        }
        let decompressed = match header.compression.as_str() {
            "zstd" => zstd::bulk::decompress(&data, header.uncompressed_size as usize)
                .map_err(|e| DataError::corrupt(&self.path, format!("chunk {chunk}: zstd: {e}")))?,
            "" => data.to_vec(),
            other => {
                return Err(DataError::corrupt(
                    &self.path,
                    format!("chunk {chunk}: compression {other:?}"),
                ))
            }
        };
        if header.uncompressed_crc != 0 && crc32fast::hash(&decompressed) != header.uncompressed_crc
        {
            return Err(DataError::corrupt(
                &self.path,
                format!("chunk {chunk}: CRC mismatch"),
            ));
        }
        let data = Arc::new(decompressed);
        if let Ok(mut cache) = self.cache.lock() {
            let (map, order) = &mut *cache;
            if map.insert(chunk, data.clone()).is_none() {
                order.push_back(chunk);
            }
            while order.len() > CHUNK_CACHE {
                if let Some(old) = order.pop_front() {
                    map.remove(&old);
                }
            }
        }
        Ok(data)
    }

    /// The raw payload of the message of `topic` at `step`, copied out.
    fn message(&self, topic: &str, step: usize) -> Result<Vec<u8>, DataError> {
        let (chunk, range) = self.message_in_chunk(topic, step)?;
        Ok(chunk[range].to_vec())
    }

    /// The decompressed chunk holding the message of `topic` at `step`, and where its payload
    /// lies in it (read in place: no copy).
    fn message_in_chunk(
        &self,
        topic: &str,
        step: usize,
    ) -> Result<(Arc<Vec<u8>>, Range<usize>), DataError> {
        let list = self
            .locations
            .get(topic)
            .ok_or_else(|| match Topics::camera_of(topic) {
                Some(camera) => DataError::MissingCamera {
                    path: self.path.clone(),
                    camera: camera.into(),
                    known: self.metadata.cameras.join(", "),
                },
                None => DataError::corrupt(
                    &self.path,
                    format!("no topic {topic} (an image-only demo?)"),
                ),
            })?;
        let location = *list.get(step).ok_or_else(|| DataError::MissingStep {
            path: self.path.clone(),
            step,
            steps: self.metadata.steps,
        })?;
        let chunk = self.chunk(location.chunk)?;
        let at = location.offset;
        let bad = || {
            DataError::corrupt(
                &self.path,
                format!("{topic} step {step}: bad message offset"),
            )
        };
        if at.saturating_add(9) > chunk.len() || chunk[at] != op::MESSAGE {
            return Err(bad());
        }
        let len = u64::from_le_bytes(chunk[at + 1..at + 9].try_into().map_err(|_| bad())?) as usize;
        // A message record body is channel id (2), sequence (4), log and publish time (8 + 8),
        // then the payload.
        let end = (at + 9).checked_add(len).ok_or_else(bad)?;
        if len < MESSAGE_HEADER_BYTES || end > chunk.len() {
            return Err(bad());
        }
        Ok((chunk, at + 9 + MESSAGE_HEADER_BYTES..end))
    }

    /// Decodes the image of `camera` at `step` into `out` (`height x width x 3` bytes).
    pub fn read_image_into(
        &self,
        step: usize,
        camera: &str,
        out: &mut [u8],
    ) -> Result<(), DataError> {
        let (w, h) = (self.metadata.width as usize, self.metadata.height as usize);
        if out.len() != w * h * 3 {
            return Err(DataError::InvalidInput(format!(
                "output buffer of {} bytes for a {h}x{w}x3 image",
                out.len()
            )));
        }
        let (chunk, range) = self.message_in_chunk(&Topics::camera(camera), step)?;
        let payload = &chunk[range];
        let corrupt =
            |e: String| DataError::corrupt(&self.path, format!("{camera} step {step}: {e}"));
        match self.metadata.image_encoding {
            ImageEncoding::Raw => {
                let (width, height, data) = raw_image_fields(payload)
                    .ok_or_else(|| corrupt("not a foxglove.RawImage".into()))?;
                if width as usize != w || height as usize != h || data.len() != w * h * 3 {
                    return Err(corrupt(format!(
                        "image is {width}x{height}, expected {w}x{h}"
                    )));
                }
                out.copy_from_slice(data);
            }
            ImageEncoding::Png => {
                let image = CompressedImage::decode(payload).map_err(|e| corrupt(e.to_string()))?;
                let decoder = png::Decoder::new(std::io::Cursor::new(image.data.as_ref()));
                let mut reader = decoder.read_info().map_err(|e| corrupt(e.to_string()))?;
                let info = reader.info();
                if (info.width as usize, info.height as usize) != (w, h)
                    || info.color_type != png::ColorType::Rgb
                {
                    return Err(corrupt("PNG is not the demo's size or not RGB".into()));
                }
                reader.next_frame(out).map_err(|e| corrupt(e.to_string()))?;
            }
        }
        Ok(())
    }

    /// The image of `camera` at `step` as `height x width x 3` bytes.
    pub fn read_image(&self, step: usize, camera: &str) -> Result<Vec<u8>, DataError> {
        let mut out = vec![0u8; (self.metadata.width * self.metadata.height * 3) as usize];
        self.read_image_into(step, camera, &mut out)?;
        Ok(out)
    }

    /// Every step's robot and task state. Errors on image-only demos.
    pub fn states(&self) -> Result<DemoStates, DataError> {
        if !self.metadata.has_robot_state {
            return Err(DataError::InvalidInput(format!(
                "{}: this demo has images only (no robot state)",
                self.path.display()
            )));
        }
        let corrupt = |what: &str, step: usize, e: String| {
            DataError::corrupt(&self.path, format!("{what} step {step}: {e}"))
        };
        let mut s = DemoStates::default();
        let position = |p: &PoseInFrame| {
            let v = p.pose.as_ref().and_then(|p| p.position.as_ref());
            v.map_or([0.0; 3], |v| [v.x as f32, v.y as f32, v.z as f32])
        };
        for step in 0..self.steps() {
            let joints = JointStates::decode(self.message(Topics::JOINT_STATES, step)?.as_slice())
                .map_err(|e| corrupt("joint states", step, e.to_string()))?;
            if joints.joints.len() != 9 {
                return Err(corrupt(
                    "joint states",
                    step,
                    format!("{} joints, expected 9", joints.joints.len()),
                ));
            }
            let value = |j: usize, f: fn(&foxglove::messages::JointState) -> Option<f64>| {
                f(&joints.joints[j]).unwrap_or(0.0) as f32
            };
            s.joint_positions
                .push(std::array::from_fn(|j| value(j, |x| x.position)));
            s.joint_velocities
                .push(std::array::from_fn(|j| value(j, |x| x.velocity)));
            s.finger_positions
                .push([value(7, |x| x.position), value(8, |x| x.position)]);
            let pose = |topic: &str| -> Result<PoseInFrame, DataError> {
                PoseInFrame::decode(self.message(topic, step)?.as_slice())
                    .map_err(|e| corrupt(topic, step, e.to_string()))
            };
            s.tcp_position.push(position(&pose(Topics::TCP_POSE)?));
            let cube = pose(Topics::BOX_POSE)?;
            s.box_position.push(position(&cube));
            let q = cube.pose.as_ref().and_then(|p| p.orientation.as_ref());
            s.box_rotation.push(q.map_or([0.0, 0.0, 0.0, 1.0], |q| {
                [q.x as f32, q.y as f32, q.z as f32, q.w as f32]
            }));
            s.goal_position.push(position(&pose(Topics::GOAL_POSE)?));
            let task = TaskState::decode(self.message(Topics::TASK_STATE, step)?.as_slice())
                .map_err(|e| corrupt("task state", step, e.to_string()))?;
            s.stage.push(u8::from(task.stage == "place"));
            s.success.push(task.success);
            s.grasped.push(task.grasped);
            s.picked.push(task.picked);
            s.phase.push(if task.phase.is_empty() {
                -1
            } else {
                let known = crate::PHASES.iter().position(|p| *p == task.phase);
                known.ok_or_else(|| {
                    corrupt(
                        "task state",
                        step,
                        format!(
                            "unknown phase {:?} (known: {:?})",
                            task.phase,
                            crate::PHASES
                        ),
                    )
                })? as i8
            });
            s.gripper_command.push(task.gripper_command as f32);
            let mut action = [0.0f32; 8];
            for (a, v) in action.iter_mut().zip(&task.action) {
                *a = *v as f32;
            }
            s.action.push(action);
        }
        Ok(s)
    }

    /// Reads and decodes every message of the file, checking every chunk's CRC: the check
    /// behind `clfd-gen-demos --check`.
    pub fn verify(&self) -> Result<(), DataError> {
        self.check_crcs()?;
        for chunk in 0..self.summary.chunk_indexes.len() {
            self.chunk(chunk)?;
        }
        for camera in &self.metadata.cameras {
            for step in 0..self.steps() {
                self.read_image(step, camera)?;
            }
        }
        if self.metadata.has_robot_state {
            self.states()?;
        }
        Ok(())
    }
}

impl DemoFile {
    /// The file's own CRCs: the data section's (in its DataEnd record: chunks and the message
    /// indexes between them, which the reader trusts for random access) and the summary's (in
    /// the footer). A flipped bit in a message index made steps read other steps' images
    /// while every chunk still decoded, so decoding alone is not a check.
    fn check_crcs(&self) -> Result<(), DataError> {
        const FOOTER: usize = 1 + 8 + 8 + 8 + 4; // opcode, length, two offsets, summary CRC
        const DATA_END: usize = 1 + 8 + 4; // opcode, length, data section CRC
        let bytes = &self.mmap[..];
        let corrupt = |what: &str| DataError::corrupt(&self.path, what.to_owned());
        let footer = bytes
            .len()
            .checked_sub(8 + FOOTER)
            .filter(|&f| bytes[f] == op::FOOTER)
            .ok_or_else(|| corrupt("no footer record"))?;
        let field = |at: usize, n: usize| -> u64 {
            let mut v = [0u8; 8];
            v[..n].copy_from_slice(&bytes[at..at + n]);
            u64::from_le_bytes(v)
        };
        let summary_start = field(footer + 9, 8) as usize;
        let summary_crc = field(footer + 25, 4) as u32;
        if summary_start == 0 || summary_start > footer || summary_start < 8 + DATA_END {
            return Err(corrupt("footer points outside the file"));
        }
        if summary_crc != 0 && crc32fast::hash(&bytes[summary_start..footer + 25]) != summary_crc {
            return Err(corrupt("summary section CRC mismatch"));
        }
        let data_end = summary_start - DATA_END;
        if bytes[data_end] != op::DATA_END {
            return Err(corrupt("no data-end record before the summary"));
        }
        let data_crc = field(data_end + 9, 4) as u32;
        if data_crc != 0 && crc32fast::hash(&bytes[..data_end]) != data_crc {
            return Err(corrupt(
                "data section CRC mismatch (a chunk or a message index is damaged)",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use foxglove::messages::RawImage;
    use prost::Message as _;

    use super::raw_image_fields;

    #[test]
    fn reading_raw_image_fields_in_place_agrees_with_prost() {
        let image = RawImage {
            timestamp: Some(foxglove::messages::Timestamp::new(3, 500)),
            frame_id: "front".into(),
            width: 4,
            height: 2,
            encoding: "rgb8".into(),
            step: 12,
            data: (0..24u8).collect::<Vec<_>>().into(),
        };
        let bytes = image.encode_to_vec();
        let (w, h, data) = raw_image_fields(&bytes).unwrap();
        assert_eq!((w, h, data), (4, 2, &image.data[..]));
        assert!(
            raw_image_fields(&bytes[..bytes.len() - 1]).is_none(),
            "a cut message must fail"
        );
    }
}
