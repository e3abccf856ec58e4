//! A data set: a directory with `manifest.json` and one MCAP file per completed demo.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::messages::ImageEncoding;
use crate::reader::DemoFile;
use crate::DataError;

/// Version of the on-disk format (manifest and demo files); checked on open.
pub const FORMAT_VERSION: u32 = 1;
const FORMAT: &str = "clfd-demos";
const MANIFEST: &str = "manifest.json";

/// Which part of the data set a demo belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "train" => Some(Split::Train),
            "val" => Some(Split::Val),
            "test" => Some(Split::Test),
            _ => None,
        }
    }
}

/// The most demos a data set may plan (a manifest's count is input, bounded before use).
pub const MAX_DEMOS: usize = 1_000_000;
/// The largest manifest read; a real one is a few KiB.
const MAX_MANIFEST_BYTES: u64 = 16 << 20;

/// Whether `name` (a camera's) is safe as a file and topic name: letters, digits, `_`, `.`
/// and `-`, at most 64, not starting with `.` or `-`.
pub fn is_safe_name(name: &str) -> bool {
    let mut chars = name.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphanumeric() || c == '_')
        && name.len() <= 64
        && chars.all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'))
}

/// What a data set is meant to hold; written once when it is created.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub cameras: Vec<String>,
    pub width: u32,
    pub height: u32,
    pub image_encoding: ImageEncoding,
    pub control_hz: f32,
    /// Demos planned, and how many of them go to train, val and test (in index order).
    pub demos: usize,
    pub splits: [usize; 3],
    /// Seed of demo 0; demo `i` starts from seed `seed + i`.
    pub seed: u64,
    /// Where the demos come from (`clfd-sim`, or the importer and its source).
    pub source: String,
    pub software: String,
    /// Log time of simulated time 0 of every demo, nanoseconds since the Unix epoch: set when
    /// the data set is created (a resume keeps it, so resumed demos are byte-identical to
    /// uninterrupted ones). 0 in data sets made before it existed.
    #[serde(default)]
    pub time_origin_ns: u64,
    /// The robot the demos were made with; `None` for imported videos and for data sets made
    /// before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot: Option<RobotInfo>,
    /// The scene config the demos were made with (the simulator's `SceneConfig`, as JSON).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<serde_json::Value>,
    /// Which revision of the simulator's demo generation made a simulated data set
    /// (`clfd_sim::GENERATOR_VERSION`); 0 for imported data sets and for simulated ones made
    /// before it was recorded, whose images show the goal pad at one place in every demo (#27).
    #[serde(default)]
    pub generator_version: u32,
}

/// Which robot a data set was made with: enough to load the same one again and to notice
/// another one.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RobotInfo {
    /// The URDF's `<robot name>`.
    pub name: String,
    /// The URDF file, absolute; `None` for the low-poly Panda bundled in the simulator.
    pub urdf: Option<String>,
    /// SHA-256 of the URDF text, hex (meshes are not hashed).
    pub urdf_sha256: String,
}

