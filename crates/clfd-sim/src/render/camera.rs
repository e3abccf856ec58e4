//! Where the cameras are: view and projection matrices, domain randomization of the look,
//! projections of world points, optical frames and intrinsics.

use rapier3d::glamx::{Mat3, Mat4, Quat, Vec3, Vec4};
use rapier3d::math::Pose;

use super::Renderer;
use crate::config::CameraMount;
use crate::world::SplitMix64;
use crate::World;

/// Right-handed view matrix: the camera looks down its -z.
fn look_at(eye: Vec3, target: Vec3, up: Vec3) -> Mat4 {
    let f = (target - eye).normalize();
    let s = f.cross(up).normalize();
    let u = s.cross(f);
    Mat4::from_cols(
        Vec4::new(s.x, u.x, -f.x, 0.0),
        Vec4::new(s.y, u.y, -f.y, 0.0),
        Vec4::new(s.z, u.z, -f.z, 0.0),
        Vec4::new(-s.dot(eye), -u.dot(eye), f.dot(eye), 1.0),
    )
}

/// Right-handed perspective projection to wgpu's clip space (depth in [0, 1]).
fn perspective(fov_y: f32, aspect: f32, near: f32, far: f32) -> Mat4 {
    let h = 1.0 / (fov_y / 2.0).tan();
    let r = far / (near - far);
    Mat4::from_cols(
        Vec4::new(h / aspect, 0.0, 0.0, 0.0),
        Vec4::new(0.0, h, 0.0, 0.0),
        Vec4::new(0.0, 0.0, r, -1.0),
        Vec4::new(0.0, 0.0, r * near, 0.0),
    )
}

pub(super) fn mat(pose: &Pose) -> [[f32; 4]; 4] {
    pose.to_mat4().to_cols_array_2d()
}

/// Lighting, colours and camera offsets of one frame: the config's, or drawn from the reset
/// seed when domain randomization is on.
pub(super) struct Look {
    pub(super) light_direction: Vec3,
    pub(super) light_intensity: f32,
    pub(super) ambient: f32,
    pub(super) table_colour: [f32; 3],
    pub(super) background: [f32; 3],
    /// Per configured camera: eye and target offsets.
    pub(super) camera_offsets: Vec<(Vec3, Vec3)>,
    /// The random cameras' viewpoints ([`crate::RandomCameras`]), in their order.
    pub(super) random_views: Vec<View>,
}

/// Where a random camera is this demo.
#[derive(Debug, Clone, Copy)]
pub(super) struct View {
    eye: Vec3,
    target: Vec3,
    up: Vec3,
    fov_y: f32,
}

/// Draws below this share of viewpoints far enough from the held-out cameras are refused by
/// the config's validation, so that redrawing always finds one.
pub(crate) const MIN_ACCEPTANCE: f32 = 0.05;
const MAX_REDRAWS: usize = 1000;

impl crate::RandomCameras {
    /// The viewing directions (unit, world) of the `keep_away_from` cameras among `cameras`.
    pub(crate) fn held_out(&self, cameras: &[crate::CameraConfig]) -> Vec<Vec3> {
        self.keep_away_from
            .iter()
            .filter_map(|name| cameras.iter().find(|c| &c.name == name))
            .map(|c| (Vec3::from_array(c.target) - Vec3::from_array(c.eye)).normalize())
            .collect()
    }

    /// One viewpoint, and the largest cosine between its viewing direction and `avoid`'s.
    fn draw(&self, rng: &mut SplitMix64, avoid: &[Vec3]) -> (View, f32) {
        let azimuth = rng.uniform(self.azimuth_deg).to_radians();
        let elevation = rng.uniform(self.elevation_deg).to_radians();
        let radius = rng.uniform(self.radius);
        let j = self.target_jitter;
        let target = Vec3::from_array(self.target)
            + Vec3::new(
                rng.uniform([-j, j]),
                rng.uniform([-j, j]),
                rng.uniform([-j, j]),
            );
        let eye = target
            + radius
                * Vec3::new(
                    elevation.cos() * azimuth.cos(),
                    elevation.cos() * azimuth.sin(),
                    elevation.sin(),
                );
        let roll = rng.uniform([-self.roll_deg, self.roll_deg]).to_radians();
        let forward = (target - eye).normalize();
        let up = rapier3d::math::Rotation::from_axis_angle(forward, roll) * Vec3::Z;
        let fov_y = rng.uniform(self.fov_y_deg);
        let nearest = avoid.iter().map(|a| a.dot(forward)).fold(-1.0, f32::max);
        (
            View {
                eye,
                target,
                up,
                fov_y,
            },
            nearest,
        )
    }

