//! The simulated world: physics, the joint-velocity controller, stage and success.

use rapier3d::prelude::*;
use rapier3d_urdf::{UrdfMultibodyOptions, UrdfRobotHandles};
use serde::{Deserialize, Serialize};

use crate::robot::{RobotModel, ARM_JOINTS};
use crate::{SceneConfig, SimError};

/// One control command, held for one control period.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Action {
    /// Arm joint velocities in rad/s. Values beyond the URDF's velocity limits (the Panda's:
    /// 2.175 rad/s for joints 1-4, 2.61 rad/s for 5-7) are clipped to them, each joint alone.
    pub joint_velocities: [f32; ARM_JOINTS],
    /// Gripper command in [-1, 1]: -1 closes (squeezing with the configured force), +1 opens
    /// fully, values between set the finger opening proportionally. Clipped to [-1, 1].
    pub gripper: f32,
}

impl Action {
    /// Builds an action from 8 values (7 joint velocities, then the gripper command).
    pub fn from_slice(values: &[f32]) -> Result<Self, SimError> {
        if values.len() != ARM_JOINTS + 1 {
            return Err(SimError::InvalidAction(format!(
                "expected {} values (7 joint velocities + gripper), got {}",
                ARM_JOINTS + 1,
                values.len()
            )));
        }
        let mut joint_velocities = [0.0; ARM_JOINTS];
        joint_velocities.copy_from_slice(&values[..ARM_JOINTS]);
        Ok(Self {
            joint_velocities,
            gripper: values[ARM_JOINTS],
        })
    }

    fn validate(&self) -> Result<(), SimError> {
        if let Some(i) = self.joint_velocities.iter().position(|v| !v.is_finite()) {
            return Err(SimError::InvalidAction(format!(
                "joint velocity {i} is {}",
                self.joint_velocities[i]
            )));
        }
        if !self.gripper.is_finite() {
            return Err(SimError::InvalidAction(format!(
                "gripper is {}",
                self.gripper
            )));
        }
        Ok(())
    }
}

/// How far the box's bottom must be above the table, held in the gripper, for it to count as
/// picked. One definition for the stage switch, the demos' stage boundary, the pick goal frame
/// and the environment's pick success.
pub const LIFT_CLEARANCE: f32 = 0.02;

/// Fraction of the inverse-kinematics correction commanded per control step: a full
/// correction overshoots on arms whose motors lag (the real Panda's inertias), and a hand
/// steered to a fixed point then circles it.
pub(crate) const IK_GAIN: f32 = 0.8;

/// Damped-least-squares iterations per inverse-kinematics solve.
const IK_ITERATIONS: usize = 20;

/// The task stage: picking until the box is picked ([`State::picked`]), placing after.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Stage {
    Pick,
    Place,
}

/// What the world looks like after a step. Poses are `[x, y, z]` and quaternions `[x, y, z, w]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Control steps since reset.
    pub step: u64,
    /// Simulated seconds since reset.
    pub time: f64,
    pub joint_positions: [f32; ARM_JOINTS],
    pub joint_velocities: [f32; ARM_JOINTS],
    /// Opening of each finger (metres from closed).
    pub finger_positions: [f32; 2],
    /// Last gripper command, in [-1, 1].
    pub gripper_command: f32,
    /// Both fingers touch the box.
    pub grasped: bool,
    /// Held in the gripper with its bottom at least [`LIFT_CLEARANCE`] above the table: the
    /// pick stage's success test, and what switches the world to [`Stage::Place`].
    pub picked: bool,
    /// The grasp point between the fingertips.
    pub tcp_position: [f32; 3],
    pub tcp_rotation: [f32; 4],
    pub box_position: [f32; 3],
    pub box_rotation: [f32; 4],
    pub goal_position: [f32; 3],
    pub goal_rotation: [f32; 4],
    pub stage: Stage,
    /// The box rests on the goal plane, released and still.
    pub success: bool,
}

