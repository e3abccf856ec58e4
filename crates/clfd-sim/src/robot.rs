//! Loading a Panda-like URDF into a Rapier multibody template, with the pitfalls of
//! rapier3d-urdf handled: `package://` mesh paths are resolved, a mesh that is missing, of an
//! unsupported format or that yields no collider is an error (rapier3d-urdf drops it
//! silently), `<mimic>` is replaced by driving both fingers to the same target, and the
//! joints' effort and velocity limits, which rapier3d-urdf ignores, are read here.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rapier3d::geometry::MeshConverter;
use rapier3d::glamx::EulerRot;
use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::prelude::ColliderBuilder;
use rapier3d_urdf::{UrdfLoaderOptions, UrdfRobot};
use sha2::Digest as _;
use urdf_rs::{Geometry, JointType, Robot};

use crate::scene::VisualShape;
use crate::{RobotConfig, SimError};

/// Number of arm joints of a Panda-like robot.
pub const ARM_JOINTS: usize = 7;

/// Mesh formats this build can turn into colliders.
const COLLISION_MESH_FORMATS: &[&str] = &["stl"];

/// The low-poly Panda shipped with this crate: Franka's published kinematics and limits,
/// capsules for the links, boxes for the hand and fingers.
pub fn bundled_panda_urdf() -> &'static str {
    include_str!("../assets/panda_lowpoly.urdf")
}

/// A loaded robot, ready to be inserted into a world any number of times.
#[derive(Clone)]
pub(crate) struct RobotModel {
    pub(crate) template: UrdfRobot,
    /// Indices into `template.joints`, from the base outwards.
    pub(crate) arm_joints: [usize; ARM_JOINTS],
    pub(crate) finger_joints: [usize; 2],
    /// Index into `template.links` of the hand (the fingers' parent).
    pub(crate) hand_link: usize,
    pub(crate) lower: [f32; ARM_JOINTS],
    pub(crate) upper: [f32; ARM_JOINTS],
    /// Joint velocity limits (rad/s) from the URDF; commands beyond them are clipped.
    pub(crate) velocity_limits: [f32; ARM_JOINTS],
    pub(crate) efforts: [f32; ARM_JOINTS],
    pub(crate) finger_upper: f32,
    /// Per template link: what to draw, at full detail (URDF visuals) and low detail (URDF
    /// collision shapes).
    pub(crate) visuals_full: Vec<Vec<LinkShape>>,
    pub(crate) visuals_low: Vec<Vec<LinkShape>>,
    /// Per template link: its URDF name (the frame name in `/tf`).
    pub(crate) link_names: Vec<String>,
}

/// One drawable shape of a link, in the link's frame.
#[derive(Clone, Debug)]
pub(crate) struct LinkShape {
    pub(crate) local: Pose,
    pub(crate) shape: VisualShape,
    pub(crate) colour: [f32; 3],
}

fn urdf_pose(pose: &urdf_rs::Pose) -> Pose {
    Pose::from_parts(
        Vector::new(pose.xyz[0] as f32, pose.xyz[1] as f32, pose.xyz[2] as f32),
        Rotation::from_euler(
            EulerRot::ZYX,
            pose.rpy[2] as f32,
            pose.rpy[1] as f32,
            pose.rpy[0] as f32,
        ),
    )
}

fn visual_shape(geometry: &Geometry) -> VisualShape {
    match geometry {
        Geometry::Box { size } => VisualShape::Cuboid {
            half_extents: [
                size[0] as f32 / 2.0,
                size[1] as f32 / 2.0,
                size[2] as f32 / 2.0,
            ],
        },
        Geometry::Cylinder { radius, length } => VisualShape::Cylinder {
            half_height: *length as f32 / 2.0,
            radius: *radius as f32,
        },
        Geometry::Capsule { radius, length } => VisualShape::Capsule {
            half_height: *length as f32 / 2.0,
            radius: *radius as f32,
        },
        Geometry::Sphere { radius } => VisualShape::Sphere {
            radius: *radius as f32,
        },
        Geometry::Mesh { filename, scale } => VisualShape::Mesh {
            path: PathBuf::from(filename),
            scale: scale.map_or([1.0; 3], |s| [s[0] as f32, s[1] as f32, s[2] as f32]),
        },
    }
}

const DEFAULT_ROBOT_COLOUR: [f32; 3] = [0.85, 0.85, 0.85];

