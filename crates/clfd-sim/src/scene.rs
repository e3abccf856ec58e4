//! The scene description the renderer draws: every visible shape, what it is attached to, its
//! colour, and its pose at the current instant. The world owns it; nothing else keeps a copy.

use std::path::PathBuf;

use rapier3d::math::{Pose, Vector};
use serde::{Deserialize, Serialize};

/// A drawable shape in its own frame. Capsules and cylinders lie along z (URDF's convention).
#[derive(Debug, Clone, PartialEq)]
pub enum VisualShape {
    Cuboid {
        half_extents: [f32; 3],
    },
    Capsule {
        half_height: f32,
        radius: f32,
    },
    Cylinder {
        half_height: f32,
        radius: f32,
    },
    Sphere {
        radius: f32,
    },
    /// A mesh file (STL, OBJ or DAE), scaled per axis.
    Mesh {
        path: PathBuf,
        scale: [f32; 3],
    },
}

/// How much geometry to draw for the robot: its URDF collision shapes (`Low`, few triangles,
/// the default on CPU adapters) or its URDF visuals (`Full`, the default on GPUs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Lod {
    Low,
    Full,
}

/// What a visual moves with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Attachment {
    /// Fixed in the world for every seed (the table).
    World,
    /// The goal plane, which every reset moves: its pose is read from the world each frame,
    /// never stored in the scene (the scene is built once per renderer, the goal per seed).
    Goal,
    /// The box.
    Cube,
    /// Robot link `n` (in the order of the loaded robot's links).
    RobotLink(usize),
}

/// One visible thing.
#[derive(Debug, Clone, PartialEq)]
pub struct Visual {
    pub name: String,
    pub attachment: Attachment,
    /// Pose in the attachment's frame.
    pub local: Pose,
    pub shape: VisualShape,
    /// Linear RGB in [0, 1].
    pub colour: [f32; 3],
}

/// Everything to draw, at one level of detail.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub lod: Lod,
    pub visuals: Vec<Visual>,
}

impl crate::World {
    /// The scene at the given level of detail; poses come from [`World::visual_poses`].
    pub fn scene(&self, lod: Lod) -> Scene {
        let c = self.config();
        let mut visuals = vec![
            Visual {
                name: "table".into(),
                attachment: Attachment::World,
                local: Pose::from_translation(Vector::new(
                    c.table.centre[0],
                    c.table.centre[1],
                    -c.table.size[2] / 2.0,
                )),
                shape: VisualShape::Cuboid {
                    half_extents: c.table.size.map(|v| v / 2.0),
                },
                colour: c.table.colour,
            },
            Visual {
                name: "goal".into(),
                attachment: Attachment::Goal,
                local: Pose::IDENTITY,
                shape: VisualShape::Cuboid {
                    half_extents: [c.goal.size / 2.0, c.goal.size / 2.0, c.goal.thickness / 2.0],
                },
                colour: c.goal.colour,
            },
            Visual {
                name: "box".into(),
                attachment: Attachment::Cube,
                local: Pose::IDENTITY,
                shape: VisualShape::Cuboid {
                    half_extents: [c.cube.size / 2.0; 3],
                },
                colour: c.cube.colour,
            },
        ];
        let links = match lod {
            Lod::Low => &self.robot_model().visuals_low,
            Lod::Full => &self.robot_model().visuals_full,
        };
        for (i, shapes) in links.iter().enumerate() {
            for (k, s) in shapes.iter().enumerate() {
                visuals.push(Visual {
                    name: format!("robot link {i} shape {k}"),
                    attachment: Attachment::RobotLink(i),
                    local: s.local,
                    shape: s.shape.clone(),
                    colour: s.colour,
                });
            }
        }
        Scene { lod, visuals }
    }

    /// The world pose of every visual of `scene`, now.
    pub fn visual_poses(&self, scene: &Scene) -> Vec<Pose> {
        scene
            .visuals
            .iter()
            .map(|v| match v.attachment {
                Attachment::World => v.local,
                Attachment::Goal => self.goal_pose() * v.local,
                Attachment::Cube => self.box_pose() * v.local,
                Attachment::RobotLink(i) => self.robot_link_pose(i) * v.local,
            })
            .collect()
    }
}