/// The whole world at one instant, restorable into a [`World`] built from the same config.
#[derive(Clone, Serialize, Deserialize)]
pub struct Snapshot {
    bytes: Vec<u8>,
}

impl Snapshot {
    /// The serialized world (bincode), to store or send.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// Wraps bytes from [`Snapshot::as_bytes`]; checked when restored.
    pub fn from_bytes(bytes: Vec<u8>) -> Self {
        Self { bytes }
    }
}

/// Handles into the physics world, fixed for the life of one reset.
#[derive(Clone, Serialize, Deserialize)]
struct Handles {
    /// Multibody joint of each arm joint and finger.
    arm: [MultibodyJointHandle; ARM_JOINTS],
    fingers: [MultibodyJointHandle; 2],
    finger_colliders: [Vec<ColliderHandle>; 2],
    hand: RigidBodyHandle,
    cube: RigidBodyHandle,
    cube_collider: ColliderHandle,
    robot_bodies: Vec<RigidBodyHandle>,
}

/// Everything that changes over time, serialized whole by [`World::snapshot`].
#[derive(Serialize, Deserialize)]
struct Dynamic {
    physics: PhysicsWorld,
    handles: Handles,
    /// Position targets of the arm motors, integrated from the velocity commands.
    arm_targets: [f32; ARM_JOINTS],
    last_action: Action,
    goal: Pose,
    step: u64,
    stage: Stage,
    seed: u64,
}

/// The Panda pick-and-place world.
pub struct World {
    config: SceneConfig,
    robot: RobotModel,
    dynamic: Dynamic,
}

/// SplitMix64: a tiny, fully specified generator, so a seed means the same scene everywhere.
pub(crate) struct SplitMix64(pub(crate) u64);

impl SplitMix64 {
    pub(crate) fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }

    pub(crate) fn uniform(&mut self, range: [f32; 2]) -> f32 {
        range[0] + (range[1] - range[0]) * self.next_f32()
    }
}

fn quat(r: Rotation) -> [f32; 4] {
    [r.x, r.y, r.z, r.w]
}

fn vec3(v: Vector) -> [f32; 3] {
    [v.x, v.y, v.z]
}

impl World {
    /// Loads the robot and builds the world, reset with seed 0.
    pub fn new(config: SceneConfig) -> Result<Self, SimError> {
        config.validate()?;
        let robot = RobotModel::load(&config.robot)?;
        let dynamic = Self::build(&config, &robot, 0);
        Ok(Self {
            config,
            robot,
            dynamic,
        })
    }

    /// The configuration the world was built from.
    pub fn config(&self) -> &SceneConfig {
        &self.config
    }

    /// Puts the robot in its start pose and the box and goal at places drawn from `seed`.
    pub fn reset(&mut self, seed: u64) -> State {
        self.dynamic = Self::build(&self.config, &self.robot, seed);
        self.state()
    }

    /// The seed of the last reset.
    pub fn seed(&self) -> u64 {
        self.dynamic.seed
    }

    fn draw_placement(config: &SceneConfig, seed: u64) -> (Pose, Pose) {
        let p = &config.placement;
        let mut rng = SplitMix64(seed ^ 0x636c_6664_5f73_696d);
        let cube_xy = [rng.uniform(p.x_range), rng.uniform(p.y_range)];
        let yaw = rng.uniform([-p.yaw_range, p.yaw_range]);
        let mut goal_xy = [0.0; 2];
        // Rejection sampling; validate() guarantees the region can hold both.
        for _ in 0..10_000 {
            goal_xy = [rng.uniform(p.x_range), rng.uniform(p.y_range)];
            let (dx, dy) = (goal_xy[0] - cube_xy[0], goal_xy[1] - cube_xy[1]);
            if (dx * dx + dy * dy).sqrt() >= p.min_separation {
                break;
            }
        }
        let half = config.cube.size / 2.0;
        let cube = Pose::from_parts(
            Vector::new(cube_xy[0], cube_xy[1], half),
            Rotation::from_rotation_z(yaw),
        );
        let goal = Pose::from_translation(Vector::new(
            goal_xy[0],
            goal_xy[1],
            config.goal.thickness / 2.0,
        ));
        (cube, goal)
    }