fn link_shapes(robot: &Robot, link: &urdf_rs::Link) -> (Vec<LinkShape>, Vec<LinkShape>) {
    let named: HashMap<&str, [f32; 3]> = robot
        .materials
        .iter()
        .filter_map(|m| {
            let c = m.color.as_ref()?.rgba;
            Some((m.name.as_str(), [c[0] as f32, c[1] as f32, c[2] as f32]))
        })
        .collect();
    let full: Vec<LinkShape> = link
        .visual
        .iter()
        .map(|v| {
            let colour = v
                .material
                .as_ref()
                .and_then(|m| {
                    m.color
                        .as_ref()
                        .map(|c| [c.rgba[0] as f32, c.rgba[1] as f32, c.rgba[2] as f32])
                        .or_else(|| named.get(m.name.as_str()).copied())
                })
                .unwrap_or(DEFAULT_ROBOT_COLOUR);
            LinkShape {
                local: urdf_pose(&v.origin),
                shape: visual_shape(&v.geometry),
                colour,
            }
        })
        .collect();
    // Low detail draws the collision shapes, in the colour of the link's first visual.
    let colour = full.first().map_or(DEFAULT_ROBOT_COLOUR, |s| s.colour);
    let low = link
        .collision
        .iter()
        .map(|c| LinkShape {
            local: urdf_pose(&c.origin),
            shape: visual_shape(&c.geometry),
            colour,
        })
        .collect();
    (full, low)
}

/// example-robot-data's Panda (the PyPI package), relative to a Python `site-packages`.
pub const EXAMPLE_ROBOT_DATA_PANDA: &str =
    "cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf";

/// The robot URDF to make a data set with, resolved the same way by `clfd-gen-demos` and
/// `clfd gen-demos`; `None` is the low-poly Panda bundled in this crate.
///
/// `requested` is `bundled`, a URDF path, or `auto` (also `None` and empty), which takes, in
/// order: the config's `[robot] urdf`, `CLFD_PANDA_URDF`, example-robot-data's Panda in the
/// first of `search` (Python `site-packages` folders) that has it, else the bundled Panda.
pub fn resolve_robot_urdf(
    requested: Option<&str>,
    config: &RobotConfig,
    search: &[PathBuf],
) -> Option<PathBuf> {
    match requested.unwrap_or("auto") {
        "bundled" => None,
        "auto" | "" => urdf_source(config).or_else(|| {
            search
                .iter()
                .map(|dir| dir.join(EXAMPLE_ROBOT_DATA_PANDA))
                .find(|p| p.is_file())
        }),
        path => Some(std::path::absolute(path).unwrap_or_else(|_| PathBuf::from(path))),
    }
}

/// Why [`resolve_robot_urdf`] chose what it chose, in words for the line a front end prints.
pub fn robot_choice(requested: Option<&str>, config: &RobotConfig, search: &[PathBuf]) -> String {
    match requested.unwrap_or("auto") {
        "bundled" => "asked for the bundled one".into(),
        "auto" | "" => {
            if config.urdf.is_some() {
                "auto: the scene config's [robot] urdf".into()
            } else if std::env::var_os("CLFD_PANDA_URDF").is_some() {
                "auto: CLFD_PANDA_URDF".into()
            } else if let Some(dir) = search
                .iter()
                .find(|dir| dir.join(EXAMPLE_ROBOT_DATA_PANDA).is_file())
            {
                format!("auto: example-robot-data in {}", dir.display())
            } else {
                let searched: Vec<String> =
                    search.iter().map(|d| d.display().to_string()).collect();
                format!(
                    "auto: no example-robot-data in {}",
                    if searched.is_empty() {
                        "any Python environment (none found: no $VIRTUAL_ENV, no ./.venv)".into()
                    } else {
                        searched.join(", ")
                    }
                )
            }
        }
        _ => "asked for by path".into(),
    }
}

/// The `site-packages` folders of the Python environments a command line started from
/// could mean: `$VIRTUAL_ENV`'s, then `./.venv`'s (the checkout's, made by `make build`), as
/// absolute paths: a URDF found under a relative `.venv` had its meshes looked up from `/`
/// (#31).
pub fn python_site_packages() -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> = std::env::var_os("VIRTUAL_ENV")
        .map(PathBuf::from)
        .into_iter()
        .collect();
    roots.push(PathBuf::from(".venv"));
    let mut found = Vec::new();
    for root in roots
        .into_iter()
        .filter_map(|r| std::path::absolute(r).ok())
    {
        let Ok(entries) = std::fs::read_dir(root.join("lib")) else {
            continue;
        };
        let mut dirs: Vec<PathBuf> = entries
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with("python"))
            .map(|e| e.path().join("site-packages"))
            .filter(|p| p.is_dir())
            .collect();
        dirs.sort();
        found.extend(dirs);
    }
    found
}