    /// The share of 2000 draws (a fixed seed) that keep `min_angle_deg` from every `avoid`.
    pub(crate) fn acceptance(&self, avoid: &[Vec3]) -> f32 {
        let min_cos = self.min_angle_deg.to_radians().cos();
        let mut rng = SplitMix64(0x6163_6365_7074);
        let kept = (0..2000)
            .filter(|_| self.draw(&mut rng, avoid).1 <= min_cos)
            .count();
        kept as f32 / 2000.0
    }

    /// `count` viewpoints drawn from `seed`, each redrawn while it looks within
    /// `min_angle_deg` of an `avoid` direction (validation keeps the share of such draws
    /// under 1 - [`MIN_ACCEPTANCE`], so that 1000 redraws all failing has odds below 1e-22;
    /// then the farthest draw is kept).
    fn views(&self, avoid: &[Vec3], seed: u64) -> Vec<View> {
        let mut rng = SplitMix64(seed ^ 0x7261_6e64_5f63_616d);
        let min_cos = self.min_angle_deg.to_radians().cos();
        (0..self.count)
            .map(|_| {
                let mut best = self.draw(&mut rng, avoid);
                for _ in 0..MAX_REDRAWS {
                    if best.1 <= min_cos {
                        break;
                    }
                    let next = self.draw(&mut rng, avoid);
                    if next.1 < best.1 {
                        best = next;
                    }
                }
                best.0
            })
            .collect()
    }
}

impl Renderer {
    pub(super) fn look(&self, world: &World) -> Look {
        let r = &self.settings;
        let table = world.config().table.colour;
        let mut look = Look {
            light_direction: Vec3::from_array(r.light_direction).normalize_or_zero(),
            light_intensity: r.light_intensity,
            ambient: r.ambient,
            table_colour: table,
            background: r.background,
            camera_offsets: vec![(Vec3::ZERO, Vec3::ZERO); self.cameras.len()],
            random_views: self.random_cameras.views(&self.held_out, world.seed()),
        };
        let Some(dr) = &r.randomization else {
            return look;
        };
        let mut rng = SplitMix64(world.seed() ^ 0x6c6f_6f6b_5f64_725f);
        let mut jitter = |amount: f32| rng.uniform([-amount, amount]);
        let axis = Vec3::new(jitter(1.0), jitter(1.0), jitter(1.0)).normalize_or_zero();
        let angle = jitter(dr.light_direction);
        look.light_direction = (rapier3d::math::Rotation::from_axis_angle(axis, angle)
            * look.light_direction)
            .normalize_or_zero();
        look.table_colour = table.map(|c| (c + jitter(dr.table_colour)).clamp(0.0, 1.0));
        look.background = r
            .background
            .map(|c| (c + jitter(dr.background)).clamp(0.0, 1.0));
        for offsets in &mut look.camera_offsets {
            let p = dr.camera_position;
            *offsets = (
                Vec3::new(jitter(p), jitter(p), jitter(p)),
                Vec3::new(jitter(p), jitter(p), jitter(p)),
            );
        }
        let [low, high] = dr.light_intensity;
        look.light_intensity *= low + (high - low) * (jitter(0.5) + 0.5);
        look
    }

