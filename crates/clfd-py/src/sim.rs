//! The simulated world and its cameras from Python: `clfd._native.Sim`, what the Gymnasium
//! environment (`clfd.rl`) steps and renders.

use std::path::PathBuf;

use numpy::{PyArray1, PyArray4, PyArrayMethods, PyReadonlyArray1};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use crate::errors::{invalid_input, Error};

/// One Panda world with its renderer (created on the first `render`).
#[pyclass(module = "clfd._native")]
pub struct Sim {
    world: clfd_sim::World,
    renderer: Option<clfd_sim::Renderer>,
}

fn state_dict<'py>(py: Python<'py>, s: &clfd_sim::State) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("step", s.step)?;
    d.set_item("time", s.time)?;
    d.set_item(
        "joint_positions",
        PyArray1::from_slice(py, &s.joint_positions),
    )?;
    d.set_item(
        "joint_velocities",
        PyArray1::from_slice(py, &s.joint_velocities),
    )?;
    d.set_item(
        "finger_positions",
        PyArray1::from_slice(py, &s.finger_positions),
    )?;
    d.set_item("gripper_command", s.gripper_command)?;
    d.set_item("grasped", s.grasped)?;
    d.set_item("picked", s.picked)?;
    d.set_item("tcp_position", PyArray1::from_slice(py, &s.tcp_position))?;
    d.set_item("tcp_rotation", PyArray1::from_slice(py, &s.tcp_rotation))?;
    d.set_item("box_position", PyArray1::from_slice(py, &s.box_position))?;
    d.set_item("box_rotation", PyArray1::from_slice(py, &s.box_rotation))?;
    d.set_item("goal_position", PyArray1::from_slice(py, &s.goal_position))?;
    d.set_item(
        "stage",
        match s.stage {
            clfd_sim::Stage::Pick => 0u8,
            clfd_sim::Stage::Place => 1u8,
        },
    )?;
    d.set_item("success", s.success)?;
    Ok(d)
}

/// Appends one recorded step to `states` as a data set's reader would return it.
fn push_state(
    states: &mut clfd_data::DemoStates,
    s: &clfd_sim::State,
    action: Option<&clfd_sim::Action>,
    phase: clfd_sim::Phase,
) {
    states.joint_positions.push(s.joint_positions);
    states.joint_velocities.push(s.joint_velocities);
    states.finger_positions.push(s.finger_positions);
    states.tcp_position.push(s.tcp_position);
    states.box_position.push(s.box_position);
    states.box_rotation.push(s.box_rotation);
    states.goal_position.push(s.goal_position);
    states.stage.push(match s.stage {
        clfd_sim::Stage::Pick => 0,
        clfd_sim::Stage::Place => 1,
    });
    states.success.push(s.success);
    states.grasped.push(s.grasped);
    states.picked.push(s.picked);
    states.phase.push(phase.index() as i8);
    states.gripper_command.push(s.gripper_command);
    let mut row = [0.0; 8];
    if let Some(action) = action {
        row[..7].copy_from_slice(&action.joint_velocities);
        row[7] = action.gripper;
    }
    states.action.push(row);
}

#[pymethods]
impl Sim {
    /// A world from a scene config (TOML file `config`, or the JSON `scene_json` a data set's
    /// manifest records; default: the built-in scene) and robot URDF (default: the config's,
    /// else the bundled low-poly Panda), reset to `seed`.
    #[new]
    #[pyo3(signature = (*, config = None, robot_urdf = None, seed = 0, scene_json = None))]
    fn new(
        py: Python<'_>,
        config: Option<PathBuf>,
        robot_urdf: Option<PathBuf>,
        seed: u64,
        scene_json: Option<String>,
    ) -> PyResult<Self> {
        let mut scene = match (config, scene_json) {
            (Some(_), Some(_)) => {
                return Err(invalid_input("pass config or scene_json, not both"));
            }
            (Some(path), None) => {
                clfd_sim::SceneConfig::from_toml_file(&path).map_err(Error::from)?
            }
            (None, Some(text)) => serde_json::from_str(&text)
                .map_err(|e| invalid_input(format!("scene_json: {e}")))?,
            (None, None) => clfd_sim::SceneConfig::default(),
        };
        if robot_urdf.is_some() {
            scene.robot.urdf = robot_urdf;
        }
        let mut world = py
            .detach(|| clfd_sim::World::new(scene))
            .map_err(Error::from)?;
        world.reset(seed);
        Ok(Self {
            world,
            renderer: None,
        })
    }

