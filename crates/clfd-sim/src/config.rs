//! The scene configuration: every dimension, gain and range of the world, with defaults.
//!
//! World frame: z up, the table top at z = 0, the robot base at the origin, x pointing away
//! from the robot. Lengths in metres, masses in kilograms, angles in radians.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::SimError;

/// The whole scene. Load with [`SceneConfig::from_toml_file`]; unset fields keep defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneConfig {
    pub physics: PhysicsConfig,
    pub robot: RobotConfig,
    pub table: TableConfig,
    pub cube: CubeConfig,
    pub goal: GoalConfig,
    pub placement: PlacementConfig,
    pub render: RenderConfig,
    /// The cameras, by name. Defaults: `wrist`, `front`, `top`, `overhead`, `right`.
    pub cameras: Vec<CameraConfig>,
    /// Extra cameras at viewpoints drawn per demo, after `cameras` (none by default).
    pub random_cameras: RandomCameras,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            physics: Default::default(),
            robot: Default::default(),
            table: Default::default(),
            cube: Default::default(),
            goal: Default::default(),
            placement: Default::default(),
            render: Default::default(),
            cameras: CameraConfig::defaults(),
            random_cameras: Default::default(),
        }
    }
}

/// What a camera is fixed to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraMount {
    /// The world frame.
    World,
    /// The Panda's hand frame (z along the fingers).
    Hand,
}

/// One pinhole camera: it sits at `eye` and looks at `target`, in the mount's frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub name: String,
    pub mount: CameraMount,
    pub eye: [f32; 3],
    pub target: [f32; 3],
    pub up: [f32; 3],
    /// Vertical field of view, degrees.
    pub fov_y: f32,
    pub near: f32,
    pub far: f32,
}

impl CameraConfig {
    /// The five cameras of the paper: wrist, front, top, overhead (behind and above the
    /// robot) and right.
    pub fn defaults() -> Vec<Self> {
        let world = |name: &str, eye: [f32; 3], target: [f32; 3], up: [f32; 3], fov_y: f32| Self {
            name: name.into(),
            mount: CameraMount::World,
            eye,
            target,
            up,
            fov_y,
            near: 0.02,
            far: 5.0,
        };
        vec![
            Self {
                name: "wrist".into(),
                mount: CameraMount::Hand,
                eye: [0.07, 0.0, 0.01],
                target: [0.0, 0.0, 0.2],
                up: [1.0, 0.0, 0.0],
                fov_y: 70.0,
                near: 0.01,
                far: 3.0,
            },
            world(
                "front",
                [1.35, 0.0, 0.5],
                [0.45, 0.0, 0.05],
                [0.0, 0.0, 1.0],
                45.0,
            ),
            world(
                "top",
                [0.48, 0.0, 1.45],
                [0.48, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                45.0,
            ),
            world(
                "overhead",
                [-0.55, 0.0, 1.05],
                [0.5, 0.0, 0.0],
                [0.0, 0.0, 1.0],
                50.0,
            ),
            world(
                "right",
                [0.48, -1.2, 0.45],
                [0.48, 0.0, 0.05],
                [0.0, 0.0, 1.0],
                45.0,
            ),
        ]
    }
}

/// `count` world cameras named `random0`, `random1`, ..., each at a viewpoint drawn from the
/// reset seed (so one demo has one set of viewpoints, every demo another, and the same seed
/// the same): the eye on a shell around `target` (distance in `radius`; elevation above the
/// table plane and azimuth about z, from +x towards +y, in degrees: the front camera sits at
/// azimuth 0, the right one at -90, the overhead one at 180), looking at `target` moved by up
/// to `target_jitter` per axis, rolled by up to `roll_deg` about the viewing direction, with a
/// vertical field of view drawn in `fov_y_deg`. No random camera looks within `min_angle_deg`
/// of the viewing direction of a camera of `keep_away_from` (world cameras: a held-out view
/// stays held out); draws that do are redrawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RandomCameras {
    pub count: usize,
    pub radius: [f32; 2],
    pub elevation_deg: [f32; 2],
    pub azimuth_deg: [f32; 2],
    pub target: [f32; 3],
    pub target_jitter: f32,
    pub fov_y_deg: [f32; 2],
    pub roll_deg: f32,
    pub keep_away_from: Vec<String>,
    pub min_angle_deg: f32,
}

