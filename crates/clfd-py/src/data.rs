//! `DemoStore` (reading a data set into numpy) and `generate_demos`, for Python.

use std::path::PathBuf;

use clfd_data::ImageEncoding;
use numpy::ndarray::{Array2, Array4};
use numpy::{IntoPyArray, PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use crate::errors::{check_fits_in_memory, invalid_input, Error};
use crate::pool::in_process_pool;

/// A demo's state arrays as the dict `DemoStore.states` (and `Sim.scripted_demo`) return.
pub(crate) fn states_dict<'py>(
    py: Python<'py>,
    s: &clfd_data::DemoStates,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("joint_positions", rows(py, &s.joint_positions)?)?;
    d.set_item("joint_velocities", rows(py, &s.joint_velocities)?)?;
    d.set_item("finger_positions", rows(py, &s.finger_positions)?)?;
    d.set_item("tcp_position", rows(py, &s.tcp_position)?)?;
    d.set_item("box_position", rows(py, &s.box_position)?)?;
    d.set_item("box_rotation", rows(py, &s.box_rotation)?)?;
    d.set_item("goal_position", rows(py, &s.goal_position)?)?;
    d.set_item("action", rows(py, &s.action)?)?;
    d.set_item(
        "gripper_command",
        PyArray1::from_slice(py, &s.gripper_command),
    )?;
    d.set_item("stage", PyArray1::from_slice(py, &s.stage))?;
    d.set_item("success", PyArray1::from_slice(py, &s.success))?;
    d.set_item("grasped", PyArray1::from_slice(py, &s.grasped))?;
    d.set_item("picked", PyArray1::from_slice(py, &s.picked))?;
    d.set_item("phase", PyArray1::from_slice(py, &s.phase))?;
    Ok(d)
}

/// A demo data set opened for reading: any frame, a batch of frames, a demo's state arrays.
#[pyclass(frozen, module = "clfd._native")]
pub(crate) struct DemoStore {
    path: PathBuf,
    store: clfd_data::DemoStore,
}

fn rows<'py, const N: usize>(
    py: Python<'py>,
    values: &[[f32; N]],
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let flat: Vec<f32> = values.iter().flatten().copied().collect();
    let array = Array2::from_shape_vec((values.len(), N), flat)
        .map_err(|e| invalid_input(e.to_string()))?;
    Ok(array.into_pyarray(py))
}

/// A position or step from Python: negative values are refused (they were OverflowErrors).
fn index(name: &str, value: i64) -> PyResult<usize> {
    usize::try_from(value)
        .map_err(|_| invalid_input(format!("{name} must not be negative, got {value}")))
}