impl Manifest {
    /// A manifest for `demos` demos split in the proportions of `ratios` (train, val, test).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cameras: Vec<String>,
        width: u32,
        height: u32,
        image_encoding: ImageEncoding,
        control_hz: f32,
        demos: usize,
        ratios: [usize; 3],
        seed: u64,
        source: &str,
    ) -> Self {
        let total: usize = ratios.iter().sum::<usize>().max(1);
        let train = (demos * ratios[0] + total / 2) / total;
        let val = ((demos * (ratios[0] + ratios[1]) + total / 2) / total).saturating_sub(train);
        let mut splits = [train, val, demos - train - val];
        // Every split asked for gets a demo when there are enough: 4 demos at 100/25/25 gave
        // 3/0/1, and training refused "no demos in split 'val'" (#31).
        if demos >= ratios.iter().filter(|&&r| r > 0).count() {
            for k in 0..3 {
                if ratios[k] > 0 && splits[k] == 0 {
                    let largest = (0..3).max_by_key(|&j| splits[j]).unwrap_or(0);
                    splits[largest] -= 1;
                    splits[k] += 1;
                }
            }
        }
        Self {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            cameras,
            width,
            height,
            image_encoding,
            control_hz,
            demos,
            splits,
            seed,
            source: source.into(),
            software: format!("clfd {}", env!("CARGO_PKG_VERSION")),
            time_origin_ns: 0,
            robot: None,
            scene: None,
            generator_version: 0,
        }
    }

    /// The manifest of imported image-only demos, `splits` the demos of train, val and test
    /// (in index order), `fps` the recordings' frame rate.
    pub fn for_images(
        cameras: Vec<String>,
        width: u32,
        height: u32,
        image_encoding: ImageEncoding,
        fps: f32,
        splits: [usize; 3],
        source: &str,
    ) -> Result<Self, DataError> {
        if !(fps > 0.0 && fps.is_finite()) {
            return Err(DataError::InvalidInput(format!(
                "fps must be positive, got {fps}"
            )));
        }
        let demos = splits.iter().sum();
        let mut manifest = Self::new(
            cameras,
            width,
            height,
            image_encoding,
            fps,
            demos,
            splits,
            0,
            source,
        );
        // Logged from the import, not from 1970 (#31): Foxglove shows when it was made.
        manifest.time_origin_ns = time_origin_now()?;
        Ok(manifest)
    }

    /// Why a data set with this manifest could not be read, if it could not: an image size
    /// out of bounds, no camera, or a camera twice.
    pub fn check(&self) -> Result<(), String> {
        crate::check_image_size(self.width, self.height)?;
        let mut cameras = self.cameras.clone();
        cameras.sort();
        cameras.dedup();
        if self.cameras.is_empty() || cameras.len() != self.cameras.len() {
            return Err(format!(
                "cameras {:?}: need at least one, each once",
                self.cameras
            ));
        }
        // Camera names become file and topic names (an export writes videos/<camera>/...):
        // `x/../../ESCAPED` wrote outside the export's folder.
        if let Some(bad) = self.cameras.iter().find(|c| !is_safe_name(c)) {
            return Err(format!(
                "camera {:?} is not a safe name (letters, digits, '_', '.', '-'; at most 64 \
                 characters, not starting with '.' or '-')",
                bad.chars().take(80).collect::<String>()
            ));
        }
        if !(self.control_hz.is_finite() && self.control_hz > 0.0 && self.control_hz <= 10_000.0) {
            return Err(format!(
                "control_hz {}: must be in (0, 10000]",
                self.control_hz
            ));
        }
        // Counts come from files: 10^15 planned demos aborted the process on an allocation.
        if self.demos > MAX_DEMOS || self.splits.iter().sum::<usize>() != self.demos {
            return Err(format!(
                "{} demos split {:?}: at most {MAX_DEMOS}, and the splits must add up to them",
                self.demos, self.splits
            ));
        }
        Ok(())
    }

    /// The split of demo `index`.
    pub fn split_of(&self, index: usize) -> Split {
        if index < self.splits[0] {
            Split::Train
        } else if index < self.splits[0] + self.splits[1] {
            Split::Val
        } else {
            Split::Test
        }
    }
}

/// The log time origin of a new data set: `SOURCE_DATE_EPOCH` (seconds, the reproducible-
/// builds convention) when set, else now.
pub fn time_origin_now() -> Result<u64, DataError> {
    if let Some(text) = std::env::var_os("SOURCE_DATE_EPOCH") {
        let text = text.to_string_lossy();
        return text
            .trim()
            .parse::<u64>()
            .ok()
            .and_then(|s| s.checked_mul(1_000_000_000))
            .ok_or_else(|| {
                DataError::InvalidInput(format!(
                    "SOURCE_DATE_EPOCH={text}: expected whole seconds since 1970"
                ))
            });
    }
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .map_err(|e| DataError::InvalidInput(format!("the system clock is before 1970: {e}")))
}

/// One completed demo of a data set.
pub struct DemoInfo {
    pub index: usize,
    pub split: Split,
    pub file: DemoFile,
}

/// An open data set.
pub struct DemoStore {
    dir: PathBuf,
    manifest: Manifest,
    demos: Vec<DemoInfo>,
}

/// The file name of demo `index`.
pub fn demo_file_name(index: usize) -> String {
    format!("demo_{index:05}.mcap")
}