    fn build(config: &SceneConfig, robot: &RobotModel, seed: u64) -> Dynamic {
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::new(0.0, 0.0, -config.physics.gravity);
        let params = &mut physics.integration_parameters;
        params.dt = config.physics.dt;
        params.num_solver_iterations = config.physics.solver_iterations;
        params.contact_softness.natural_frequency = config.physics.contact_natural_frequency;
        // Rapier's default (2 cm) lets speculative contacts of the fast-moving finger links
        // push the box into the table while the open fingers are still 1 cm away from it.
        params.normalized_prediction_distance = config.physics.contact_prediction_distance;

        let t = &config.table;
        let table = physics.insert_body(RigidBodyBuilder::fixed().translation(Vector::new(
            t.centre[0],
            t.centre[1],
            -t.size[2] / 2.0,
        )));
        let table_collider =
            ColliderBuilder::cuboid(t.size[0] / 2.0, t.size[1] / 2.0, t.size[2] / 2.0)
                .friction(t.friction);
        physics.insert_collider(table_collider, Some(table));

        let (cube_pose, goal) = Self::draw_placement(config, seed);
        let g = &config.goal;
        let goal_body = physics.insert_body(RigidBodyBuilder::fixed().pose(goal));
        physics.insert_collider(
            ColliderBuilder::cuboid(g.size / 2.0, g.size / 2.0, g.thickness / 2.0)
                .friction(config.cube.friction),
            Some(goal_body),
        );

        let c = &config.cube;
        let cube =
            physics.insert_body(RigidBodyBuilder::dynamic().pose(cube_pose).can_sleep(false));
        let cube_collider = physics.insert_collider(
            ColliderBuilder::cuboid(c.size / 2.0, c.size / 2.0, c.size / 2.0)
                .mass(c.mass)
                .friction(c.friction),
            Some(cube),
        );

        let template = robot.template.clone();
        let UrdfRobotHandles { links, joints } = template.insert_using_multibody_joints(
            &mut physics.bodies,
            &mut physics.colliders,
            &mut physics.multibody_joints,
            UrdfMultibodyOptions::DISABLE_SELF_CONTACTS,
        );
        let robot_bodies: Vec<RigidBodyHandle> = links.iter().map(|l| l.body).collect();
        for &body in &robot_bodies {
            if let Some(rb) = physics.bodies.get_mut(body) {
                // The Panda's own controller compensates gravity; so does ours.
                rb.set_gravity_scale(0.0, false);
                *rb.activation_mut() = RigidBodyActivation::cannot_sleep();
            }
        }
        // insert_using_multibody_joints returns a handle for every non-root joint.
        let joint_handle = |i: usize| joints[i].joint.unwrap_or_else(|| unreachable!());
        let arm = robot.arm_joints.map(joint_handle);
        let fingers = robot.finger_joints.map(joint_handle);
        let finger_colliders = robot.finger_joints.map(|i| {
            links[robot.template.joints[i].link2]
                .colliders
                .iter()
                .map(|c| c.handle)
                .collect()
        });
        let hand = links[robot.hand_link].body;

        let mut dynamic = Dynamic {
            physics,
            handles: Handles {
                arm,
                fingers,
                finger_colliders,
                hand,
                cube,
                cube_collider,
                robot_bodies,
            },
            arm_targets: config.robot.start_joints,
            last_action: Action {
                joint_velocities: [0.0; ARM_JOINTS],
                gripper: 1.0,
            },
            goal,
            step: 0,
            stage: Stage::Pick,
            seed,
        };
        Self::couple_fingers(&mut dynamic);
        Self::set_start_pose(config, &mut dynamic);
        Self::apply_motors(config, robot, &mut dynamic, &[0.0; ARM_JOINTS], 1.0);
        dynamic
    }

