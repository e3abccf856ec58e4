//! Generating a demo data set: the scripted demonstrator, every camera rendered at every
//! control step, one MCAP file per successful demo. Resumable (completed demos are kept and
//! skipped, partial ones discarded) and shardable across machines.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use clfd_data::{
    Dataset, DemoMetadata, DemoWriter, FramePose, ImageEncoding, Manifest, RobotRecord, StepRecord,
    TaskState,
};

use crate::{record_demo, Renderer, SceneConfig, SimError, Stage, World};

/// Seeds tried for one demo before it is given up.
const MAX_ATTEMPTS: u64 = 10;

/// What to generate.
#[derive(Debug, Clone)]
pub struct GenerateOptions {
    pub out: PathBuf,
    pub demos: usize,
    /// Image side (square images).
    pub resolution: u32,
    /// Camera names; empty = all cameras of the scene.
    pub cameras: Vec<String>,
    pub seed: u64,
    pub jobs: usize,
    /// `(i, n)`: generate only demos whose index is `i` modulo `n`.
    pub shard: (usize, usize),
    pub encoding: ImageEncoding,
    /// Train / val / test proportions.
    pub splits: [usize; 3],
    /// The scene; its `robot.urdf` as [`crate::resolve_robot_urdf`] gave it (`None`:
    /// `CLFD_PANDA_URDF`, else the bundled Panda).
    pub scene: SceneConfig,
    pub progress: bool,
}

/// What a generation run did.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateReport {
    pub written: usize,
    /// Already complete from an earlier run.
    pub skipped: usize,
    /// Seeds whose demo failed (and were replaced by the next seed).
    pub failed_seeds: Vec<u64>,
    /// Demo indexes for which every attempt failed.
    pub given_up: Vec<usize>,
    pub frames: usize,
    pub seconds: f64,
}

fn data_error(e: clfd_data::DataError) -> SimError {
    SimError::Data(e)
}

/// The log time origin of a new data set: `SOURCE_DATE_EPOCH` (seconds, the reproducible-
/// builds convention) when set, else now.
fn time_origin_ns() -> Result<u64, SimError> {
    if let Some(text) = std::env::var_os("SOURCE_DATE_EPOCH") {
        let text = text.to_string_lossy();
        return text
            .trim()
            .parse::<u64>()
            .ok()
            .and_then(|s| s.checked_mul(1_000_000_000))
            .ok_or_else(|| {
                SimError::Config(format!(
                    "SOURCE_DATE_EPOCH={text}: expected whole seconds since 1970"
                ))
            });
    }
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .map_err(|e| SimError::Config(format!("the system clock is before 1970: {e}")))
}

/// A pose as a `/tf` entry under `world`.
fn frame(name: &str, pose: &crate::Pose) -> FramePose {
    let (t, r) = (pose.translation, pose.rotation);
    FramePose {
        parent: "world".into(),
        frame: name.into(),
        translation: [t.x, t.y, t.z],
        rotation: [r.x, r.y, r.z, r.w],
    }
}

/// Every frame of the step for `/tf`: the robot's links, the box, the goal and the recorded
/// cameras' optical frames, all in `world`.
fn step_frames(world: &World, renderer: &Renderer, cameras: &[String]) -> Vec<FramePose> {
    let mut out: Vec<FramePose> = world
        .robot_link_names()
        .iter()
        .enumerate()
        .map(|(i, name)| frame(name, &world.robot_link_pose(i)))
        .collect();
    out.push(frame("box", &world.box_pose()));
    out.push(frame("goal", &world.goal_pose()));
    for (name, pose) in renderer.camera_frames(world) {
        if cameras.iter().any(|c| c == name) {
            out.push(frame(name, &pose));
        }
    }
    out
}

/// The exclusive right to write one demo, held as an advisory lock on `demo_NNNNN.mcap.lock`
/// for as long as the value lives; the system drops it when the process dies, so a killed
/// writer never blocks a resume. Shards (and two runs by mistake) share a directory safely:
/// each demo is written by one writer, and only the holder removes that demo's leftovers.
struct DemoClaim {
    _lock: std::fs::File,
}

impl DemoClaim {
    /// The claim on demo `index`, or `None` while another live writer holds it.
    fn take(out: &std::path::Path, index: usize) -> Result<Option<Self>, SimError> {
        let demo = Dataset::demo_path(out, index);
        let path = demo.with_extension("mcap.lock");
        let io = |e: std::io::Error| {
            SimError::Data(clfd_data::DataError::Io {
                path: path.clone(),
                source: e,
            })
        };
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(io)?;
        match lock.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => return Ok(None),
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        // Leftovers of a killed writer of this demo: nobody else can be writing them now.
        let prefix = format!("{}.", clfd_data::demo_file_name(index));
        for entry in std::fs::read_dir(out).map_err(io)?.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with(&prefix) && name.ends_with(".partial") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
        Ok(Some(Self { _lock: lock }))
    }
}