/// What a data set records about its robot: the URDF's name, absolute path (`None` for the
/// bundled Panda) and SHA-256.
pub fn robot_info(urdf: Option<&Path>) -> Result<clfd_data::RobotInfo, SimError> {
    let (path, text) = match urdf {
        Some(path) => {
            let read = |e: std::io::Error| SimError::Urdf {
                path: path.into(),
                reason: e.to_string(),
            };
            let absolute = std::fs::canonicalize(path).map_err(read)?;
            let text = std::fs::read_to_string(&absolute).map_err(read)?;
            (Some(absolute.to_string_lossy().into_owned()), text)
        }
        None => (None, bundled_panda_urdf().to_owned()),
    };
    let name = urdf_rs::read_from_string(&text)
        .map_err(|e| SimError::Urdf {
            path: urdf.map_or("<bundled panda_lowpoly.urdf>".into(), Path::to_path_buf),
            reason: e.to_string(),
        })?
        .name;
    let digest = sha2::Sha256::digest(text.as_bytes());
    Ok(clfd_data::RobotInfo {
        name,
        urdf: path,
        urdf_sha256: digest.iter().map(|b| format!("{b:02x}")).collect(),
    })
}

/// Where the URDF comes from: the config, `CLFD_PANDA_URDF`, or the bundled low-poly Panda.
pub(crate) fn urdf_source(config: &RobotConfig) -> Option<PathBuf> {
    config
        .urdf
        .clone()
        .or_else(|| std::env::var_os("CLFD_PANDA_URDF").map(PathBuf::from))
}

/// Turns `package://NAME/rest` into a path, looking for a folder `NAME` beside or above the
/// URDF's folder (ROS's package layout, and example-robot-data's).
fn resolve_mesh_path(urdf: &Path, filename: &str) -> PathBuf {
    let base = urdf.parent().unwrap_or(Path::new("."));
    let Some(rest) = filename.strip_prefix("package://") else {
        let p = Path::new(filename.strip_prefix("file://").unwrap_or(filename));
        return if p.is_absolute() {
            p.into()
        } else {
            base.join(p)
        };
    };
    let (package, inner) = rest.split_once('/').unwrap_or((rest, ""));
    for dir in base.ancestors() {
        if dir.file_name().is_some_and(|n| n == package) {
            return dir.join(inner);
        }
        let candidate = dir.join(package);
        if candidate.is_dir() {
            return candidate.join(inner);
        }
    }
    base.join(inner)
}

fn resolve_meshes(robot: &mut Robot, urdf: &Path) -> Result<(), SimError> {
    for link in &mut robot.links {
        let geometries = link
            .collision
            .iter_mut()
            .map(|c| (&mut c.geometry, true))
            .chain(link.visual.iter_mut().map(|v| (&mut v.geometry, false)));
        for (geometry, is_collision) in geometries {
            let Geometry::Mesh { filename, .. } = geometry else {
                continue;
            };
            let path = resolve_mesh_path(urdf, filename);
            if !path.is_file() {
                return Err(SimError::Mesh {
                    urdf: urdf.into(),
                    mesh: filename.clone(),
                    reason: format!("no file at {}", path.display()),
                });
            }
            let ext = path
                .extension()
                .and_then(|e| e.to_str())
                .unwrap_or("")
                .to_ascii_lowercase();
            if is_collision && !COLLISION_MESH_FORMATS.contains(&ext.as_str()) {
                return Err(SimError::Mesh {
                    urdf: urdf.into(),
                    mesh: filename.clone(),
                    reason: format!(
                        "collision meshes must be one of {COLLISION_MESH_FORMATS:?}, not .{ext}"
                    ),
                });
            }
            *filename = path.to_string_lossy().into_owned();
        }
    }
    Ok(())
}

fn joint_depths(robot: &Robot) -> HashMap<&str, usize> {
    let parent: HashMap<&str, &str> = robot
        .joints
        .iter()
        .map(|j| (j.child.link.as_str(), j.parent.link.as_str()))
        .collect();
    robot
        .links
        .iter()
        .map(|l| {
            let (mut depth, mut name) = (0, l.name.as_str());
            while let Some(&p) = parent.get(name) {
                depth += 1;
                name = p;
                if depth > robot.links.len() {
                    break; // a cycle: urdf-rs does not reject them
                }
            }
            (l.name.as_str(), depth)
        })
        .collect()
}