impl Default for RandomCameras {
    fn default() -> Self {
        Self {
            count: 0,
            radius: [0.9, 1.5],
            elevation_deg: [15.0, 75.0],
            azimuth_deg: [-180.0, 180.0],
            target: [0.48, 0.0, 0.05],
            target_jitter: 0.08,
            fov_y_deg: [40.0, 55.0],
            roll_deg: 10.0,
            keep_away_from: vec!["right".into()],
            min_angle_deg: 20.0,
        }
    }
}

impl RandomCameras {
    /// The name of random camera `index`.
    pub fn name(index: usize) -> String {
        format!("random{index}")
    }
}

/// Rendering settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderConfig {
    /// Robot detail; `None` picks `low` on CPU adapters and `full` on GPUs.
    pub lod: Option<crate::Lod>,
    /// wgpu backends to try, comma-separated (`vulkan`, `gl`, `metal`, `dx12`); `None` takes
    /// `WGPU_BACKEND` or, without it, Vulkan and GL.
    pub backends: Option<String>,
    /// Antialiasing by 2x2 supersampling (four times the pixels; llvmpipe's cost is mostly
    /// geometry, so it costs less than that).
    pub antialias: bool,
    /// Direction the light travels (world frame).
    pub light_direction: [f32; 3],
    pub light_intensity: f32,
    pub ambient: f32,
    pub background: [f32; 3],
    /// Seeded per-episode variation of lighting, colours and camera poses; off when `None`.
    pub randomization: Option<DomainRandomization>,
}

/// How far each look parameter may stray from the config, drawn per reset seed (so one demo
/// has one look, and the same seed gives the same look).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DomainRandomization {
    /// Largest change of the light direction, radians.
    pub light_direction: f32,
    /// Light intensity factor drawn in [low, high].
    pub light_intensity: [f32; 2],
    /// Largest change of each RGB channel of the table and the background.
    pub table_colour: f32,
    pub background: f32,
    /// Largest offset of each camera's eye and target, metres, per axis.
    pub camera_position: f32,
}

impl Default for DomainRandomization {
    fn default() -> Self {
        Self {
            light_direction: 0.4,
            light_intensity: [0.7, 1.2],
            table_colour: 0.15,
            background: 0.15,
            camera_position: 0.02,
        }
    }
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            lod: None,
            backends: None,
            antialias: false,
            light_direction: [-0.4, 0.3, -1.0],
            light_intensity: 0.75,
            ambient: 0.35,
            background: [0.80, 0.86, 0.92],
            randomization: None,
        }
    }
}

/// Integration and contact settings (those that made a friction grasp stable, DESIGN.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicsConfig {
    /// Physics time step in seconds.
    pub dt: f32,
    /// Control (action) rate in Hz; each action is held for `round(1 / (control_hz * dt))` steps.
    pub control_hz: f32,
    /// Rapier's substeps per physics step (its default, 4). Each substep rebuilds the arm's
    /// mass matrix, which was 30 % of a five-view observation's CPU time at 8. Over seeds
    /// 0-99 of the scripted demos 4 did what 8 did with either robot: every demo succeeded,
    /// as long, with the same worst grip slip (0.45 against 0.46 mm) and table penetration
    /// (0.33 against 0.32 mm). 2 did as well over seeds 0-299 but left DDPG+HER's reach test
    /// (`test_ddpg_her_learns_to_reach_the_box_beyond_random`) no better than random; 1
    /// failed a third of the demos.
    pub solver_iterations: usize,
    /// Natural frequency (Hz) of the contact constraint softness.
    pub contact_natural_frequency: f32,
    /// Distance (m) at which contacts are predicted before they touch.
    pub contact_prediction_distance: f32,
    pub gravity: f32,
}

impl Default for PhysicsConfig {
    fn default() -> Self {
        Self {
            dt: 1.0 / 240.0,
            control_hz: 20.0,
            solver_iterations: 4,
            contact_natural_frequency: 120.0,
            contact_prediction_distance: 0.0005,
            gravity: 9.81,
        }
    }
}

