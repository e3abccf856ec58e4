//! Generating a demo data set: the scripted demonstrator, every camera rendered at every
//! control step, one MCAP file per successful demo. Resumable (completed demos are kept and
//! skipped, partial ones discarded) and shardable across machines.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use clfd_data::{
    DemoMetadata, DemoStore, DemoWriter, FramePose, ImageEncoding, Manifest, RobotRecord,
    StepRecord, TaskState,
};

use crate::{record_demo, Action, Renderer, SceneConfig, SimError, Stage, State, World};

/// Seeds tried for one demo before it is given up.
const MAX_ATTEMPTS: u64 = 10;

/// The revision of demo generation, recorded in each simulated data set's manifest
/// (`generator_version`). Bumped when a change alters what generated demos show or record, so
/// that data sets made before it are recognised and refused by the tools that would learn or
/// measure on them. 1: the goal pad is drawn at each demo's goal (#27; before, at the first
/// seed's goal in every demo of a worker, and such data sets have no version: 0).
pub const GENERATOR_VERSION: u32 = 1;

/// What to generate. [`GenerateOptions::default`] holds the defaults of every front end
/// (`clfd-gen-demos`, `clfd gen-demos`, `clfd.data.generate`): set `out` and what differs,
/// `GenerateOptions { out, demos: 6, ..Default::default() }`.
#[derive(Debug, Clone)]
pub struct GenerateOptions {
    pub out: PathBuf,
    pub demos: usize,
    /// Image side (square images).
    pub resolution: u32,
    /// Camera names; empty = all cameras of the scene.
    pub cameras: Vec<String>,
    /// Seed of demo 0; demo `i` starts from `seed + i`.
    pub seed: u64,
    /// Worker threads, each with its own world and renderer; 0 = one per core.
    pub jobs: usize,
    /// `(i, n)`: generate only demos whose index is `i` modulo `n`.
    pub shard: (usize, usize),
    pub encoding: ImageEncoding,
    /// Train / val / test proportions.
    pub splits: [usize; 3],
    /// The scene; its `robot.urdf` as [`crate::resolve_robot_urdf`] gave it (`None`:
    /// `CLFD_PANDA_URDF`, else the bundled Panda).
    pub scene: SceneConfig,
    /// Draw a progress bar on stderr.
    pub progress: bool,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        Self {
            out: PathBuf::new(),
            demos: 150,
            resolution: 128,
            cameras: Vec::new(),
            seed: 0,
            jobs: 0,
            shard: (0, 1),
            encoding: ImageEncoding::Raw,
            splits: [100, 25, 25],
            scene: SceneConfig::default(),
            progress: true,
        }
    }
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
/// A claim on a demo that exists when it is dropped removes the lock file (still holding the
/// lock): a writer that opened the file before it went, or makes a new one after, finds the
/// demo published once it holds its lock, and leaves it.
struct DemoClaim {
    lock: std::fs::File,
    lock_path: PathBuf,
    demo: PathBuf,
}

impl Drop for DemoClaim {
    fn drop(&mut self) {
        if self.demo.exists() {
            let _ = std::fs::remove_file(&self.lock_path);
        }
        let _ = self.lock.unlock();
    }
}

impl DemoClaim {
    /// The claim on demo `index`, or `None` while another live writer holds it.
    fn take(out: &std::path::Path, index: usize) -> Result<Option<Self>, SimError> {
        let demo = DemoStore::demo_path(out, index);
        let path = demo.with_extension("mcap.lock");
        let io = |e: std::io::Error| clfd_data::DataError::Io {
            path: path.clone(),
            source: e,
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
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e).into()),
        }
        // Leftovers of a killed writer of this demo: nobody else can be writing them now.
        let prefix = format!("{}.", clfd_data::demo_file_name(index));
        for entry in std::fs::read_dir(out).map_err(io)?.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with(&prefix) && name.ends_with(".partial") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
        Ok(Some(Self {
            lock,
            lock_path: path,
            demo,
        }))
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
    let manifest = DemoStore::create(&options.out, &new_manifest(options)?)?;
    let done = DemoStore::completed(&options.out)?;
    let mine: Vec<usize> = (0..options.demos).filter(|i| i % shards == shard).collect();
    let todo: Vec<usize> = mine.iter().copied().filter(|i| !done.contains(i)).collect();
    let run = Run {
        options,
        bar: progress_bar(todo.len(), options.progress),
        skipped: mine.len() - todo.len(),
        todo,
        manifest,
        start,
        next: AtomicUsize::new(0),
        frames: AtomicUsize::new(0),
        elsewhere: AtomicUsize::new(0),
        failed_seeds: Mutex::new(Vec::new()),
        given_up: Mutex::new(Vec::new()),
    };
    let jobs = match options.jobs {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    };
    let first_error: Mutex<Option<SimError>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..jobs.clamp(1, run.todo.len().max(1)) {
            scope.spawn(|| {
                if let Err(e) = run.work() {
                    if let Ok(mut slot) = first_error.lock() {
                        slot.get_or_insert(e);
                    }
                    run.next.store(usize::MAX / 2, Ordering::Relaxed); // the others stop too
                }
            });
        }
    });
    run.bar.finish_and_clear();
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let report = run.report();
    write_report(options, &report)?;
    Ok(report)
}

