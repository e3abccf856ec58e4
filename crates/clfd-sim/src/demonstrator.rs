//! The scripted demonstrator: approach, descend, close, lift (the pick stage ends with the
//! lift), carry above the goal, lower, open so the box drops onto the plane, retreat.
//!
//! Each control step it moves the grasp point a bounded distance along a straight line to
//! the current waypoint, solves inverse kinematics (Rapier's damped least squares on the
//! multibody) for the hand pose there, and commands the joint velocities that reach it in
//! one control period.

use rapier3d::prelude::*;

use crate::world::{Action, State, World};
use crate::SimError;

/// Heights above the table (metres) of the demonstrator's waypoints.
const HOVER_HEIGHT: f32 = 0.12;
const CARRY_HEIGHT: f32 = 0.16;
/// How far above the goal plane the box bottom is when the gripper opens.
const RELEASE_CLEARANCE: f32 = 0.012;
/// Grasp-point speed limit, m/s.
const MAX_SPEED: f32 = 0.25;
/// Grasp-point speed limit near the box and the goal, m/s.
const SLOW_SPEED: f32 = 0.08;
/// A waypoint counts as reached within this distance.
const REACHED: f32 = 0.004;
/// Control steps spent closing and opening the gripper.
const GRIP_STEPS: u32 = 12;
/// Give up after this many control steps.
pub const MAX_DEMO_STEPS: u64 = 400;

/// The demonstrator's phase: its ground truth for phase classification and progression.
///
/// Each recorded step carries the phase whose command produced it (the reset state is
/// [`Phase::Approach`]). Once the retreat waypoint is reached the hand holds there while the
/// box settles; those steps stay [`Phase::Retreat`], since the command (waypoint and gripper)
/// is the retreat's own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    Approach,
    Descend,
    Close,
    Lift,
    Carry,
    Lower,
    Open,
    Retreat,
}

impl Phase {
    /// Every phase, in the order the script runs them.
    pub const ALL: [Phase; 8] = [
        Phase::Approach,
        Phase::Descend,
        Phase::Close,
        Phase::Lift,
        Phase::Carry,
        Phase::Lower,
        Phase::Open,
        Phase::Retreat,
    ];