/// The robot description and its controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    /// A Panda-like URDF (7 revolute arm joints, 2 prismatic fingers). `None`: the
    /// `CLFD_PANDA_URDF` environment variable, else the low-poly Panda bundled in this crate.
    pub urdf: Option<PathBuf>,
    /// Joint angles at reset (the Panda's "ready" pose by default).
    pub start_joints: [f32; 7],
    /// Distance from the hand frame to the grasp point between the fingertips, along hand z.
    pub tcp_offset: f32,
    /// Arm joint position motors (acceleration-based): stiffness and damping.
    pub arm_stiffness: f32,
    pub arm_damping: f32,
    /// Finger position motors: stiffness, damping and the largest force, which sets the squeeze.
    pub finger_stiffness: f32,
    pub finger_damping: f32,
    pub finger_max_force: f32,
    /// Finger opening (each finger, metres) for a gripper command of +1.
    pub finger_open: f32,
    /// Friction coefficient of every robot collider.
    pub friction: f32,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            urdf: None,
            start_joints: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
            tcp_offset: 0.1034,
            arm_stiffness: 1.0e4,
            arm_damping: 200.0,
            finger_stiffness: 1.0e3,
            finger_damping: 50.0,
            finger_max_force: 4.0,
            finger_open: 0.038,
            friction: 1.0,
        }
    }
}

/// The table: a box whose top face is z = 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TableConfig {
    /// Full extents (x, y, z).
    pub size: [f32; 3],
    /// Centre of the top face in x, y.
    pub centre: [f32; 2],
    pub friction: f32,
    pub colour: [f32; 3],
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            size: [1.4, 1.2, 0.05],
            centre: [0.35, 0.0],
            friction: 1.0,
            colour: [0.55, 0.42, 0.30],
        }
    }
}

/// The red box to pick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CubeConfig {
    /// Edge length.
    pub size: f32,
    pub mass: f32,
    pub friction: f32,
    pub colour: [f32; 3],
}

impl Default for CubeConfig {
    fn default() -> Self {
        Self {
            size: 0.05,
            mass: 0.1,
            friction: 1.0,
            colour: [0.85, 0.08, 0.08],
        }
    }
}

/// The green goal plane: a thin square pad lying on the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GoalConfig {
    /// Edge length of the square.
    pub size: f32,
    pub thickness: f32,
    pub colour: [f32; 3],
}

impl Default for GoalConfig {
    fn default() -> Self {
        Self {
            size: 0.12,
            thickness: 0.004,
            colour: [0.10, 0.70, 0.20],
        }
    }
}

/// Where reset may put the box and the goal: centres drawn uniformly in the rectangle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlacementConfig {
    pub x_range: [f32; 2],
    pub y_range: [f32; 2],
    /// Box yaw drawn in [-yaw_range, yaw_range].
    pub yaw_range: f32,
    /// Smallest distance between the box and goal centres (they never overlap).
    pub min_separation: f32,
}

impl Default for PlacementConfig {
    fn default() -> Self {
        Self {
            x_range: [0.38, 0.62],
            y_range: [-0.22, 0.22],
            yaw_range: 0.6,
            min_separation: 0.16,
        }
    }
}