/// The manifest `options` describe, with the robot and scene they are made with; checks the
/// cameras and resolution.
fn new_manifest(options: &GenerateOptions) -> Result<Manifest, SimError> {
    let robot = crate::robot_info(crate::robot::urdf_source(&options.scene.robot).as_deref())?;
    let mut scene = options.scene.clone();
    scene.robot.urdf = robot.urdf.as_ref().map(PathBuf::from);
    let all: Vec<String> = scene.all_cameras().into_iter().map(|c| c.name).collect();
    let cameras = if options.cameras.is_empty() {
        all.clone()
    } else {
        options.cameras.clone()
    };
    if let Some(unknown) = cameras.iter().find(|c| !all.contains(c)) {
        return Err(SimError::UnknownCamera {
            name: unknown.clone(),
            known: all.join(", "),
        });
    }
    let res = options.resolution;
    if res == 0 || res > crate::MAX_RESOLUTION {
        return Err(SimError::Resolution {
            width: res,
            height: res,
            max: crate::MAX_RESOLUTION,
        });
    }
    let mut manifest = Manifest::new(
        cameras,
        res,
        res,
        options.encoding,
        scene.physics.control_hz,
        options.demos,
        options.splits,
        options.seed,
        "clfd-sim",
    );
    manifest.time_origin_ns = clfd_data::time_origin_now()?;
    manifest.robot = Some(robot);
    manifest.generator_version = GENERATOR_VERSION;
    manifest.scene =
        Some(serde_json::to_value(&scene).map_err(|e| SimError::Config(format!("scene: {e}")))?);
    Ok(manifest)
}

fn progress_bar(demos: usize, show: bool) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(demos as u64);
    if show {
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} demos  {per_sec}  eta {eta}  {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
    } else {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar
}

/// One generation run, shared by its worker threads.
struct Run<'a> {
    options: &'a GenerateOptions,
    /// The manifest in force (an existing one keeps its time origin).
    manifest: Manifest,
    /// This shard's demos not yet complete when the run started.
    todo: Vec<usize>,
    /// This shard's demos already complete then.
    skipped: usize,
    start: Instant,
    bar: indicatif::ProgressBar,
    /// Position in `todo` of the next demo to take.
    next: AtomicUsize,
    frames: AtomicUsize,
    /// Demos of `todo` another writer had claimed or finished.
    elsewhere: AtomicUsize,
    failed_seeds: Mutex<Vec<u64>>,
    given_up: Mutex<Vec<usize>>,
}