    /// rapier3d-urdf ignores `<mimic>`: couple the second finger to the first, so that one
    /// motor drives both and the squeeze is symmetric.
    fn couple_fingers(d: &mut Dynamic) {
        let mj = &mut d.physics.multibody_joints;
        let (Some((_, left)), Some((_, right))) =
            (mj.get(d.handles.fingers[0]), mj.get(d.handles.fingers[1]))
        else {
            return;
        };
        if let Some((mb, _)) = mj.get_mut(d.handles.fingers[0]) {
            mb.add_dof_coupling(MultibodyDofCoupling {
                link1: left,
                dof1: 0,
                axis1: 0,
                link2: right,
                dof2: 0,
                axis2: 0,
                coeff: 1.0,
                offset: 0.0,
            });
        }
    }

    /// rapier3d-urdf inserts every joint at 0: move them to the start pose before any step.
    fn set_start_pose(config: &SceneConfig, d: &mut Dynamic) {
        let h = &d.handles;
        let Some((multibody, _)) = d.physics.multibody_joints.get(h.arm[0]) else {
            return;
        };
        let mut disp = vec![0.0; multibody.ndofs()];
        let mut place = |handle: MultibodyJointHandle, coord: usize, value: f32| {
            if let Some((mb, link)) = d.physics.multibody_joints.get(handle) {
                if let Some(link) = mb.link(link) {
                    disp[link.assembly_id()] = value - link.joint.coords()[coord];
                }
            }
        };
        for (j, &handle) in h.arm.iter().enumerate() {
            place(handle, 3, config.robot.start_joints[j]);
        }
        for &handle in &h.fingers {
            place(handle, 0, config.robot.finger_open);
        }
        if let Some((mb, _)) = d.physics.multibody_joints.get_mut(h.arm[0]) {
            mb.apply_displacements(&disp);
            mb.forward_kinematics(&d.physics.bodies, true);
            mb.update_rigid_bodies(&mut d.physics.bodies, true);
        }
    }

    fn apply_motors(
        config: &SceneConfig,
        robot: &RobotModel,
        d: &mut Dynamic,
        velocities: &[f32; ARM_JOINTS],
        gripper: f32,
    ) {
        let r = &config.robot;
        for (j, &velocity) in velocities.iter().enumerate() {
            if let Some((mb, link)) = d.physics.multibody_joints.get_mut(d.handles.arm[j]) {
                if let Some(link) = mb.link_mut(link) {
                    let data = &mut link.joint.data;
                    data.set_motor_model(JointAxis::AngX, MotorModel::AccelerationBased);
                    data.set_motor(
                        JointAxis::AngX,
                        d.arm_targets[j],
                        velocity,
                        r.arm_stiffness,
                        r.arm_damping,
                    );
                    data.set_motor_max_force(JointAxis::AngX, robot.efforts[j]);
                }
            }
        }
        let opening = (gripper + 1.0) / 2.0 * r.finger_open.min(robot.finger_upper);
        // The second finger follows the first through the coupling.
        {
            let handle = d.handles.fingers[0];
            if let Some((mb, link)) = d.physics.multibody_joints.get_mut(handle) {
                if let Some(link) = mb.link_mut(link) {
                    let data = &mut link.joint.data;
                    data.set_motor_model(JointAxis::LinX, MotorModel::ForceBased);
                    data.set_motor_position(
                        JointAxis::LinX,
                        opening,
                        r.finger_stiffness,
                        r.finger_damping,
                    );
                    data.set_motor_max_force(JointAxis::LinX, r.finger_max_force);
                }
            }
        }
    }