#[pymethods]
impl DemoStore {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let store = py
            .detach(|| in_process_pool(|| clfd_data::DemoStore::open(&path)))
            .map_err(Error::from)?;
        Ok(Self { path, store })
    }

    /// The data set's directory.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    #[getter]
    fn cameras(&self) -> Vec<String> {
        self.store.manifest().cameras.clone()
    }

    #[getter]
    fn width(&self) -> u32 {
        self.store.manifest().width
    }

    #[getter]
    fn height(&self) -> u32 {
        self.store.manifest().height
    }

    /// The manifest as JSON text.
    fn manifest_json(&self) -> PyResult<String> {
        serde_json::to_string(self.store.manifest()).map_err(|e| invalid_input(e.to_string()))
    }

    fn __len__(&self) -> usize {
        self.store.demos().len()
    }

    /// One dict per completed demo: index, split, seed, steps, success, stage_boundary,
    /// has_robot_state.
    fn demos<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let list = PyList::empty(py);
        for demo in self.store.demos() {
            let m = demo.file.metadata();
            let d = PyDict::new(py);
            d.set_item("index", demo.index)?;
            d.set_item("split", demo.split.name())?;
            d.set_item("seed", m.seed)?;
            d.set_item("steps", m.steps)?;
            d.set_item("success", m.success)?;
            d.set_item("stage_boundary", m.stage_boundary)?;
            d.set_item("has_robot_state", m.has_robot_state)?;
            list.append(d)?;
        }
        Ok(list)
    }

    /// The image of `camera` at `step` of demo `demo` (a position in `demos()`): H x W x 3 uint8.
    fn read_frame<'py>(
        &self,
        py: Python<'py>,
        demo: i64,
        step: i64,
        camera: &str,
    ) -> PyResult<Bound<'py, numpy::PyArray3<u8>>> {
        let (demo, step) = (index("demo", demo)?, index("step", step)?);
        let (w, h) = (self.width() as usize, self.height() as usize);
        let rgb = py
            .detach(|| self.store.demo(demo)?.file.read_image(step, camera))
            .map_err(Error::from)?;
        let array = numpy::ndarray::Array3::from_shape_vec((h, w, 3), rgb)
            .map_err(|e| invalid_input(e.to_string()))?;
        Ok(array.into_pyarray(py))
    }

    /// Frames `(demos[i], steps[i], cameras[i])` as one B x H x W x 3 uint8 array, read in
    /// parallel with the GIL released.
    fn read_batch<'py>(
        &self,
        py: Python<'py>,
        demos: Vec<i64>,
        steps: Vec<i64>,
        cameras: Vec<String>,
    ) -> PyResult<Bound<'py, numpy::PyArray4<u8>>> {
        if demos.len() != steps.len() || demos.len() != cameras.len() {
            return Err(invalid_input(format!(
                "demos, steps and cameras differ in length ({}, {}, {})",
                demos.len(),
                steps.len(),
                cameras.len()
            )));
        }
        let demos = demos
            .into_iter()
            .map(|d| index("demo", d))
            .collect::<PyResult<Vec<_>>>()?;
        let steps = steps
            .into_iter()
            .map(|s| index("step", s))
            .collect::<PyResult<Vec<_>>>()?;
        let (w, h) = (self.width() as usize, self.height() as usize);
        let bytes = (demos.len() as u64).checked_mul(h as u64 * w as u64 * 3);
        check_fits_in_memory(bytes, &format!("reading {} frames of {w}x{h}", demos.len()))?;
        let mut out = vec![0u8; demos.len() * h * w * 3];
        py.detach(|| {
            let frames: Vec<(usize, usize, &str)> = demos
                .iter()
                .zip(&steps)
                .zip(&cameras)
                .map(|((&d, &s), c)| (d, s, c.as_str()))
                .collect();
            in_process_pool(|| self.store.read_batch(&frames, &mut out))
        })
        .map_err(Error::from)?;
        let array = Array4::from_shape_vec((demos.len(), h, w, 3), out)
            .map_err(|e| invalid_input(e.to_string()))?;
        Ok(array.into_pyarray(py))
    }

    /// The state arrays of demo `demo`: joint_positions (L x 7), joint_velocities (L x 7),
    /// finger_positions (L x 2), tcp_position, box_position, goal_position (L x 3),
    /// box_rotation (L x 4), action (L x 8), gripper_command (L), stage (L, 0 pick / 1 place),
    /// success, grasped, picked (L, bool), phase (L, int8: a position in `PHASES`, -1 where the
    /// file has none).
    fn states<'py>(&self, py: Python<'py>, demo: i64) -> PyResult<Bound<'py, PyDict>> {
        let demo = index("demo", demo)?;
        let s = py
            .detach(|| self.store.demo(demo)?.file.states())
            .map_err(Error::from)?;
        states_dict(py, &s)
    }

    /// Pickles as its path, so DataLoader workers (spawned or forked) reopen it.
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let py = slf.py();
        let path = slf.get().path.clone();
        PyTuple::new(
            py,
            [
                slf.get_type().into_any(),
                PyTuple::new(py, [path])?.into_any(),
            ],
        )
    }

    fn __repr__(&self) -> String {
        format!(
            "DemoStore({:?}: {} demos, cameras {:?}, {}x{})",
            self.path,
            self.store.demos().len(),
            self.store.manifest().cameras,
            self.width(),
            self.height()
        )
    }
}