impl Run<'_> {
    /// One worker: its own world and renderer, demos taken from `todo` until none is left.
    fn work(&self) -> Result<(), SimError> {
        let mut world = World::new(self.options.scene.clone())?;
        let mut renderer = Renderer::new(&world)?;
        while let Some(&index) = self.todo.get(self.next.fetch_add(1, Ordering::Relaxed)) {
            let out = &self.options.out;
            match DemoClaim::take(out, index)? {
                // Unless another writer finished it since we listed.
                Some(_claim) if !DemoStore::demo_path(out, index).exists() => {
                    if !self.demo(&mut world, &mut renderer, index)? {
                        lock(&self.given_up).push(index);
                    }
                }
                _ => {
                    self.elsewhere.fetch_add(1, Ordering::Relaxed);
                }
            }
            self.bar.inc(1);
        }
        Ok(())
    }

    /// Demo `index`: seeds tried in turn until one succeeds; false when every one failed.
    fn demo(
        &self,
        world: &mut World,
        renderer: &mut Renderer,
        index: usize,
    ) -> Result<bool, SimError> {
        for attempt in 0..MAX_ATTEMPTS {
            let seed = self.options.seed + index as u64 + attempt * self.options.demos as u64;
            if self.attempt(world, renderer, index, seed)? {
                return Ok(true);
            }
            lock(&self.failed_seeds).push(seed);
        }
        Ok(false)
    }

    /// Records demo `index` from `seed` into its file; false (and no file) when the
    /// demonstrator failed.
    fn attempt(
        &self,
        world: &mut World,
        renderer: &mut Renderer,
        index: usize,
        seed: u64,
    ) -> Result<bool, SimError> {
        let manifest = &self.manifest;
        let (cameras, res) = (&manifest.cameras, manifest.width);
        let names: Vec<&str> = cameras.iter().map(String::as_str).collect();
        // Opened at the first step: the calibrations (a random camera's field of view) are
        // those of the demo's seed, which the reset sets.
        let mut writer: Option<DemoWriter> = None;
        let summary = record_demo(world, seed, |world, state, action, phase| {
            let writer = match &mut writer {
                Some(writer) => writer,
                None => {
                    let calibrations = cameras
                        .iter()
                        .map(|c| renderer.camera_intrinsics(world, c, res, res))
                        .collect::<Option<Vec<_>>>()
                        .ok_or_else(|| SimError::Config("camera list changed".into()))?;
                    writer.insert(
                        DemoWriter::for_demo(&self.options.out, manifest, index, true)?
                            .with_calibrations(calibrations)?,
                    )
                }
            };
            let images = renderer.render(world, &names, res, res)?;
            let images: Vec<&[u8]> = images.iter().map(|i| i.rgb.as_slice()).collect();
            let mut robot = RobotRecord::from(state);
            robot.task.phase = phase.name().into();
            robot.task.action = action.map_or_else(Vec::new, action_values);
            writer.write_step(&StepRecord {
                step: state.step as u32,
                time_ns: (state.step as f64 * 1e9 / manifest.control_hz as f64) as u64,
                images: &images,
                robot: Some(robot),
                frames: &step_frames(world, renderer, cameras),
            })?;
            Ok(())
        })?;
        let writer = writer.expect("record_demo calls back at the reset");
        if !summary.success {
            return Ok(false); // dropping the writer deletes the partial file
        }
        let steps = writer.steps();
        writer.finish(&DemoMetadata {
            seed,
            stage_boundary: summary.stage_boundary,
            has_robot_state: true,
            software: format!("clfd-sim {}", env!("CARGO_PKG_VERSION")),
            ..DemoMetadata::new(manifest, index, steps)
        })?;
        let frames = steps * cameras.len();
        let total = self.frames.fetch_add(frames, Ordering::Relaxed) + frames;
        self.bar.set_message(format!(
            "{:.0} frames/s",
            total as f64 / self.start.elapsed().as_secs_f64()
        ));
        Ok(true)
    }

    fn report(self) -> GenerateReport {
        let mut failed_seeds = self.failed_seeds.into_inner().unwrap_or_default();
        failed_seeds.sort_unstable();
        let mut given_up = self.given_up.into_inner().unwrap_or_default();
        given_up.sort_unstable();
        let elsewhere = self.elsewhere.into_inner();
        GenerateReport {
            written: self.todo.len() - given_up.len() - elsewhere,
            skipped: self.skipped + elsewhere,
            failed_seeds,
            given_up,
            frames: self.frames.into_inner(),
            seconds: self.start.elapsed().as_secs_f64(),
        }
    }
}

/// The list behind `mutex`, also when another worker panicked holding it.
fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl From<&State> for RobotRecord {
    /// The robot, box and goal of `state` and its task state; the demonstrator's `phase` and
    /// `action`, which the state does not know, are left empty.
    fn from(state: &State) -> Self {
        RobotRecord {
            joint_positions: state.joint_positions,
            joint_velocities: state.joint_velocities,
            finger_positions: state.finger_positions,
            tcp: (state.tcp_position, state.tcp_rotation),
            box_pose: (state.box_position, state.box_rotation),
            goal_pose: (state.goal_position, state.goal_rotation),
            task: TaskState {
                step: state.step as u32,
                stage: match state.stage {
                    Stage::Pick => "pick",
                    Stage::Place => "place",
                }
                .into(),
                success: state.success,
                grasped: state.grasped,
                picked: state.picked,
                phase: String::new(),
                gripper_command: state.gripper_command as f64,
                action: Vec::new(),
            },
        }
    }
}

/// The 8 values of `action` as recorded: the joint velocities, then the gripper.
fn action_values(action: &Action) -> Vec<f64> {
    action
        .joint_velocities
        .iter()
        .chain([&action.gripper])
        .map(|v| *v as f64)
        .collect()
}

/// One report per shard, beside the manifest: shards never write the same file.
fn write_report(options: &GenerateOptions, report: &GenerateReport) -> Result<(), SimError> {
    let (shard, shards) = options.shard;
    let path = options
        .out
        .join(format!("generation-shard-{shard}-of-{shards}.json"));
    let text = format!(
        "{{\n  \"written\": {},\n  \"skipped\": {},\n  \"failed_seeds\": {:?},\n  \"given_up\": {:?},\n  \"frames\": {},\n  \"seconds\": {:.1}\n}}\n",
        report.written, report.skipped, report.failed_seeds, report.given_up, report.frames, report.seconds
    );
    std::fs::write(&path, text).map_err(|source| clfd_data::DataError::Io { path, source })?;
    Ok(())
}