    /// Applies `action` for one control period and returns the state after it.
    ///
    /// Errors (and leaves the world untouched) when a value is NaN or infinite. Joint
    /// velocities beyond the URDF's limits are clipped; joint position targets stop at the
    /// joint limits.
    pub fn step(&mut self, action: &Action) -> Result<State, SimError> {
        action.validate()?;
        let mut velocities = action.joint_velocities;
        for (v, limit) in velocities.iter_mut().zip(&self.robot.velocity_limits) {
            *v = v.clamp(-limit, *limit);
        }
        let gripper = action.gripper.clamp(-1.0, 1.0);
        let dt = self.config.physics.dt;
        for _ in 0..self.config.substeps() {
            for (j, target) in self.dynamic.arm_targets.iter_mut().enumerate() {
                *target =
                    (*target + velocities[j] * dt).clamp(self.robot.lower[j], self.robot.upper[j]);
            }
            Self::apply_motors(
                &self.config,
                &self.robot,
                &mut self.dynamic,
                &velocities,
                gripper,
            );
            self.dynamic.physics.step();
        }
        self.dynamic.last_action = Action {
            joint_velocities: velocities,
            gripper,
        };
        self.dynamic.step += 1;
        if self.dynamic.stage == Stage::Pick && self.box_picked() {
            self.dynamic.stage = Stage::Place;
        }
        Ok(self.state())
    }

    fn joint_coordinate(&self, handle: MultibodyJointHandle, coord: usize) -> (f32, f32) {
        self.dynamic
            .physics
            .multibody_joints
            .get(handle)
            .and_then(|(mb, link)| {
                let link = mb.link(link)?;
                let velocity = mb.generalized_velocity()[link.assembly_id()];
                Some((link.joint.coords()[coord], velocity))
            })
            .unwrap_or((0.0, 0.0))
    }

    fn touches_box(&self, finger: usize) -> bool {
        let h = &self.dynamic.handles;
        h.finger_colliders[finger].iter().any(|&c| {
            self.dynamic
                .physics
                .narrow_phase
                .contact_pair(c, h.cube_collider)
                .is_some_and(|p| p.has_any_active_contact())
        })
    }

    fn cube_pose(&self) -> Pose {
        *self.dynamic.physics.bodies[self.dynamic.handles.cube].position()
    }

    fn grasped(&self) -> bool {
        self.touches_box(0) && self.touches_box(1)
    }

    /// See [`State::picked`].
    fn box_picked(&self) -> bool {
        self.grasped()
            && self.cube_pose().translation.z - self.config.cube.size / 2.0 > LIFT_CLEARANCE
    }

    fn box_on_goal(&self) -> bool {
        let cube = self.cube_pose();
        let g = &self.config.goal;
        let local = self.dynamic.goal.inverse_transform_point(cube.translation);
        let rest_height = g.thickness / 2.0 + self.config.cube.size / 2.0;
        let speed = self.dynamic.physics.bodies[self.dynamic.handles.cube]
            .linvel()
            .length();
        local.x.abs() <= g.size / 2.0
            && local.y.abs() <= g.size / 2.0
            && (local.z - rest_height).abs() < 0.005
            && speed < 0.02
            && !self.touches_box(0)
            && !self.touches_box(1)
    }

    pub(crate) fn robot_model(&self) -> &RobotModel {
        &self.robot
    }

    /// The goal plane's pose (its centre).
    pub fn goal_pose(&self) -> Pose {
        self.dynamic.goal
    }

    /// The box's pose (its centre).
    pub fn box_pose(&self) -> Pose {
        self.cube_pose()
    }

    /// The pose of robot link `i` (in the loaded robot's link order); identity if out of range.
    pub fn robot_link_pose(&self, i: usize) -> Pose {
        self.dynamic
            .handles
            .robot_bodies
            .get(i)
            .and_then(|&h| self.dynamic.physics.bodies.get(h))
            .map_or(Pose::IDENTITY, |rb| *rb.position())
    }

    /// The URDF names of the robot's links, in the order of [`World::robot_link_pose`].
    pub fn robot_link_names(&self) -> Vec<&str> {
        self.robot.link_names.iter().map(String::as_str).collect()
    }

    /// The pose of the hand link (the frame the fingers hang from).
    pub fn hand_pose(&self) -> Pose {
        *self.dynamic.physics.bodies[self.dynamic.handles.hand].position()
    }