impl SceneConfig {
    /// Reads a TOML file; fields it leaves out keep their defaults.
    pub fn from_toml_file(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::ConfigFile {
            path: path.into(),
            reason: e.to_string(),
        })?;
        let config: Self = toml::from_str(&text).map_err(|e| SimError::ConfigFile {
            path: path.into(),
            reason: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Checks values that would make the world meaningless or the placement impossible.
    pub fn validate(&self) -> Result<(), SimError> {
        let p = &self.physics;
        if !(p.dt > 0.0 && p.dt <= 0.05) {
            return Err(SimError::Config(format!(
                "physics.dt = {} must be in (0, 0.05]",
                p.dt
            )));
        }
        if !(p.control_hz > 0.0 && p.control_hz * p.dt <= 1.0) {
            return Err(SimError::Config(format!(
                "physics.control_hz = {} must be positive and at most 1 / dt",
                p.control_hz
            )));
        }
        let pl = &self.placement;
        let (w, h) = (pl.x_range[1] - pl.x_range[0], pl.y_range[1] - pl.y_range[0]);
        if !(w >= 0.0 && h >= 0.0) {
            return Err(SimError::Config(
                "placement ranges must be [low, high]".into(),
            ));
        }
        let clearance = (self.cube.size * std::f32::consts::SQRT_2 + self.goal.size) / 2.0;
        if pl.min_separation < clearance {
            return Err(SimError::Config(format!(
                "placement.min_separation = {} lets the box overlap the goal (needs >= {clearance:.3})",
                pl.min_separation
            )));
        }
        if (w * w + h * h).sqrt() < pl.min_separation {
            return Err(SimError::Config(
                "placement region is too small for min_separation".into(),
            ));
        }
        let r = &self.random_cameras;
        let ordered = |range: [f32; 2]| range[0] <= range[1];
        let valid = [
            ordered(r.radius) && r.radius[0] > 0.0,
            ordered(r.elevation_deg) && r.elevation_deg[0] >= 0.0 && r.elevation_deg[1] < 90.0,
            ordered(r.azimuth_deg),
            ordered(r.fov_y_deg) && r.fov_y_deg[0] > 0.0 && r.fov_y_deg[1] < 180.0,
            r.target_jitter >= 0.0 && r.roll_deg >= 0.0,
            (0.0..90.0).contains(&r.min_angle_deg),
        ];
        if valid.contains(&false) {
            return Err(SimError::Config(
                "random_cameras: needs radius [low, high] > 0, elevation_deg within [0, 90), \
                 fov_y_deg within (0, 180), azimuth_deg [low, high], target_jitter and \
                 roll_deg >= 0, min_angle_deg within [0, 90)"
                    .into(),
            ));
        }
        for name in r.keep_away_from.iter().filter(|_| r.count > 0) {
            match self.cameras.iter().find(|c| &c.name == name) {
                Some(c) if c.mount == CameraMount::World => {}
                Some(_) => {
                    return Err(SimError::Config(format!(
                        "random_cameras.keep_away_from: {name:?} moves with the hand, so it \
                         has no fixed viewing direction to keep away from"
                    )))
                }
                None => {
                    return Err(SimError::Config(format!(
                        "random_cameras.keep_away_from: no camera {name:?}"
                    )))
                }
            }
        }
        if r.count > 0 {
            // Random cameras see from 0.02 to 5 m, and sit above the table.
            let lowest =
                r.target[2] - r.target_jitter + r.radius[0] * r.elevation_deg[0].to_radians().sin();
            if r.radius[1] + 2.0 * r.target_jitter >= 5.0 || lowest <= 0.02 {
                return Err(SimError::Config(format!(
                    "random_cameras: the eye must stay above the table and within 5 m of the \
                     workspace (lowest eye {lowest:.3} m; radius {:?}, target_jitter {})",
                    r.radius, r.target_jitter
                )));
            }
            let acceptance = r.acceptance(&r.held_out(&self.cameras));
            if acceptance < crate::render::MIN_ACCEPTANCE {
                return Err(SimError::Config(format!(
                    "random_cameras: only {:.1} % of viewpoints in the azimuth and elevation \
                     ranges look at least {} degrees away from {:?}: widen the ranges or lower \
                     min_angle_deg",
                    100.0 * acceptance,
                    r.min_angle_deg,
                    r.keep_away_from
                )));
            }
        }
        let all = self.all_cameras();
        let mut names = std::collections::HashSet::new();
        for cam in &all {
            // The name becomes a topic and, in an export, a folder (#33).
            if !clfd_data::is_safe_name(&cam.name) {
                return Err(SimError::Config(format!(
                    "camera {:?} is not a safe name (letters, digits, '_', '.', '-'; at most \
                     64 characters, not starting with '.' or '-')",
                    cam.name
                )));
            }
            if !names.insert(cam.name.as_str()) {
                return Err(SimError::Config(format!(
                    "camera {:?} is defined twice (random cameras are named random0, random1, ...)",
                    cam.name
                )));
            }
            if !(cam.fov_y > 0.0 && cam.fov_y < 180.0 && cam.near > 0.0 && cam.far > cam.near) {
                return Err(SimError::Config(format!(
                    "camera {:?}: needs 0 < fov_y < 180 and 0 < near < far",
                    cam.name
                )));
            }
        }
        if self.cube.size <= 0.0 || self.cube.mass <= 0.0 {
            return Err(SimError::Config(
                "cube.size and cube.mass must be positive".into(),
            ));
        }
        Ok(())
    }

    /// Every camera a renderer of this scene draws: `cameras`, then the random ones (their
    /// eye, target and field of view here are placeholders: the renderer draws them per seed).
    pub fn all_cameras(&self) -> Vec<CameraConfig> {
        let r = &self.random_cameras;
        let mut all = self.cameras.clone();
        all.extend((0..r.count).map(|i| CameraConfig {
            name: RandomCameras::name(i),
            mount: CameraMount::World,
            eye: [
                r.target[0] + r.radius[0],
                r.target[1],
                r.target[2] + r.radius[0],
            ],
            target: r.target,
            up: [0.0, 0.0, 1.0],
            fov_y: (r.fov_y_deg[0] + r.fov_y_deg[1]) / 2.0,
            near: 0.02,
            far: 5.0,
        }));
        all
    }

    /// Physics steps per control step.
    pub fn substeps(&self) -> usize {
        ((1.0 / (self.physics.control_hz * self.physics.dt)).round() as usize).max(1)
    }
}