    /// Resets to the randomized box and goal of `seed`; returns the state.
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64) -> PyResult<Bound<'py, PyDict>> {
        let state = self.world.reset(seed);
        state_dict(py, &state)
    }

    /// Applies 8 values (7 joint velocities in rad/s, gripper in [-1, 1]) for one control
    /// period; returns the state after it.
    ///
    /// Raises InvalidInputError for a wrong length or a NaN/inf value (the world is left as
    /// it was).
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let values = action.as_slice().map_err(|_| {
            invalid_input("action: expected a contiguous float32 array of 8 values")
        })?;
        let action = clfd_sim::Action::from_slice(values).map_err(Error::from)?;
        let world = &mut self.world;
        let state = py.detach(|| world.step(&action)).map_err(Error::from)?;
        state_dict(py, &state)
    }

    /// The joint-velocity action (8 values, as `step` takes) of an end-effector command of 5
    /// values: the grasp point's displacement in metres (x, y, z, world frame) for one control
    /// period, a turn of the downward-pointing hand about the vertical (radians) and the
    /// gripper in [-1, 1]; turned into joint velocities by the world's inverse kinematics.
    ///
    /// Raises InvalidInputError for a wrong length or a NaN/inf value.
    fn end_effector_action<'py>(
        &self,
        py: Python<'py>,
        command: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let values = command.as_slice().map_err(|_| {
            invalid_input("command: expected a contiguous float32 array of 5 values")
        })?;
        let &[dx, dy, dz, yaw, gripper] = values else {
            return Err(invalid_input(format!(
                "command: expected 5 values (x, y, z displacement, yaw, gripper), got {}",
                values.len()
            )));
        };
        if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
            return Err(invalid_input(format!(
                "command has NaN or inf values: {bad} in {values:?}"
            )));
        }
        let world = &self.world;
        let action = py.detach(|| world.end_effector_action([dx, dy, dz], yaw, gripper));
        let mut out = action.joint_velocities.to_vec();
        out.push(action.gripper);
        Ok(PyArray1::from_vec(py, out))
    }

    /// The current state.
    fn state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        state_dict(py, &self.world.state())
    }

    /// The exact world state as bytes (box, goal, robot, motors), for `restore`.
    fn snapshot<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, self.world.snapshot().as_bytes())
    }

    /// Restores a `snapshot` (also one taken in another `Sim` with the same config).
    fn restore<'py>(&mut self, py: Python<'py>, snapshot: &[u8]) -> PyResult<Bound<'py, PyDict>> {
        let snapshot = clfd_sim::Snapshot::from_bytes(snapshot.to_vec());
        let state = self.world.restore(&snapshot).map_err(Error::from)?;
        state_dict(py, &state)
    }

    /// `C x H x W x 3` uint8 images of `cameras` at `resolution` x `resolution`.
    ///
    /// Raises InvalidInputError for an unknown camera or resolution (the message lists the
    /// cameras), ClfdError when no graphics adapter exists.
    fn render<'py>(
        &mut self,
        py: Python<'py>,
        cameras: Vec<String>,
        resolution: u32,
    ) -> PyResult<Bound<'py, PyArray4<u8>>> {
        let world = &self.world;
        let renderer = &mut self.renderer;
        let images = py
            .detach(|| -> Result<Vec<clfd_sim::Image>, clfd_sim::SimError> {
                if renderer.is_none() {
                    *renderer = Some(clfd_sim::Renderer::new(world)?);
                }
                let names: Vec<&str> = cameras.iter().map(String::as_str).collect();
                renderer
                    .as_mut()
                    .expect("created above")
                    .render(world, &names, resolution, resolution)
            })
            .map_err(Error::from)?;
        let side = resolution as usize;
        let mut pixels = Vec::with_capacity(images.len() * side * side * 3);
        for image in &images {
            pixels.extend_from_slice(&image.rgb);
        }
        let flat = PyArray1::from_vec(py, pixels);
        flat.reshape([images.len(), side, side, 3])
    }

    /// Every camera's calibration now, as a data set records it: `{name: {"K": [9 values,
    /// row-major], "translation": [x, y, z], "rotation": [x, y, z, w]}}`, the optical frame
    /// (x right, y down, z forward) in the world and the pinhole intrinsics of a `resolution`
    /// x `resolution` image (pixel centres at integers). Makes the renderer if needed.
    fn camera_calibrations<'py>(
        &mut self,
        py: Python<'py>,
        resolution: u32,
    ) -> PyResult<Bound<'py, PyDict>> {
        if resolution == 0 || resolution > clfd_sim::MAX_RESOLUTION {
            return Err(Error::from(clfd_sim::SimError::Resolution {
                width: resolution,
                height: resolution,
                max: clfd_sim::MAX_RESOLUTION,
            })
            .into());
        }
        let world = &self.world;
        let renderer = &mut self.renderer;
        py.detach(|| -> Result<(), clfd_sim::SimError> {
            if renderer.is_none() {
                *renderer = Some(clfd_sim::Renderer::new(world)?);
            }
            Ok(())
        })
        .map_err(Error::from)?;
        let renderer = self.renderer.as_ref().expect("created above");
        let out = PyDict::new(py);
        for (name, frame) in renderer.camera_frames(world) {
            let k = renderer
                .camera_intrinsics(world, name, resolution, resolution)
                .expect("a camera the renderer lists");
            let (t, r) = (frame.translation, frame.rotation);
            let camera = PyDict::new(py);
            camera.set_item("K", [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0])?;
            camera.set_item("translation", [t.x, t.y, t.z])?;
            camera.set_item("rotation", [r.x, r.y, r.z, r.w])?;
            out.set_item(name, camera)?;
        }
        Ok(out)
    }

    /// Runs the scripted demonstrator from the reset of `seed` to its end, without cameras
    /// (what `clfd gen-demos` records, minus the images): returns a dict with `states` (the
    /// arrays `DemoStore.states` gives for a demo), `seed`, `success`, `steps`,
    /// `stage_boundary` (the first place-stage step, or None if the box was never lifted),
    /// `failure` (why it failed, or None) and the world snapshots `boundary_snapshot` (at the
    /// stage boundary, or None) and `last_snapshot` (the last step), for `restore`. The world
    /// is left at the last step.
    fn scripted_demo<'py>(&mut self, py: Python<'py>, seed: u64) -> PyResult<Bound<'py, PyDict>> {
        let world = &mut self.world;
        let (summary, states, boundary) = py
            .detach(|| {
                let mut states = clfd_data::DemoStates::default();
                let mut boundary = None;
                let summary = clfd_sim::record_demo(world, seed, |world, s, action, phase| {
                    if boundary.is_none() && s.stage == clfd_sim::Stage::Place {
                        boundary = Some(world.snapshot());
                    }
                    push_state(&mut states, s, action, phase);
                    Ok(())
                })?;
                Ok::<_, clfd_sim::SimError>((summary, states, boundary))
            })
            .map_err(Error::from)?;
        let d = PyDict::new(py);
        d.set_item("states", crate::data::states_dict(py, &states)?)?;
        d.set_item("seed", summary.seed)?;
        d.set_item("success", summary.success)?;
        d.set_item("steps", summary.steps)?;
        d.set_item("stage_boundary", summary.stage_boundary)?;
        d.set_item("failure", summary.failure)?;
        d.set_item(
            "boundary_snapshot",
            boundary.map(|b| PyBytes::new(py, b.as_bytes())),
        )?;
        d.set_item(
            "last_snapshot",
            PyBytes::new(py, self.world.snapshot().as_bytes()),
        )?;
        Ok(d)
    }

    /// Arm joint limits from the URDF: `(lower, upper, velocity)`, 7 values each.
    fn joint_limits<'py>(&self, py: Python<'py>) -> [Bound<'py, PyArray1<f32>>; 3] {
        let (lower, upper, velocity) = self.world.joint_limits();
        [lower, upper, velocity].map(|v| PyArray1::from_slice(py, &v))
    }

    /// Camera names of the scene, in config order.
    fn cameras(&self) -> Vec<String> {
        self.world
            .config()
            .cameras
            .iter()
            .map(|c| c.name.clone())
            .collect()
    }

    /// Control steps per second.
    fn control_hz(&self) -> f64 {
        f64::from(self.world.config().physics.control_hz)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()
}