    /// The grasp point between the fingertips, with the hand's orientation.
    pub fn tcp_pose(&self) -> Pose {
        self.hand_pose()
            * Pose::from_translation(Vector::new(0.0, 0.0, self.config.robot.tcp_offset))
    }

    /// The current state.
    pub fn state(&self) -> State {
        let d = &self.dynamic;
        let mut joint_positions = [0.0; ARM_JOINTS];
        let mut joint_velocities = [0.0; ARM_JOINTS];
        for (j, &handle) in d.handles.arm.iter().enumerate() {
            (joint_positions[j], joint_velocities[j]) = self.joint_coordinate(handle, 3);
        }
        let finger_positions = d.handles.fingers.map(|h| self.joint_coordinate(h, 0).0);
        let cube = self.cube_pose();
        let tcp = self.tcp_pose();
        State {
            step: d.step,
            time: d.step as f64 * self.config.substeps() as f64 * self.config.physics.dt as f64,
            joint_positions,
            joint_velocities,
            finger_positions,
            gripper_command: d.last_action.gripper,
            grasped: self.grasped(),
            picked: self.box_picked(),
            tcp_position: vec3(tcp.translation),
            tcp_rotation: quat(tcp.rotation),
            box_position: vec3(cube.translation),
            box_rotation: quat(cube.rotation),
            goal_position: vec3(d.goal.translation),
            goal_rotation: quat(d.goal.rotation),
            stage: d.stage,
            success: self.box_on_goal(),
        }
    }

    /// The whole world (physics, controller, stage), to restore later with [`World::restore`].
    pub fn snapshot(&self) -> Snapshot {
        let bytes = bincode::serde::encode_to_vec(&self.dynamic, bincode::config::standard())
            .unwrap_or_else(|e| unreachable!("serializing the world cannot fail: {e}"));
        Snapshot { bytes }
    }

    /// Puts the world back where [`World::snapshot`] was taken; the following steps are then
    /// bit-identical to those that followed the snapshot.
    pub fn restore(&mut self, snapshot: &Snapshot) -> Result<State, SimError> {
        let (dynamic, _): (Dynamic, usize) =
            bincode::serde::decode_from_slice(&snapshot.bytes, bincode::config::standard())
                .map_err(|e| SimError::Snapshot(e.to_string()))?;
        self.dynamic = dynamic;
        Ok(self.state())
    }

    /// Solves inverse kinematics for the hand to reach `target` from the current joint angles;
    /// returns the joint displacement per arm joint (the fingers do not move).
    pub fn inverse_kinematics(&self, target_hand: &Pose, iterations: usize) -> [f32; ARM_JOINTS] {
        let d = &self.dynamic;
        let mut out = [0.0; ARM_JOINTS];
        let Some((mb, hand_link)) = d
            .physics
            .multibody_joints
            .rigid_body_link(d.handles.hand)
            .and_then(|id| {
                d.physics
                    .multibody_joints
                    .get_multibody(id.multibody)
                    .map(|mb| (mb, id.id))
            })
        else {
            return out;
        };
        let arm_links: Vec<usize> = d
            .handles
            .arm
            .iter()
            .filter_map(|&h| d.physics.multibody_joints.get(h).map(|(_, l)| l))
            .collect();
        let options = InverseKinematicsOption {
            damping: 0.02,
            max_iters: iterations,
            epsilon_linear: 1.0e-4,
            epsilon_angular: 1.0e-3,
            ..Default::default()
        };
        let mut disp = rapier3d::math::DVector::zeros(mb.ndofs());
        mb.inverse_kinematics(
            &d.physics.bodies,
            hand_link,
            &options,
            target_hand,
            |link| arm_links.contains(&link.link_id()),
            &mut disp,
        );
        for (j, &link) in arm_links.iter().enumerate() {
            if let Some(link) = mb.link(link) {
                out[j] = disp[link.assembly_id()];
            }
        }
        out
    }