fn scene_config(config: Option<PathBuf>) -> Result<clfd_sim::SceneConfig, Error> {
    Ok(match config {
        Some(path) => clfd_sim::SceneConfig::from_toml_file(&path)?,
        None => clfd_sim::SceneConfig::default(),
    })
}

/// The robot URDF a data set is made with (`None`: the bundled Panda): `robot_urdf` is
/// `auto`, `bundled` or a path; `auto` takes the config's, `CLFD_PANDA_URDF`, then
/// example-robot-data's Panda in one of `search` (sys.path), as `clfd-gen-demos` does.
#[pyfunction]
#[pyo3(signature = (robot_urdf = None, *, config = None, search = Vec::new()))]
fn resolve_robot_urdf(
    robot_urdf: Option<String>,
    config: Option<PathBuf>,
    search: Vec<PathBuf>,
) -> PyResult<Option<PathBuf>> {
    let scene = scene_config(config)?;
    Ok(clfd_sim::resolve_robot_urdf(
        robot_urdf.as_deref(),
        &scene.robot,
        &search,
    ))
}

/// What a data set records about a robot: `{"name", "urdf", "urdf_sha256"}` (`urdf` None for
/// the bundled Panda).
#[pyfunction]
#[pyo3(signature = (urdf = None))]
fn robot_info<'py>(py: Python<'py>, urdf: Option<PathBuf>) -> PyResult<Bound<'py, PyDict>> {
    let info = clfd_sim::robot_info(urdf.as_deref()).map_err(Error::from)?;
    let d = PyDict::new(py);
    d.set_item("name", info.name)?;
    d.set_item("urdf", info.urdf)?;
    d.set_item("urdf_sha256", info.urdf_sha256)?;
    Ok(d)
}

/// Generates (or resumes) a data set; returns the run's report as a dict. `robot_urdf` is
/// resolved by [`resolve_robot_urdf`] with `search`. An option left `None` takes its value
/// from `clfd_sim::GenerateOptions::default()` (see [`generate_defaults`]).
#[pyfunction]
#[pyo3(signature = (out, *, demos = None, resolution = None, cameras = None, seed = None,
    jobs = None, shard = None, png = None, splits = None, config = None, robot_urdf = None,
    search = Vec::new(), progress = None, random_cameras = None))]
#[allow(clippy::too_many_arguments)]
fn generate_demos<'py>(
    py: Python<'py>,
    out: PathBuf,
    demos: Option<usize>,
    resolution: Option<u32>,
    cameras: Option<Vec<String>>,
    seed: Option<u64>,
    jobs: Option<usize>,
    shard: Option<(usize, usize)>,
    png: Option<bool>,
    splits: Option<(usize, usize, usize)>,
    config: Option<PathBuf>,
    robot_urdf: Option<String>,
    search: Vec<PathBuf>,
    progress: Option<bool>,
    random_cameras: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let mut scene = scene_config(config)?;
    if let Some(count) = random_cameras {
        scene.random_cameras.count = count;
    }
    scene.robot.urdf = clfd_sim::resolve_robot_urdf(robot_urdf.as_deref(), &scene.robot, &search);
    let d = clfd_sim::GenerateOptions::default();
    let options = clfd_sim::GenerateOptions {
        out,
        demos: demos.unwrap_or(d.demos),
        resolution: resolution.unwrap_or(d.resolution),
        cameras: cameras.unwrap_or(d.cameras),
        seed: seed.unwrap_or(d.seed),
        jobs: jobs.unwrap_or(d.jobs),
        shard: shard.unwrap_or(d.shard),
        encoding: match png {
            Some(true) => ImageEncoding::Png,
            Some(false) => ImageEncoding::Raw,
            None => d.encoding,
        },
        splits: splits.map_or(d.splits, |(train, val, test)| [train, val, test]),
        scene,
        progress: progress.unwrap_or(d.progress),
    };
    let report = py
        .detach(|| clfd_sim::generate(&options))
        .map_err(Error::from)?;
    let d = PyDict::new(py);
    d.set_item("written", report.written)?;
    d.set_item("skipped", report.skipped)?;
    d.set_item("failed_seeds", report.failed_seeds)?;
    d.set_item("given_up", report.given_up)?;
    d.set_item("frames", report.frames)?;
    d.set_item("seconds", report.seconds)?;
    Ok(d)
}