/// The index in a demo file's name; only names [`demo_file_name`] writes count (a stray
/// `demo_2.mcap` beside `demo_00002.mcap` was listed twice).
fn parse_index(name: &str) -> Option<usize> {
    let index = name
        .strip_prefix("demo_")?
        .strip_suffix(".mcap")?
        .parse()
        .ok()?;
    (demo_file_name(index) == name).then_some(index)
}

impl DemoStore {
    /// Writes `manifest.json` in `dir` (creating it), or checks that the one there matches:
    /// a resumed or sharded generation must not mix settings. Returns the manifest in force:
    /// the one already there keeps its `time_origin_ns` (and, in data sets made before they
    /// were recorded, its missing robot and scene are not compared).
    pub fn create(dir: &Path, manifest: &Manifest) -> Result<Manifest, DataError> {
        manifest.check().map_err(DataError::InvalidInput)?;
        // As it will read back: the scene's f32 values become other f64s in a JSON value than
        // the ones parsed from the file, and would never compare equal.
        let manifest: Manifest = serde_json::to_string(manifest)
            .and_then(|text| serde_json::from_str(&text))
            .map_err(|e| DataError::InvalidInput(e.to_string()))?;
        let manifest = &manifest;
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        let path = dir.join(MANIFEST);
        if !path.exists() {
            // Published with a hard link, which fails if the name exists: of two writers
            // starting on one directory (shards, a duplicate run) exactly one creates it and
            // the other compares against it, and no reader ever sees a half-written file.
            let text = serde_json::to_string_pretty(manifest)
                .map_err(|e| DataError::InvalidInput(e.to_string()))?;
            static WRITERS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
            let n = WRITERS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let tmp = dir.join(format!("{MANIFEST}.{}-{n}.partial", std::process::id()));
            let mut file = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&tmp)
                .map_err(|e| DataError::io(&tmp, e))?;
            std::io::Write::write_all(&mut file, text.as_bytes())
                .map_err(|e| DataError::io(&tmp, e))?;
            let published = std::fs::hard_link(&tmp, &path);
            let _ = std::fs::remove_file(&tmp);
            match published {
                Ok(()) => return Ok(manifest.clone()),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(DataError::io(&path, e)),
            }
        }
        let existing = Self::read_manifest(dir)?;
        let same = Manifest {
            software: existing.software.clone(),
            time_origin_ns: existing.time_origin_ns,
            robot: existing.robot.as_ref().and(manifest.robot.clone()),
            scene: existing
                .scene
                .as_ref()
                .and(comparable_scene(&manifest.scene)),
            ..manifest.clone()
        };
        let compared = Manifest {
            scene: comparable_scene(&existing.scene),
            ..existing.clone()
        };
        if compared != same {
            let (old, new) = (
                serde_json::to_value(&compared).unwrap_or_default(),
                serde_json::to_value(&same).unwrap_or_default(),
            );
            let changed: Vec<String> = [
                "cameras",
                "width",
                "height",
                "image_encoding",
                "control_hz",
                "demos",
                "splits",
                "seed",
                "source",
                "format_version",
                "robot",
                "scene",
                "generator_version",
            ]
            .iter()
            .filter(|k| old.get(**k) != new.get(**k))
            .map(|k| match *k {
                "scene" => "scene config differs".to_owned(),
                "generator_version" => format!(
                    "made by generator version {}, this build makes version {}: its demos \
                     would differ from the ones already there",
                    old[*k], new[*k]
                ),
                _ => format!("{k}: {} -> {}", old[*k], new[*k]),
            })
            .collect();
            return Err(DataError::Manifest {
                path,
                reason: format!(
                    "exists with other settings ({}); use another --out or the same settings",
                    changed.join(", ")
                ),
            });
        }
        Ok(existing)
    }

    /// The manifest of the data set in `dir`, checked: a missing one is an I/O error, an
    /// unreadable one or one of another format a [`DataError::Manifest`].
    pub fn read_manifest(dir: &Path) -> Result<Manifest, DataError> {
        let path = dir.join(MANIFEST);
        // Only a regular file of a sane size is read: a FIFO would block the open, and a
        // link to /dev/zero read until memory ran out.
        let meta = std::fs::metadata(&path).map_err(|e| DataError::io(&path, e))?;
        if !meta.is_file() || meta.len() > MAX_MANIFEST_BYTES {
            return Err(DataError::Manifest {
                path,
                reason: format!(
                    "not a regular file of at most {} MiB",
                    MAX_MANIFEST_BYTES >> 20
                ),
            });
        }
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
        let manifest: Manifest = serde_json::from_str(&text).map_err(|e| DataError::Manifest {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        manifest.check().map_err(|reason| DataError::Manifest {
            path: path.clone(),
            reason,
        })?;
        if manifest.format != FORMAT || manifest.format_version != FORMAT_VERSION {
            return Err(DataError::Manifest {
                path,
                reason: format!(
                    "format {} version {}; this build reads {FORMAT} version {FORMAT_VERSION}",
                    manifest.format, manifest.format_version
                ),
            });
        }
        Ok(manifest)
    }

    /// The indexes of the completed demos in `dir` (files renamed into place).
    pub fn completed(dir: &Path) -> Result<Vec<usize>, DataError> {
        let mut found = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
            let entry = entry.map_err(|e| DataError::io(dir, e))?;
            if let Some(index) = entry.file_name().to_str().and_then(parse_index) {
                found.push(index);
            }
        }
        found.sort_unstable();
        Ok(found)
    }

    /// The path demo `index` has (or will have).
    pub fn demo_path(dir: &Path, index: usize) -> PathBuf {
        dir.join(demo_file_name(index))
    }

    /// Opens the data set: the manifest, then every completed demo.
    pub fn open(dir: &Path) -> Result<Self, DataError> {
        let manifest = Self::read_manifest(dir)?;
        let indexes = Self::completed(dir)?;
        let demos = indexes
            .par_iter()
            .map(|&index| {
                let file = DemoFile::open(&Self::demo_path(dir, index))?;
                Self::check_against(&manifest, index, &file)?;
                let split =
                    Split::parse(&file.metadata().split).unwrap_or(manifest.split_of(index));
                Ok(DemoInfo { index, split, file })
            })
            .collect::<Result<Vec<_>, DataError>>()?;
        Ok(Self {
            dir: dir.into(),
            manifest,
            demos,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The completed demos, by increasing index.
    pub fn demos(&self) -> &[DemoInfo] {
        &self.demos
    }

    /// Demo at position `i` of [`DemoStore::demos`].
    pub fn demo(&self, i: usize) -> Result<&DemoInfo, DataError> {
        self.demos.get(i).ok_or(DataError::MissingDemo {
            demo: i,
            demos: self.demos.len(),
        })
    }

    /// Reads `(demo position, step, camera)` frames into `out` (`len x H x W x 3`), in parallel.
    pub fn read_batch(
        &self,
        frames: &[(usize, usize, &str)],
        out: &mut [u8],
    ) -> Result<(), DataError> {
        let frame = (self.manifest.width * self.manifest.height * 3) as usize;
        if out.len() != frame * frames.len() {
            return Err(DataError::InvalidInput(format!(
                "output holds {} bytes, {} frames need {}",
                out.len(),
                frames.len(),
                frame * frames.len()
            )));
        }
        out.par_chunks_mut(frame)
            .zip(frames.par_iter())
            .try_for_each(|(slot, &(demo, step, camera))| {
                self.demo(demo)?.file.read_image_into(step, camera, slot)
            })
    }

    /// Checks every file of `dir` (manifest, every demo, every message, every CRC) and returns
    /// each problem found, by file (each error's message names its file too); an empty list
    /// means the data set is sound.
    ///
    /// Besides each file's own soundness (CRCs, every message decoded) it checks that each
    /// demo's metadata matches the manifest (cameras, image size and encoding, its index), that
    /// every `.mcap` file has a demo's name, that no `.partial` file is left by a killed writer,
    /// and that the manifest's planned demos are all there.
    pub fn verify(dir: &Path) -> Vec<(PathBuf, DataError)> {
        let mut problems = Vec::new();
        let manifest = match Self::read_manifest(dir) {
            Ok(m) => Some(m),
            Err(e) => {
                problems.push((dir.join(MANIFEST), e));
                None
            }
        };
        let entries: Vec<PathBuf> = match std::fs::read_dir(dir) {
            Ok(entries) => entries.filter_map(|e| e.ok().map(|e| e.path())).collect(),
            Err(e) => return vec![(dir.into(), DataError::io(dir, e))],
        };
        let name = |p: &Path| {
            p.file_name()
                .map_or(String::new(), |n| n.to_string_lossy().into())
        };
        let problem = |p: &Path, reason: String| (p.to_path_buf(), DataError::corrupt(p, reason));
        let mut demo_paths = Vec::new();
        for path in entries {
            let file = name(&path);
            if file.ends_with(".partial") {
                problems.push(problem(
                    &path,
                    "left by an interrupted write (rerun the generation to resume, or delete \
                     it if no generation is running)"
                        .into(),
                ));
            } else if file.ends_with(".mcap") {
                match parse_index(&file) {
                    Some(index) => demo_paths.push((index, path)),
                    None => problems.push(problem(
                        &path,
                        "not a demo file name (demo_NNNNN.mcap): it is not read".into(),
                    )),
                }
            }
        }
        demo_paths.sort();
        let mut checked: Vec<(PathBuf, DataError)> = demo_paths
            .par_iter()
            .filter_map(|(index, path)| {
                let checked = DemoFile::open(path).and_then(|f| {
                    f.verify()?;
                    match &manifest {
                        Some(m) => Self::check_against(m, *index, &f),
                        None => Ok(()),
                    }
                });
                checked.err().map(|e| (path.clone(), e))
            })
            .collect();
        problems.append(&mut checked);
        if let Some(m) = &manifest {
            let present: std::collections::HashSet<usize> =
                demo_paths.iter().map(|(i, _)| *i).collect();
            let missing = (0..m.demos)
                .filter(|i| !present.contains(i))
                .collect::<Vec<_>>();
            if !missing.is_empty() {
                problems.push(problem(
                    &dir.join(MANIFEST),
                    format!(
                        "plans {} demos but {} are missing (first: {:?}); rerun the generation \
                         to complete it",
                        m.demos,
                        missing.len(),
                        &missing[..missing.len().min(5)]
                    ),
                ));
            }
        }
        problems
    }

    /// Whether demo file `f`, found as demo `index`, is what `manifest` describes.
    fn check_against(manifest: &Manifest, index: usize, f: &DemoFile) -> Result<(), DataError> {
        let m = f.metadata();
        let mut differences = Vec::new();
        if m.index != index {
            differences.push(format!("index {} (its name says {index})", m.index));
        }
        if m.cameras != manifest.cameras {
            differences.push(format!(
                "cameras {:?} (manifest: {:?})",
                m.cameras, manifest.cameras
            ));
        }
        if (m.width, m.height) != (manifest.width, manifest.height) {
            differences.push(format!(
                "{}x{} images (manifest: {}x{})",
                m.width, m.height, manifest.width, manifest.height
            ));
        }
        if m.image_encoding != manifest.image_encoding {
            differences.push(format!(
                "{:?} images (manifest: {:?})",
                m.image_encoding, manifest.image_encoding
            ));
        }
        if index >= manifest.demos {
            differences.push(format!(
                "index {index} beyond the {} planned",
                manifest.demos
            ));
        }
        if differences.is_empty() {
            Ok(())
        } else {
            Err(DataError::corrupt(
                f.path(),
                format!(
                    "does not belong to this data set: {}",
                    differences.join(", ")
                ),
            ))
        }
    }
}

/// A scene config as a resumed generation compares it: `random_cameras` with `count` 0 is no
/// random camera, whether the manifest records it (data sets made since random cameras came)
/// or not (data sets made before, which would otherwise never resume).
fn comparable_scene(scene: &Option<serde_json::Value>) -> Option<serde_json::Value> {
    let mut scene = scene.clone()?;
    if let Some(map) = scene.as_object_mut() {
        let count = map
            .get("random_cameras")
            .and_then(|r| r.get("count"))
            .and_then(|c| c.as_u64());
        if count == Some(0) {
            map.remove("random_cameras");
        }
    }
    Some(scene)
}