    /// Joint velocities (rad/s) that move the grasp point towards `target_tcp` (position and
    /// orientation) in one control period: the world's inverse kinematics from the current
    /// joint angles, [`IK_GAIN`] of the correction, all joints scaled together so that none
    /// exceeds its URDF velocity limit (the direction of motion is kept).
    pub fn joint_velocities_towards(&self, target_tcp: &Pose) -> [f32; ARM_JOINTS] {
        let dt = 1.0 / self.config.physics.control_hz;
        let displacement = self.grasp_point_displacement(target_tcp);
        self.within_velocity_limits(displacement.map(|d| IK_GAIN * d / dt))
    }

    /// The joint displacement that takes the grasp point to `target_tcp`: the inverse
    /// kinematics of the hand, which sits `tcp_offset` behind the grasp point along its z.
    fn grasp_point_displacement(&self, target_tcp: &Pose) -> [f32; ARM_JOINTS] {
        let tcp_offset = self.config.robot.tcp_offset;
        let target_hand = *target_tcp * Pose::from_translation(Vector::new(0.0, 0.0, -tcp_offset));
        self.inverse_kinematics(&target_hand, IK_ITERATIONS)
    }

    /// `velocities` scaled together so that none exceeds its URDF limit (the direction of
    /// motion is kept).
    fn within_velocity_limits(&self, velocities: [f32; ARM_JOINTS]) -> [f32; ARM_JOINTS] {
        let limits = self.robot.velocity_limits;
        let scale = (0..ARM_JOINTS).fold(1.0f32, |scale, j| {
            scale.max(velocities[j].abs() / limits[j])
        });
        velocities.map(|v| v / scale)
    }

    /// The joint-velocity action of an end-effector command (the convention of
    /// Gymnasium-Robotics' Fetch tasks and panda-gym): move the grasp point by `displacement`
    /// (metres, world frame) in one control period with the hand pointing straight down,
    /// turned by `yaw` (radians) about the world's vertical from its current heading, and
    /// command the gripper with `gripper` (as [`Action::gripper`]). Turned into joint motion
    /// by inverse kinematics from the arm's measured pose, as position control: the joint
    /// targets the motors hold become the solution, whatever they were (so a command of zero
    /// holds the arm where it is); a target out of reach moves as far as the joints allow.
    ///
    /// Not [`World::joint_velocities_towards`], which adds its correction to the motors'
    /// targets: those run ahead of a lagging arm, and a displacement measured from the arm
    /// integrated on top of them made every closed loop oscillate (the arm swinging ±10 cm
    /// while carrying the box, #14).
    pub fn end_effector_action(&self, displacement: [f32; 3], yaw: f32, gripper: f32) -> Action {
        let tcp = self.tcp_pose();
        // The hand points down as Rz(heading) * Rx(pi), so its x axis is the heading.
        let x = tcp.rotation * Vector::X;
        let heading = x.y.atan2(x.x);
        let rotation = Rotation::from_rotation_z(heading + yaw)
            * Rotation::from_rotation_x(std::f32::consts::PI);
        let target = Pose::from_parts(tcp.translation + Vector::from_array(displacement), rotation);
        let correction = self.grasp_point_displacement(&target);
        let measured = self.state().joint_positions;
        let period = 1.0 / self.config.physics.control_hz;
        let velocities = std::array::from_fn(|j| {
            let goal =
                (measured[j] + correction[j]).clamp(self.robot.lower[j], self.robot.upper[j]);
            (goal - self.dynamic.arm_targets[j]) / period
        });
        Action {
            joint_velocities: self.within_velocity_limits(velocities),
            gripper,
        }
    }

    /// The arm's joint limits (lower, upper) and velocity limits, from the URDF.
    pub fn joint_limits(&self) -> ([f32; ARM_JOINTS], [f32; ARM_JOINTS], [f32; ARM_JOINTS]) {
        (
            self.robot.lower,
            self.robot.upper,
            self.robot.velocity_limits,
        )
    }
}