    /// Where a world point lands in `camera`'s `width x height` image: (column, row) from the
    /// top-left, or `None` when it is behind the camera or outside the image.
    pub fn project(
        &self,
        world: &World,
        camera: &str,
        point: [f32; 3],
        width: u32,
        height: u32,
    ) -> Option<(u32, u32)> {
        let index = self.cameras.iter().position(|c| c.name == camera)?;
        let look = self.look(world);
        let clip = self.view_proj(index, &look, world, width as f32 / height as f32)
            * Vec4::new(point[0], point[1], point[2], 1.0);
        if clip.w <= 0.0 {
            return None;
        }
        let (x, y) = (clip.x / clip.w, clip.y / clip.w);
        if x.abs() > 1.0 || y.abs() > 1.0 {
            return None;
        }
        let col = ((x + 1.0) / 2.0 * width as f32) as u32;
        let row = ((1.0 - y) / 2.0 * height as f32) as u32;
        Some((col.min(width - 1), row.min(height - 1)))
    }

    /// Eye, target and up of camera `index` in the world, now (domain randomization
    /// included).
    fn eye_target_up(&self, index: usize, look: &Look, world: &World) -> (Vec3, Vec3, Vec3) {
        let camera = &self.cameras[index];
        let (eye_offset, target_offset) = look.camera_offsets[index];
        if let Some(view) = self.random_view(index, look) {
            return (view.eye + eye_offset, view.target + target_offset, view.up);
        }
        let mount = match camera.mount {
            CameraMount::World => Pose::IDENTITY,
            CameraMount::Hand => world.hand_pose(),
        };
        let eye = mount.transform_point(Vec3::from_array(camera.eye) + eye_offset);
        let target = mount.transform_point(Vec3::from_array(camera.target) + target_offset);
        let up = mount.transform_vector(Vec3::from_array(camera.up));
        (eye, target, up)
    }

    /// Camera `index`'s viewpoint this demo, if it is a random camera.
    fn random_view<'a>(&self, index: usize, look: &'a Look) -> Option<&'a View> {
        look.random_views
            .get(index.checked_sub(self.cameras.len() - look.random_views.len())?)
    }

    /// Vertical field of view of camera `index` this demo, degrees.
    fn fov_y(&self, index: usize, look: &Look) -> f32 {
        self.random_view(index, look)
            .map_or(self.cameras[index].fov_y, |view| view.fov_y)
    }

    pub(super) fn view_proj(&self, index: usize, look: &Look, world: &World, aspect: f32) -> Mat4 {
        let camera = &self.cameras[index];
        let (eye, target, up) = self.eye_target_up(index, look, world);
        let fov_y = self.fov_y(index, look);
        perspective(fov_y.to_radians(), aspect, camera.near, camera.far) * look_at(eye, target, up)
    }

    /// Every configured camera's optical frame in the world, now (as rendered, domain
    /// randomization included): x right and y down in the image, z forward, the convention
    /// of `foxglove.CameraCalibration` and OpenCV.
    pub fn camera_frames(&self, world: &World) -> Vec<(&str, Pose)> {
        let look = self.look(world);
        (0..self.cameras.len())
            .map(|index| {
                let (eye, target, up) = self.eye_target_up(index, &look, world);
                let forward = (target - eye).normalize();
                let right = forward.cross(up).normalize();
                let down = forward.cross(right);
                let rotation = Quat::from_mat3(&Mat3::from_cols(right, down, forward));
                (
                    self.cameras[index].name.as_str(),
                    Pose::from_parts(eye, rotation.normalize()),
                )
            })
            .collect()
    }

    /// The pinhole intrinsics of `camera` in a `width x height` image (pixel centres at
    /// integer coordinates) in `world`'s demo (a random camera's field of view is drawn per
    /// demo), or `None` for an unknown camera.
    pub fn camera_intrinsics(
        &self,
        world: &World,
        camera: &str,
        width: u32,
        height: u32,
    ) -> Option<clfd_data::CameraIntrinsics> {
        let index = self.cameras.iter().position(|c| c.name == camera)?;
        let fov_y = self.fov_y(index, &self.look(world));
        // The projection scales y by 1 / tan(fov_y / 2) over the half height and x the same
        // over the half width divided by the aspect: square pixels.
        let f = f64::from(height) / 2.0 / (f64::from(fov_y).to_radians() / 2.0).tan();
        Some(clfd_data::CameraIntrinsics {
            fx: f,
            fy: f,
            cx: f64::from(width) / 2.0 - 0.5,
            cy: f64::from(height) / 2.0 - 0.5,
        })
    }
}