    /// The lower-case name stored in `clfd.TaskState` (`approach`, ..., `retreat`).
    pub fn name(self) -> &'static str {
        clfd_data::PHASES[self.index()]
    }

    /// The phase of a stored name, if it is one.
    pub fn from_name(name: &str) -> Option<Phase> {
        Phase::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Position in [`Phase::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// A pick-and-place script over one episode; make a new one after each reset.
pub struct Demonstrator {
    phase: Phase,
    /// The retreat waypoint was reached: the script has finished.
    done: bool,
    phase_steps: u32,
    /// Hand orientation for the whole episode: pointing down, fingers across the box.
    grasp_rotation: Rotation,
    grasp_point: Vector,
    /// Finger opening at the previous step, to see when closing has finished.
    last_opening: f32,
}

/// What [`record_demo`] saw.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSummary {
    pub seed: u64,
    pub success: bool,
    /// Control steps recorded (states passed to the callback, the reset state included).
    pub steps: usize,
    /// First step whose stage is `Place`, if the box was ever lifted.
    pub stage_boundary: Option<usize>,
    /// Why the demo failed, when it did.
    pub failure: Option<String>,
}

fn yaw_of(q: [f32; 4]) -> f32 {
    let r = Rotation::from_xyzw(q[0], q[1], q[2], q[3]);
    let x = r * Vector::X;
    x.y.atan2(x.x)
}

impl Demonstrator {
    /// Plans the episode from the state after a reset.
    pub fn new(state: &State) -> Self {
        // The box is symmetric under quarter turns: take the grasp yaw nearest to the hand's.
        let box_yaw = yaw_of(state.box_rotation);
        let quarter = std::f32::consts::FRAC_PI_2;
        let yaw = box_yaw - quarter * (box_yaw / quarter).round();
        // Hand z pointing down (a half turn about x), then the yaw about world z. The Panda's
        // fingers close along hand y, so they close across the box's faces.
        let grasp_rotation =
            Rotation::from_rotation_z(yaw) * Rotation::from_rotation_x(std::f32::consts::PI);
        Self {
            phase: Phase::Approach,
            done: false,
            phase_steps: 0,
            grasp_rotation,
            grasp_point: Vector::from_array(state.box_position),
            last_opening: f32::INFINITY,
        }
    }

    /// Whether the script has finished (the box released and the hand retreated).
    pub fn done(&self) -> bool {
        self.done
    }

    /// The current phase: the one whose command the last [`Demonstrator::act`] returned.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    fn waypoint(&self, state: &State, world: &World) -> Vector {
        let cube = world.config().cube.size;
        let goal = Vector::from_array(state.goal_position);
        let plane_top = goal.z + world.config().goal.thickness / 2.0;
        let above = |p: Vector, h: f32| Vector::new(p.x, p.y, h);
        match self.phase {
            Phase::Approach => above(self.grasp_point, HOVER_HEIGHT),
            Phase::Descend | Phase::Close => self.grasp_point,
            Phase::Lift => above(self.grasp_point, CARRY_HEIGHT),
            Phase::Carry => above(goal, CARRY_HEIGHT),
            Phase::Lower | Phase::Open => above(goal, plane_top + RELEASE_CLEARANCE + cube / 2.0),
            Phase::Retreat => above(goal, CARRY_HEIGHT),
        }
    }

    fn gripper(&self) -> f32 {
        match self.phase {
            Phase::Approach | Phase::Descend | Phase::Open | Phase::Retreat => 1.0,
            Phase::Close | Phase::Lift | Phase::Carry | Phase::Lower => -1.0,
        }
    }

    /// The fingers have stopped moving on the box (or the longest wait has passed).
    fn gripper_settled(&mut self, state: &State) -> bool {
        let opening = state.finger_positions[0] + state.finger_positions[1];
        let still = (opening - self.last_opening).abs() < 2.0e-4;
        self.last_opening = opening;
        (self.phase_steps >= GRIP_STEPS / 2 && still) || self.phase_steps >= 4 * GRIP_STEPS
    }

    fn advance(&mut self, state: &State, reached: bool) {
        self.phase_steps += 1;
        let settled = self.gripper_settled(state);
        let next = match self.phase {
            Phase::Approach if reached => Phase::Descend,
            Phase::Descend if reached => Phase::Close,
            Phase::Close if settled => Phase::Lift,
            Phase::Lift if reached => Phase::Carry,
            Phase::Carry if reached => Phase::Lower,
            Phase::Lower if reached => Phase::Open,
            Phase::Open if self.phase_steps >= GRIP_STEPS => Phase::Retreat,
            Phase::Retreat if reached => {
                self.done = true;
                Phase::Retreat
            }
            phase => phase,
        };
        if next != self.phase {
            self.phase = next;
            self.phase_steps = 0;
        }
    }

    /// The action for this control step.
    pub fn act(&mut self, world: &World) -> Action {
        let state = world.state();
        let dt = 1.0 / world.config().physics.control_hz;
        let tcp = Vector::from_array(state.tcp_position);
        let waypoint = self.waypoint(&state, world);
        let reached = (waypoint - tcp).length() < REACHED;
        self.advance(&state, reached);
        let waypoint = self.waypoint(&state, world);
        let to_go = waypoint - tcp;
        let speed = match self.phase {
            Phase::Descend | Phase::Lower => SLOW_SPEED,
            _ => MAX_SPEED,
        };
        let step = to_go.clamp_length_max(speed * dt);
        let target_tcp = Pose::from_parts(tcp + step, self.grasp_rotation);
        Action {
            joint_velocities: world.joint_velocities_towards(&target_tcp),
            gripper: self.gripper(),
        }
    }
}

/// Resets `world` with `seed` and runs the demonstrator until it finishes or gives up, calling
/// `on_step` with the world after the reset and after every control step, with the action
/// that led there (`None` for the reset state) and the demonstrator's [`Phase`] then.
pub fn record_demo(
    world: &mut World,
    seed: u64,
    mut on_step: impl FnMut(&World, &State, Option<&Action>, Phase) -> Result<(), SimError>,
) -> Result<DemoSummary, SimError> {
    let mut state = world.reset(seed);
    on_step(world, &state, None, Phase::Approach)?;
    let mut demonstrator = Demonstrator::new(&state);
    let mut steps = 1;
    let mut stage_boundary = None;
    let mut settle = 0;
    while state.step < MAX_DEMO_STEPS {
        let action = demonstrator.act(world);
        state = world.step(&action)?;
        on_step(world, &state, Some(&action), demonstrator.phase())?;
        if stage_boundary.is_none() && state.stage == crate::Stage::Place {
            stage_boundary = Some(steps);
        }
        steps += 1;
        if demonstrator.done() {
            settle += 1;
            if state.success || settle > 20 {
                break;
            }
        }
    }
    let failure = if state.success {
        None
    } else if stage_boundary.is_none() {
        Some("the box was never lifted".to_owned())
    } else if !demonstrator.done() {
        Some(format!(
            "the script did not finish in {MAX_DEMO_STEPS} steps"
        ))
    } else {
        Some(format!(
            "the box did not come to rest on the goal (box at {:?}, goal at {:?})",
            state.box_position, state.goal_position
        ))
    };
    Ok(DemoSummary {
        seed,
        success: state.success,
        steps,
        stage_boundary,
        failure,
    })
}