/// Generates (or resumes) the data set described by `options`.
pub fn generate(options: &GenerateOptions) -> Result<GenerateReport, SimError> {
    let start = Instant::now();
    let (shard, shards) = options.shard;
    if shards == 0 || shard >= shards {
        return Err(SimError::Config(format!(
            "shard {shard}/{shards}: needs 0 <= i < n"
        )));
    }
    if options.demos == 0 {
        // Accepted before, it wrote a data set of nothing that later steps failed on.
        return Err(SimError::Config("demos must be at least 1".into()));
    }
    World::new(options.scene.clone())?; // a bad config or URDF fails here, before any thread
    let robot = crate::robot_info(crate::robot::urdf_source(&options.scene.robot).as_deref())?;
    let mut scene = options.scene.clone();
    scene.robot.urdf = robot.urdf.as_ref().map(PathBuf::from);
    let all: Vec<String> = options
        .scene
        .cameras
        .iter()
        .map(|c| c.name.clone())
        .collect();
    let cameras = if options.cameras.is_empty() {
        all.clone()
    } else {
        options.cameras.clone()
    };
    for camera in &cameras {
        if !all.contains(camera) {
            return Err(SimError::UnknownCamera {
                name: camera.clone(),
                known: all.join(", "),
            });
        }
    }
    let res = options.resolution;
    if res == 0 || res > crate::MAX_RESOLUTION {
        return Err(SimError::Resolution {
            width: res,
            height: res,
            max: crate::MAX_RESOLUTION,
        });
    }
    let control_hz = options.scene.physics.control_hz;
    let mut manifest = Manifest::new(
        cameras.clone(),
        res,
        res,
        options.encoding,
        control_hz,
        options.demos,
        options.splits,
        options.seed,
        "clfd-sim",
    );
    manifest.time_origin_ns = time_origin_ns()?;
    manifest.robot = Some(robot);
    manifest.scene =
        Some(serde_json::to_value(&scene).map_err(|e| SimError::Config(format!("scene: {e}")))?);
    let manifest = Dataset::create(&options.out, &manifest).map_err(data_error)?;
    let done = Dataset::completed(&options.out).map_err(data_error)?;
    let todo: Vec<usize> = (0..options.demos)
        .filter(|i| i % shards == shard && !done.contains(i))
        .collect();
    let skipped = (0..options.demos).filter(|i| i % shards == shard).count() - todo.len();

    let bar = indicatif::ProgressBar::new(todo.len() as u64);
    if options.progress {
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} demos  {per_sec}  eta {eta}  {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
    } else {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let next = AtomicUsize::new(0);
    let frames = AtomicUsize::new(0);
    let elsewhere = AtomicUsize::new(0);
    let failed = Mutex::new(Vec::new());
    let given_up = Mutex::new(Vec::new());
    let first_error: Mutex<Option<SimError>> = Mutex::new(None);
    let jobs = options.jobs.clamp(1, todo.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                let run = || -> Result<(), SimError> {
                    let mut world = World::new(options.scene.clone())?;
                    let mut renderer = Renderer::new(&world)?;
                    let names: Vec<&str> = cameras.iter().map(String::as_str).collect();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(&index) = todo.get(i) else {
                            return Ok(());
                        };
                        let Some(_claim) = DemoClaim::take(&options.out, index)? else {
                            elsewhere.fetch_add(1, Ordering::Relaxed);
                            bar.inc(1);
                            continue; // another live writer has it
                        };
                        if Dataset::demo_path(&options.out, index).exists() {
                            elsewhere.fetch_add(1, Ordering::Relaxed);
                            bar.inc(1);
                            continue; // finished by another writer since we listed
                        }
                        let mut success = false;
                        for attempt in 0..MAX_ATTEMPTS {
                            let seed = options.seed + index as u64 + attempt * options.demos as u64;
                            let path = Dataset::demo_path(&options.out, index);
                            let calibrations = cameras
                                .iter()
                                .map(|c| renderer.camera_intrinsics(c, res, res))
                                .collect::<Option<Vec<_>>>()
                                .ok_or_else(|| SimError::Config("camera list changed".into()))?;
                            let mut writer = DemoWriter::create(
                                &path,
                                &cameras,
                                res,
                                res,
                                options.encoding,
                                true,
                            )
                            .and_then(|w| w.with_calibrations(calibrations))
                            .map_err(data_error)?
                            .with_time_origin(manifest.time_origin_ns);
                            let summary =
                                record_demo(&mut world, seed, |world, state, action, phase| {
                                    let images = renderer.render(world, &names, res, res)?;
                                    let refs: Vec<&[u8]> =
                                        images.iter().map(|i| i.rgb.as_slice()).collect();
                                    let task = TaskState {
                                        step: state.step as u32,
                                        stage: if state.stage == Stage::Place {
                                            "place"
                                        } else {
                                            "pick"
                                        }
                                        .into(),
                                        success: state.success,
                                        grasped: state.grasped,
                                        picked: state.picked,
                                        phase: phase.name().into(),
                                        gripper_command: state.gripper_command as f64,
                                        action: action.map_or(Vec::new(), |a| {
                                            a.joint_velocities
                                                .iter()
                                                .chain([&a.gripper])
                                                .map(|v| *v as f64)
                                                .collect()
                                        }),
                                    };
                                    let robot = RobotRecord {
                                        joint_positions: state.joint_positions,
                                        joint_velocities: state.joint_velocities,
                                        finger_positions: state.finger_positions,
                                        tcp: (state.tcp_position, state.tcp_rotation),
                                        box_pose: (state.box_position, state.box_rotation),
                                        goal_pose: (state.goal_position, state.goal_rotation),
                                        task,
                                    };
                                    writer
                                        .write_step(&StepRecord {
                                            step: state.step as u32,
                                            time_ns: (state.step as f64 * 1e9 / control_hz as f64)
                                                as u64,
                                            images: &refs,
                                            robot: Some(robot),
                                            frames: &step_frames(world, &renderer, &cameras),
                                        })
                                        .map_err(data_error)
                                })?;
                            if !summary.success {
                                if let Ok(mut f) = failed.lock() {
                                    f.push(seed);
                                }
                                continue; // dropping the writer deletes the partial file
                            }
                            let steps = writer.steps();
                            writer
                                .finish(&DemoMetadata {
                                    format_version: clfd_data::FORMAT_VERSION,
                                    index,
                                    seed,
                                    split: manifest.split_of(index).name().into(),
                                    success: true,
                                    cameras: cameras.clone(),
                                    width: res,
                                    height: res,
                                    image_encoding: options.encoding,
                                    steps,
                                    stage_boundary: summary.stage_boundary,
                                    control_hz,
                                    has_robot_state: true,
                                    software: format!("clfd-sim {}", env!("CARGO_PKG_VERSION")),
                                    time_origin_ns: manifest.time_origin_ns,
                                })
                                .map_err(data_error)?;
                            let total = frames.fetch_add(steps * cameras.len(), Ordering::Relaxed)
                                + steps * cameras.len();
                            bar.set_message(format!(
                                "{:.0} frames/s",
                                total as f64 / start.elapsed().as_secs_f64()
                            ));
                            success = true;
                            break;
                        }
                        if !success {
                            if let Ok(mut g) = given_up.lock() {
                                g.push(index);
                            }
                        }
                        bar.inc(1);
                    }
                };
                if let Err(e) = run() {
                    if let Ok(mut slot) = first_error.lock() {
                        slot.get_or_insert(e);
                    }
                    next.store(usize::MAX / 2, Ordering::Relaxed);
                }
            });
        }
    });
    bar.finish_and_clear();
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let mut failed_seeds = failed.into_inner().unwrap_or_default();
    failed_seeds.sort_unstable();
    let mut given_up = given_up.into_inner().unwrap_or_default();
    given_up.sort_unstable();
    let elsewhere = elsewhere.into_inner();
    let report = GenerateReport {
        written: todo.len() - given_up.len() - elsewhere,
        skipped: skipped + elsewhere,
        failed_seeds,
        given_up,
        frames: frames.into_inner(),
        seconds: start.elapsed().as_secs_f64(),
    };
    // One report per shard, beside the manifest: shards never write the same file.
    let report_path = options
        .out
        .join(format!("generation-shard-{shard}-of-{shards}.json"));
    let text = format!(
        "{{\n  \"written\": {},\n  \"skipped\": {},\n  \"failed_seeds\": {:?},\n  \"given_up\": {:?},\n  \"frames\": {},\n  \"seconds\": {:.1}\n}}\n",
        report.written, report.skipped, report.failed_seeds, report.given_up, report.frames, report.seconds
    );
    std::fs::write(&report_path, text)
        .map_err(|e| SimError::Render(format!("writing {}: {e}", report_path.display())))?;
    Ok(report)
}