impl RobotModel {
    pub(crate) fn load(config: &RobotConfig) -> Result<Self, SimError> {
        let source = urdf_source(config);
        let (label, text) = match &source {
            Some(path) => (
                path.clone(),
                std::fs::read_to_string(path).map_err(|e| SimError::Urdf {
                    path: path.clone(),
                    reason: e.to_string(),
                })?,
            ),
            None => (
                PathBuf::from("<bundled panda_lowpoly.urdf>"),
                bundled_panda_urdf().to_owned(),
            ),
        };
        let mut robot = urdf_rs::read_from_string(&text).map_err(|e| SimError::Urdf {
            path: label.clone(),
            reason: e.to_string(),
        })?;
        resolve_meshes(&mut robot, &label)?;
        let options = UrdfLoaderOptions {
            make_roots_fixed: true,
            mesh_converter: Some(MeshConverter::ConvexHull),
            collider_blueprint: ColliderBuilder::default()
                .density(0.0)
                .friction(config.friction),
            ..Default::default()
        };
        let template = UrdfRobot::from_robot(&robot, options, Path::new("/"));
        for link in &template.links {
            let source_link = &robot.links[link.urdf_link_index];
            if !source_link.collision.is_empty() && link.colliders.is_empty() {
                return Err(SimError::Mesh {
                    urdf: label.clone(),
                    mesh: format!("(collision of link {})", source_link.name),
                    reason: "no collider could be built from it".into(),
                });
            }
        }
        Self::from_template(template, &robot, &label)
    }

    fn from_template(template: UrdfRobot, robot: &Robot, label: &Path) -> Result<Self, SimError> {
        let not_panda = |reason: String| SimError::NotPandaLike {
            path: label.into(),
            reason,
        };
        let depths = joint_depths(robot);
        let mut arm: Vec<usize> = Vec::new();
        let mut fingers: Vec<usize> = Vec::new();
        for (i, joint) in template.joints.iter().enumerate() {
            match robot.joints[joint.urdf_joint_index].joint_type {
                JointType::Revolute | JointType::Continuous => arm.push(i),
                JointType::Prismatic => fingers.push(i),
                _ => {}
            }
        }
        let depth_of = |i: &usize| {
            let j = &robot.joints[template.joints[*i].urdf_joint_index];
            depths.get(j.child.link.as_str()).copied().unwrap_or(0)
        };
        arm.sort_by_key(depth_of);
        let arm: [usize; ARM_JOINTS] = arm.try_into().map_err(|a: Vec<usize>| {
            not_panda(format!(
                "{} revolute joints, expected {ARM_JOINTS}",
                a.len()
            ))
        })?;
        let fingers: [usize; 2] = fingers.try_into().map_err(|f: Vec<usize>| {
            not_panda(format!("{} prismatic finger joints, expected 2", f.len()))
        })?;
        let hand_link = template.joints[fingers[0]].link1;
        if template.joints[fingers[1]].link1 != hand_link {
            return Err(not_panda(
                "the two fingers hang from different links".into(),
            ));
        }
        let urdf_joint = |i: usize| &robot.joints[template.joints[i].urdf_joint_index];
        let limit = |i: usize, f: fn(&urdf_rs::JointLimit) -> f64| f(&urdf_joint(i).limit) as f32;
        let lower = arm.map(|i| limit(i, |l| l.lower));
        let upper = arm.map(|i| limit(i, |l| l.upper));
        let velocity_limits = arm.map(|i| limit(i, |l| l.velocity));
        let efforts = arm.map(|i| limit(i, |l| l.effort));
        if velocity_limits
            .iter()
            .chain(&efforts)
            .any(|v| v.is_nan() || *v <= 0.0)
        {
            return Err(not_panda(
                "every arm joint needs positive effort and velocity limits".into(),
            ));
        }
        let (visuals_full, visuals_low) = template
            .links
            .iter()
            .map(|l| link_shapes(robot, &robot.links[l.urdf_link_index]))
            .unzip();
        let link_names = template
            .links
            .iter()
            .map(|l| robot.links[l.urdf_link_index].name.clone())
            .collect();
        Ok(Self {
            link_names,
            visuals_full,
            visuals_low,
            finger_upper: limit(fingers[0], |l| l.upper),
            template,
            arm_joints: arm,
            finger_joints: fingers,
            hand_link,
            lower,
            upper,
            velocity_limits,
            efforts,
        })
    }
}