/// The generation defaults (`clfd_sim::GenerateOptions::default()`), for help texts: demos,
/// resolution, seed, jobs (0 = one per core), shard, splits, png, progress.
#[pyfunction]
fn generate_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let o = clfd_sim::GenerateOptions::default();
    let d = PyDict::new(py);
    d.set_item("demos", o.demos)?;
    d.set_item("resolution", o.resolution)?;
    d.set_item("seed", o.seed)?;
    d.set_item("jobs", o.jobs)?;
    d.set_item("shard", o.shard)?;
    d.set_item("splits", PyTuple::new(py, o.splits)?)?;
    d.set_item("png", o.encoding == ImageEncoding::Png)?;
    d.set_item("progress", o.progress)?;
    Ok(d)
}

/// Checks every file of a data set; returns `(path, problem)` pairs (empty when sound).
#[pyfunction]
fn verify_demos(py: Python<'_>, path: PathBuf) -> Vec<(PathBuf, String)> {
    py.detach(|| in_process_pool(|| clfd_data::DemoStore::verify(&path)))
        .into_iter()
        .map(|(p, e)| (p, e.to_string()))
        .collect()
}

/// Measures our simulator: physics-only control steps/s and five-view observations/s at
/// `resolution` (pipelined), with the adapter and triangle count used.
#[pyfunction]
#[pyo3(signature = (resolution = 128, seconds = 3.0))]
fn render_throughput<'py>(
    py: Python<'py>,
    resolution: u32,
    seconds: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let (physics, observations, adapter, triangles) = py
        .detach(|| -> Result<_, clfd_sim::SimError> {
            let mut world = clfd_sim::World::new(clfd_sim::SceneConfig::default())?;
            let physics = clfd_sim::throughput::physics_steps_per_second(&mut world, seconds);
            let mut renderer = clfd_sim::Renderer::new(&world)?;
            renderer.render(&world, &[], resolution, resolution)?;
            let observations = clfd_sim::throughput::observations_per_second(
                &mut world,
                &mut renderer,
                resolution,
                seconds,
                true,
            );
            Ok((
                physics,
                observations,
                renderer.adapter().to_owned(),
                renderer.triangles(),
            ))
        })
        .map_err(Error::from)?;
    let d = PyDict::new(py);
    d.set_item("physics_steps_per_s", physics)?;
    d.set_item("observations_per_s", observations)?;
    d.set_item("adapter", adapter)?;
    d.set_item("triangles_per_view", triangles)?;
    let cameras = PyList::empty(py);
    for c in clfd_sim::CameraConfig::defaults() {
        let cam = PyDict::new(py);
        cam.set_item("name", &c.name)?;
        cam.set_item("mount", format!("{:?}", c.mount).to_lowercase())?;
        cam.set_item("eye", c.eye.to_vec())?;
        cam.set_item("target", c.target.to_vec())?;
        cam.set_item("up", c.up.to_vec())?;
        cam.set_item("fov_y", c.fov_y)?;
        cam.set_item("near", c.near)?;
        cam.set_item("far", c.far)?;
        cameras.append(cam)?;
    }
    d.set_item("cameras", cameras)?;
    Ok(d)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(render_throughput, m)?)?;
    m.add("GENERATOR_VERSION", clfd_sim::GENERATOR_VERSION)?;
    m.add_class::<DemoStore>()?;
    m.add_function(wrap_pyfunction!(generate_demos, m)?)?;
    m.add_function(wrap_pyfunction!(generate_defaults, m)?)?;
    m.add_function(wrap_pyfunction!(verify_demos, m)?)?;
    m.add_function(wrap_pyfunction!(resolve_robot_urdf, m)?)?;
    m.add_function(wrap_pyfunction!(robot_info, m)?)?;
    Ok(())
}
