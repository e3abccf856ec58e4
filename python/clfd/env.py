"""Goal-conditioned Gymnasium environment over the Rust world: ``clfd/PandaPickPlace-v0``.

    >>> import gymnasium as gym, clfd.env
    >>> env = gym.make("clfd/PandaPickPlace-v0", encoder="runs/clfd-tcn-s0/best.pt",
    ...                demos="data/demos", stage="pick", camera="front")

Observations follow Gymnasium-Robotics' convention, a dict of

- ``observation``: the features (the 32-d embedding of the current image from ``camera``; for
  the oracle goals the box and gripper positions instead), 7 joint angles, 7 joint velocities
  and the gripper opening;
- ``achieved_goal``: the current embedding (oracle: the box position; ``reach``: the gripper);
- ``desired_goal``: the embedding of the last frame of the current stage in the episode's
  demonstration, from the same camera (oracle: that frame's box position).

Each episode is judged against one demonstration of the task in its own scene (a
:class:`Scene`; its seed gives the box and goal positions, so the goal frame is reachable):

- ``scenes="scripted"`` (default): the scripted demonstrator run on a fresh seed
  (``Sim.scripted_demo``: the same run ``clfd gen-demos`` would record for that seed), a new
  scene every episode drawn from ``[TRAINING_SEEDS, EVAL_SEEDS)``, or ``seeds`` in turn
  (evaluation takes ``EVAL_SEEDS``, ``EVAL_SEEDS + 1``, ...); its goal frame rendered and
  encoded here. This is how an agent trains on as many scenes as it has episodes, and is
  judged on scenes it never saw;
- ``scenes="demos"``: one of the data set's ``goal_split`` demos (test split), its goal frame
  read from the store.

The settings are an :class:`EnvConfig` (``config=``, or its fields as keywords); the goal
(``goal=``) is a :class:`Goal` object: its desired goal of a scene, achieved goal of a state
and success test.

``pick`` starts from the reset, ``place`` from the demonstration's state at the stage boundary
with the box in the gripper (a data set's demo is replayed in the simulator, which is
deterministic, to get there). ``reward = -||achieved - desired||`` (``sparse``:
``-1`` until within ``threshold``). ``info["is_success"]`` is the task's own success test, the
world's: :func:`stage_success` (pick: the box held with its bottom 2 cm clear of the table, the
same test that switches the world to the place stage; place: the box at rest on the goal
plane, released). The goal frame of each stage passes it.

Actions (``actions=``), all in [-1, 1], the gripper last (-1 closes, +1 opens):

- ``end_effector`` (default): the grasp point's displacement per step, x, y, z in the world
  frame as a fraction of ``ee_step`` metres, then (with ``yaw=True``, the default) the turn of
  the downward-pointing hand about the vertical as a fraction of ``yaw_step`` radians. The
  world's own inverse kinematics (the scripted demonstrator's) turns it into joint velocities;
  the target is kept inside the workspace above the table. This is the convention of
  Gymnasium-Robotics' Fetch tasks and panda-gym.
- ``joint``: 7 joint velocities as a fraction of ``max_speed`` times the URDF limits: the
  paper's setting (its actions are the 7 joint velocities and the gripper).

Episodes are ``max_steps`` long; by default 1.5x the longest demonstrated stage in the data set
(:func:`episode_steps`), which the environment also reports as ``spec.max_episode_steps``.
``reset(options={"demo": i})`` starts from demo ``i``'s scene, ``reset(options={"seed": s})``
from the scripted scene of seed ``s``; :func:`demo_transitions` replays an episode's
demonstration through this environment's actions (to seed a replay buffer).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import os
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from clfd import DataError, InvalidInputError, _native, data
from clfd.config import PRECISIONS
from clfd.data import DemoStore, check_generator
from clfd.embed import Encoder
from clfd.flags import check_choices, choice
from clfd.sampling import FrameIndex

__all__ = [
    "ACTIONS",
    "DISTANCES",
    "GOALS",
    "EnvConfig",
    "Goal",
    "GOAL_EMBEDDINGS",
    "OBSERVATIONS",
    "STAGES",
    "EVAL_SEEDS",
    "SCENES",
    "TRAINING_SEEDS",
    "VALIDATION_SEEDS",
    "PandaPickPlaceEnv",
    "Scene",
    "VectorPandaEnv",
    "Transition",
    "demo_transitions",
    "episode_steps",
    "follow_demos",
    "goal_frames",
    "make_vector_env",
    "stage_success",
]

STAGES = ("pick", "place")
GOALS = ("embedding", "box", "reach")
# What the policy observes beside the joints and gripper: "goal" follows the goal (the
# embedding for goal="embedding", else the oracle's box and grasp point), "embedding" the
# current image's embedding, "state" the oracle's features and the goal pad's position (what
# XIRL's state-based agents observe). With one observation for every agent of a comparison,
# only the reward differs (#29).
OBSERVATIONS = ("goal", "embedding", "state")
# The embedding goal and its distance: the paper's (the episode's own demonstration's
# stage-end frame, raw embeddings, reward -distance) or XIRL's (Zakka et al. 2021,
# compute_goal_embedding.py and DistanceToGoalLearnedVisualReward: the mean of the training
# demos' last-frame embeddings, one goal for every episode, reward -scale * distance). Ours
# differs from XIRL in taking the stage's end frame (the pick stage's end is the boundary, not
# the demo's last frame), in optionally L2-normalising (the geometry our losses train in) and in
# the scale, 1 / the mean distance of the training demos' stage-start frames to the goal, so
# that a start state is rewarded about -1.
GOAL_EMBEDDINGS = ("demo", "mean")
DISTANCES = ("raw", "normalised")
ACTIONS = ("end_effector", "joint")
SCENES = ("demos", "scripted")
REWARDS = ("dense", "sparse")
# First seeds of the scripted scenes: training episodes draw theirs from [TRAINING_SEEDS,
# EVAL_SEEDS), evaluation takes EVAL_SEEDS, EVAL_SEEDS + 1, ..., and a run that selects its
# policy on the held-out curve measures that curve on VALIDATION_SEEDS, VALIDATION_SEEDS + 1,
# ... (apart from the test scenes); a data set's seeds count up from `clfd gen-demos --seed`
# (0), so no range meets another.
TRAINING_SEEDS = 1 << 40
EVAL_SEEDS = 1 << 41
VALIDATION_SEEDS = EVAL_SEEDS + (1 << 40)
ENV_ID = "clfd/PandaPickPlace-v0"
# Where end-effector actions may take the grasp point (metres, world frame): the reachable
# part of the table in front of the robot, from the fingertips touching it to 50 cm above
# (the start pose holds the grasp point 49 cm up).
WORKSPACE_LOW = np.array([0.25, -0.38, 0.005])
WORKSPACE_HIGH = np.array([0.78, 0.38, 0.5])


@dataclass
class EnvConfig:
    """The environment's settings: what it is asked, whatever builds it (``clfd rl``'s
    :class:`clfd.rl.RLConfig` takes its flags and defaults from here)."""

    stage: str = choice("pick", STAGES)
    """the stage to learn"""
    scenes: str = choice("scripted", SCENES)
    """training scenes: scripted (a fresh seed each episode) or the test demos'"""
    goal: str = choice("embedding", GOALS)
    """embedding, box (oracle: the true box position) or reach (easy: the gripper to the box)"""
    observation: str = choice("goal", OBSERVATIONS)
    """what the policy sees: goal (the embedding, or for an oracle its box and grasp point),
    embedding, or state (box, grasp point, goal pad: the same for every agent, so only the
    reward differs)"""
    goal_embedding: str = choice("demo", GOAL_EMBEDDINGS)
    """the embedding goal: demo (the episode's demonstration's stage end, the paper's) or mean
    (of the training demos' stage ends, XIRL's; reward scaled so a start is about -1)"""
    distance: str = choice("raw", DISTANCES)
    """embedding distance on raw or L2-normalised embeddings (the geometry the losses train in)"""
    camera: str = "front"
    """the camera the encoder sees"""
    precision: str = choice("auto", PRECISIONS)
    """the encoder's arithmetic: auto is bf16 on CPUs with AMX or AVX512-BF16 and on GPUs
    (8 vector envs' images encode 1.8x faster on a Zen 4), else fp32"""
    reward: str = choice("dense", REWARDS)
    """dense: -||achieved - desired||; sparse: -1 until within the threshold"""
    threshold: float | None = field(default=None, metadata={"cli": False})
    """the sparse reward's distance (None: 0.05 m for the oracle goals, 1.0 for embeddings)"""
    actions: str = choice("end_effector", ACTIONS)
    """end_effector (as Fetch and panda-gym) or joint velocities (the paper's)"""
    yaw: bool = True
    """end-effector actions turn the hand about the vertical too"""
    max_steps: int = 0
    """steps per episode (default: 0, 1.5x the longest demonstrated stage)"""
    ee_step: float = field(default=0.02, metadata={"cli": False})
    """metres the grasp point moves at action 1"""
    yaw_step: float = field(default=0.1, metadata={"cli": False})
    """radians the hand turns at action 1"""
    max_speed: float = field(default=0.5, metadata={"cli": False})
    """joint actions: the fraction of the URDF's velocity limits at action 1"""
    goal_split: str = field(default="test", metadata={"cli": False})
    """the split whose demos are the scenes of scenes=demos"""
    embedding_dim: int = field(default=32, metadata={"cli": False})
    """the encoder's embedding size"""

    def validate(self) -> None:
        """Raises InvalidInputError for settings no environment can have."""
        check_choices(self)
        if self.max_steps < 0:
            raise InvalidInputError(
                f"max_steps must be 0 (from the demos) or more, got {self.max_steps}"
            )
        steps = {"ee_step": self.ee_step, "yaw_step": self.yaw_step, "max_speed": self.max_speed}
        if self.threshold is not None:
            steps["threshold"] = self.threshold
        for name, value in steps.items():  # a NaN was accepted until the first step
            if isinstance(value, bool) or not (
                isinstance(value, (int, float)) and math.isfinite(value) and value > 0
            ):
                raise InvalidInputError(f"{name} must be a positive number, got {value!r}")

    def resolved_observation(self) -> str:
        """The observation as the environment builds it: embedding, oracle or state."""
        if self.observation == "goal":
            return GOAL_KINDS[self.goal].observation
        return self.observation

    def needs_encoder(self) -> bool:
        return GOAL_KINDS[self.goal].needs_encoder or self.resolved_observation() == "embedding"


class Goal:
    """What an episode is rewarded for reaching: the desired goal of a scene, the achieved
    goal of a state, and the success test. One subclass per ``goal=`` value."""

    observation: ClassVar[str] = "oracle"
    """what ``observation="goal"`` means with this goal"""
    needs_encoder: ClassVar[bool] = False
    default_threshold: ClassVar[float] = 0.05

    def __init__(self, env: PandaPickPlaceEnv) -> None:
        self.env = env

    @property
    def dim(self) -> int:
        return 3

    def desired(self, scene: Scene) -> np.ndarray:
        raise NotImplementedError

    def achieved(self, state: dict[str, Any], embedding: np.ndarray | None) -> np.ndarray:
        return state["box_position"]

    def success(self, state: dict[str, Any], desired: np.ndarray) -> bool:
        return stage_success(self.env.stage, state)


class BoxGoal(Goal):
    """The oracle: the true box position at the stage's goal frame."""

    def desired(self, scene: Scene) -> np.ndarray:
        return scene.states["box_position"][scene.goal].astype(np.float32)


class ReachGoal(Goal):
    """The easy task: the gripper just above the box's start; success is being within the
    threshold of it."""

    def desired(self, scene: Scene) -> np.ndarray:
        return scene.states["box_position"][0].astype(np.float32) + np.float32([0, 0, 0.02])

    def achieved(self, state: dict[str, Any], embedding: np.ndarray | None) -> np.ndarray:
        return state["tcp_position"]

    def success(self, state: dict[str, Any], desired: np.ndarray) -> bool:
        return bool(np.linalg.norm(state["tcp_position"] - desired) < self.env.threshold)


class EmbeddingGoal(Goal):
    """The paper's: the embedding of the stage's goal frame from the encoder's camera (or, with
    ``goal_embedding="mean"``, XIRL's one goal for every episode), in the goal space."""

    observation: ClassVar[str] = "embedding"
    needs_encoder: ClassVar[bool] = True
    default_threshold: ClassVar[float] = 1.0

    @property
    def dim(self) -> int:
        return self.env.config.embedding_dim

    def desired(self, scene: Scene) -> np.ndarray:
        env = self.env
        if env._mean_goal is not None:
            return env._mean_goal
        assert env.encoder is not None
        if scene.demo is not None:
            frame = env.store.read_frame(scene.demo, scene.goal, env.camera)[None]
        else:
            assert scene.goal_snapshot is not None
            env.sim.restore(scene.goal_snapshot)
            frame = env._frame()
        return env._goal_space(env.encoder(frame)[0])

    def achieved(self, state: dict[str, Any], embedding: np.ndarray | None) -> np.ndarray:
        assert embedding is not None
        return self.env._goal_space(embedding)


GOAL_KINDS: dict[str, type[Goal]] = {"embedding": EmbeddingGoal, "box": BoxGoal, "reach": ReachGoal}


def _load_encoder(
    checkpoint: str | os.PathLike[str] | Encoder, embedding_dim: int, device: str, precision: str
) -> Encoder:
    """The encoder of ``checkpoint`` (or ``checkpoint`` itself, already loaded: the envs of a
    vector env share one), checked to give ``embedding_dim``-d embeddings. The environment
    encodes at 1 torch thread (``clfd rl`` sets it), in channels_last with batch norm folded
    into the convolutions, under bf16 where ``precision`` resolves to it: see
    :class:`clfd.embed.Encoder` for what was measured."""
    if isinstance(checkpoint, Encoder):
        encoder = checkpoint
    else:
        encoder = Encoder.load(checkpoint, device, precision=precision)
        encoder.optimize = True
    if encoder.embedding_dim != embedding_dim:
        raise InvalidInputError(
            f"encoder {checkpoint} gives {encoder.embedding_dim}-d "
            f"embeddings but the environment expects embedding_dim={embedding_dim}"
        )
    return encoder


def stage_success(stage: str, state: dict[str, Any]) -> bool:
    """Whether a world state (``Sim.state()`` or one row of ``DemoStore.states()``) has done
    ``stage``: pick, the box picked (held, 2 cm clear of the table: the world's own stage
    switch); place, the box at rest on the goal plane."""
    if stage == "pick":
        return bool(state["picked"])
    if stage == "place":
        return bool(state["success"])
    raise InvalidInputError(f"stage must be one of {', '.join(STAGES)}, got {stage!r}")


def episode_steps(store: DemoStore, stage: str, factor: float = 1.5) -> int:
    """Episode length for ``stage``: ``factor`` times its longest demonstration in the data
    set (the stage boundary for pick, the steps after it for place), rounded up."""
    lengths = [
        goal - start
        for demo, info in enumerate(store.demos())
        if info["has_robot_state"]
        for start, goal in [goal_frames(store, demo, stage)]
    ]
    if not lengths:
        raise DataError(f"{store.path}: no demos with robot state to take the episode length from")
    return math.ceil(factor * max(lengths))


def _yaw(quaternion: np.ndarray) -> np.ndarray:
    """Heading (radians) of the x axis of ``[x, y, z, w]`` quaternions (leading axes kept)."""
    x, y, z, w = np.moveaxis(np.asarray(quaternion, np.float64), -1, 0)
    return np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def _quarter(angle: np.ndarray) -> np.ndarray:
    """An angle folded into [-pi/4, pi/4): the box looks the same every quarter turn."""
    return (np.asarray(angle) + np.pi / 4) % (np.pi / 2) - np.pi / 4


def goal_frames(store: DemoStore, demo: int, stage: str) -> tuple[int, int]:
    """(start step, goal step) of ``stage`` in demo ``demo``. The stage boundary is the first
    state in which the box is picked: it is the pick stage's goal and the place stage's start;
    the place goal is the last frame (the box at rest on the goal)."""
    info = store.demos()[demo]
    return _stage_steps(int(info["stage_boundary"]), int(info["steps"]), stage)


def _stage_steps(boundary: int, steps: int, stage: str) -> tuple[int, int]:
    return (0, boundary) if stage == "pick" else (boundary, steps - 1)


@dataclasses.dataclass(frozen=True)
class Scene:
    """The demonstration an episode is judged against: one of the data set's demos
    (``demo`` its index) or the scripted demonstrator run on a fresh ``seed`` (``demo`` None,
    ``Sim.scripted_demo``). ``states`` are its arrays as ``DemoStore.states`` gives them,
    ``start`` and ``goal`` the stage's first and goal steps (:func:`goal_frames`);
    ``start_snapshot`` is the world at ``start`` for the place stage (None for pick, which
    starts from the reset), ``goal_snapshot`` the world at ``goal`` for a scripted scene (to
    render its goal frame; a data set's demo has the frame stored)."""

    seed: int
    demo: int | None
    states: dict[str, np.ndarray]
    start: int
    goal: int
    start_snapshot: bytes | None = None
    goal_snapshot: bytes | None = None


def dataset_robot(
    store: DemoStore, robot_urdf: str | os.PathLike[str] | None = "auto"
) -> str | None:
    """The robot URDF to simulate the demos of ``store`` with (``None``: the bundled Panda).

    ``"auto"`` takes the robot its manifest records (``clfd gen-demos`` records it; older data
    sets fall back to :func:`clfd.data.resolve_robot`). ``None``, ``""`` or ``"bundled"`` ask
    for the bundled Panda, a path for that URDF; either must be the recorded robot (same
    SHA-256), so a wrong robot is an error up front instead of a replay mismatch later.

    Raises:
        DataError: the recorded URDF is gone, or the asked-for robot is another one.
    """
    recorded = data.manifest(store).get("robot")
    if robot_urdf == "auto":
        if recorded is None:
            return data.resolve_robot("auto")
        urdf = recorded["urdf"]
        if urdf is not None and not pathlib.Path(urdf).is_file():
            raise DataError(
                f"{store.path} was made with robot {recorded['name']} from {urdf}, which is not "
                "there any more: pass robot_urdf (--robot-urdf) a copy of that URDF"
            )
    else:
        urdf = None if robot_urdf in (None, "", "bundled") else os.fspath(robot_urdf)  # type: ignore[arg-type]
    if recorded is not None:
        asked = _native.robot_info(urdf)
        if asked["urdf_sha256"] != recorded["urdf_sha256"]:
            made = recorded["urdf"] or "the bundled low-poly Panda"
            given = asked["urdf"] or "the bundled low-poly Panda"
            raise DataError(
                f"{store.path} was made with robot {recorded['name']} ({made}, sha256 "
                f"{recorded['urdf_sha256'][:12]}), not {asked['name']} ({given}, sha256 "
                f"{asked['urdf_sha256'][:12]}): leave robot_urdf at 'auto' to use the data "
                "set's robot"
            )
    return urdf


class PandaPickPlaceEnv(gym.Env):
    """See the module docstring. ``encoder`` is a checkpoint of ``clfd train`` (needed for the
    ``embedding`` goal), or the :class:`clfd.embed.Encoder` of another env of the same
    config, to share it; ``demos`` a data set of ``clfd gen-demos``, whose robot and scene
    the environment simulates (``robot_urdf``: see :func:`dataset_robot`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        demos: str | os.PathLike[str],
        *,
        encoder: str | os.PathLike[str] | Encoder | None = None,
        config: EnvConfig | None = None,
        seeds: Sequence[int] | None = None,
        robot_urdf: str | os.PathLike[str] | None = "auto",
        device: str = "cpu",
        render_mode: str | None = None,
        **settings: Any,
    ) -> None:
        """``config`` (default: :class:`EnvConfig`'s defaults), with any of its fields given
        as keywords on top (``stage="place"``); ``max_steps=None`` is 0, from the demos."""
        if settings.get("max_steps", 0) is None:
            settings["max_steps"] = 0
        unknown = sorted(set(settings) - {f.name for f in dataclasses.fields(EnvConfig)})
        if unknown:
            raise TypeError(f"PandaPickPlaceEnv got unknown settings {', '.join(unknown)}")
        config = dataclasses.replace(config or EnvConfig(), **settings)
        config.validate()
        if seeds is not None and (config.scenes != "scripted" or not len(seeds)):
            raise InvalidInputError("seeds needs scenes='scripted' and at least one seed")
        if config.needs_encoder() and encoder is None:
            raise InvalidInputError(
                f"goal={config.goal!r} with observation={config.observation!r} needs an "
                "encoder checkpoint (encoder=PATH)"
            )
        self.config = config
        stage, camera, goal_split = config.stage, config.camera, config.goal_split
        self.store = DemoStore(os.fspath(demos))
        check_generator(self.store)
        if camera not in self.store.cameras:
            raise InvalidInputError(
                f"camera {camera!r} is not in {demos} (it has {', '.join(self.store.cameras)})"
            )
        infos = self._infos = self.store.demos()
        self.goal_demos = FrameIndex(self.store, goal_split).demos
        no_state = [infos[d]["index"] for d in self.goal_demos if not infos[d]["has_robot_state"]]
        if no_state:
            raise DataError(
                f"{demos}: demos {no_state[:5]} have no robot state (imported video?): the "
                "environment needs simulated demos to reset to"
            )
        self.stage, self.camera, self.reward_type = stage, camera, config.reward
        self.goal = GOAL_KINDS[config.goal](self)
        self.observation = config.resolved_observation()  # embedding, oracle or state
        self.distance = config.distance
        self.reward_scale = 1.0  # XIRL's mean goal: 1 / the training demos' start distance
        self.scenes = config.scenes
        self.seeds = None if seeds is None else [int(x) for x in seeds]
        self.threshold = (
            config.threshold if config.threshold is not None else self.goal.default_threshold
        )
        self.max_steps = config.max_steps or episode_steps(self.store, stage)
        self.actions, self.yaw, self.max_speed = config.actions, config.yaw, config.max_speed
        self.ee_step, self.yaw_step = config.ee_step, config.yaw_step
        self.render_mode = render_mode
        self.robot_urdf = dataset_robot(self.store, robot_urdf)
        scene = data.manifest(self.store).get("scene")
        self.sim = _native.Sim(
            robot_urdf=self.robot_urdf,
            scene_json=json.dumps(scene) if scene is not None else None,
            seed=0,
        )
        _, _, self.velocity_limits = self.sim.joint_limits()
        self.encoder = (
            _load_encoder(encoder, config.embedding_dim, device, config.precision)  # type: ignore[arg-type]
            if config.needs_encoder()
            else None
        )
        self._mean_goal: np.ndarray | None = None
        if isinstance(self.goal, EmbeddingGoal) and config.goal_embedding == "mean":
            self._mean_goal, self.reward_scale = self._training_goal()
        # (scene, desired goal) per demo index or scripted seed; fresh random seeds are not kept.
        self._scenes: dict[tuple[str, int], tuple[Scene, np.ndarray]] = {}
        self.scene: Scene | None = None
        self._episodes = 0  # resets so far: the turn in ``seeds``

        goal_dim = self.goal.dim
        # Oracle features: box, grasp point, box relative to it, hand-to-box yaw; the state
        # adds the goal pad's position.
        feature_dim = {"embedding": config.embedding_dim, "oracle": 10, "state": 13}[
            self.observation
        ]
        box = lambda n: spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)  # noqa: E731
        self.observation_space = spaces.Dict(
            {
                "observation": box(feature_dim + 7 + 7 + 1),
                "achieved_goal": box(goal_dim),
                "desired_goal": box(goal_dim),
            }
        )
        self.action_dim = 8 if self.actions == "joint" else (5 if self.yaw else 4)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.action_dim,), dtype=np.float32)
        self._spec: gym.envs.registration.EnvSpec | None = None
        self._state: dict[str, Any] = {}
        self._desired = np.zeros(goal_dim, np.float32)
        self._steps = 0

    @property
    def spec(self) -> gym.envs.registration.EnvSpec | None:
        """``gym.make``'s spec, with ``max_episode_steps`` this environment's episode length
        (derived from the demos, so no fixed number can be registered)."""
        return self._spec

    @spec.setter
    def spec(self, value: gym.envs.registration.EnvSpec | None) -> None:
        if value is not None and value.max_episode_steps is None:
            value = dataclasses.replace(value, max_episode_steps=self.max_steps)
        self._spec = value

    # -- goals ---------------------------------------------------------------------------------

    def _demo_scene(self, demo: int) -> Scene:
        """Demo ``demo`` of the data set as a scene, checked against this simulator."""
        info = self._infos[demo]
        states = self.store.states(demo)
        start, goal = goal_frames(self.store, demo, self.stage)
        state = self.sim.reset(int(info["seed"]))
        if np.abs(state["box_position"] - states["box_position"][0]).max() > 1e-4:
            raise DataError(
                f"{self.store.path}: demo {info['index']}'s box starts at "
                f"{states['box_position'][0]} but seed {info['seed']} puts it at "
                f"{state['box_position']} here: the data set was made with another scene or "
                "robot (pass the same robot_urdf)"
            )
        snapshot = None
        if self.stage == "place":
            # Row t of a demo is the state after its action t (row 0 is the reset, with no
            # action): replay actions 1..start.
            for action in states["action"][1 : start + 1]:
                state = self.sim.step(np.ascontiguousarray(action, dtype=np.float32))
            drift = np.abs(state["joint_positions"] - states["joint_positions"][start]).max()
            if drift > 1e-3 or not state["grasped"]:
                raise DataError(
                    f"{self.store.path}: replaying demo {info['index']} to its stage boundary "
                    f"ends {drift:.4f} rad from the recorded state (grasped: "
                    f"{state['grasped']}): the data set was made with another scene or robot"
                )
            snapshot = self.sim.snapshot()
        return Scene(int(info["seed"]), demo, states, start, goal, start_snapshot=snapshot)

    def scripted_scene(self, seed: int) -> Scene | None:
        """The scripted demonstrator's run on ``seed`` as a scene; None where it fails the
        stage (the box never lifted for pick, not placed for place)."""
        run = self.sim.scripted_demo(int(seed))
        boundary = run["stage_boundary"]
        if boundary is None or (self.stage == "place" and not run["success"]):
            return None
        start, goal = _stage_steps(boundary, run["steps"], self.stage)
        boundary_snapshot = run["boundary_snapshot"]
        return Scene(
            int(seed),
            None,
            run["states"],
            start,
            goal,
            start_snapshot=boundary_snapshot if self.stage == "place" else None,
            goal_snapshot=boundary_snapshot if self.stage == "pick" else run["last_snapshot"],
        )

    def _goal_space(self, embeddings: np.ndarray) -> np.ndarray:
        """Embeddings as goals: L2-normalised along the last axis with ``distance="normalised"``."""
        embeddings = np.asarray(embeddings, np.float32)
        if self.distance == "raw":
            return embeddings
        norms = np.linalg.norm(embeddings, axis=-1, keepdims=True)
        return (embeddings / np.maximum(norms, 1e-12)).astype(np.float32)

    def _stage_ends(self, demos: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """The embeddings (in the goal space) of the stage's first and last frame in each of
        ``demos``."""
        assert self.encoder is not None
        starts, ends = [], []
        for demo in demos:
            start, end = goal_frames(self.store, demo, self.stage)
            starts.append(self.store.read_frame(demo, start, self.camera))
            ends.append(self.store.read_frame(demo, end, self.camera))
        return (
            self._goal_space(self.encoder(np.stack(starts))),
            self._goal_space(self.encoder(np.stack(ends))),
        )

    def _training_goal(self) -> tuple[np.ndarray, float]:
        """XIRL's goal: the mean over the training demos of their stage-end frame's embedding
        (in the goal space), and the reward scale that makes a stage start about -1."""
        start, ends = self._stage_ends(FrameIndex(self.store, "train").demos)
        goal = self._goal_space(ends.mean(0))
        scale = 1.0 / max(float(np.linalg.norm(start - goal, axis=-1).mean()), 1e-6)
        return goal, scale

    def mean_goal_contrast(self) -> float:
        """How well XIRL's one goal tells a held-out demo's stage end from its start: the mean
        over the demos outside the training split of ``d(end, goal) / d(start, goal)`` in the
        goal space. 0: every end is the goal; 1: the goal is as far from the ends as from the
        starts, so its reward does not say where the stage ends (the paper's goal, each
        scene's own stage end, is 0 on its own demo by construction)."""
        if self._mean_goal is None:
            raise InvalidInputError("mean_goal_contrast needs goal_embedding='mean'")
        held_out = [
            d
            for d, info in enumerate(self._infos)
            if info["split"] != "train" and info["has_robot_state"]
        ]
        if not held_out:
            raise DataError(f"{self.store.path}: no demos outside the training split")
        starts, ends = self._stage_ends(held_out)
        to_end = np.linalg.norm(ends - self._mean_goal, axis=-1)
        to_start = np.linalg.norm(starts - self._mean_goal, axis=-1)
        return float(np.mean(to_end / np.maximum(to_start, 1e-12)))

    def _desired_goal(self, scene: Scene) -> np.ndarray:
        return self.goal.desired(scene)

    def _scene_for(self, options: dict[str, Any] | None) -> tuple[Scene, np.ndarray]:
        """(scene, desired goal) of the next episode: ``options["demo"]`` or
        ``options["seed"]`` if given, else a random goal demo (``scenes="demos"``) or a
        random scripted seed (``scenes="scripted"``: ``seeds`` in turn, else a fresh one)."""
        options = options or {}
        if "demo" in options:
            demo = int(options["demo"])
            if demo not in self.goal_demos:
                raise InvalidInputError(
                    f"demo {demo} is not one of the goal demos {self.goal_demos}"
                )
            key = ("demo", demo)
        elif "seed" in options:
            key = ("seed", int(options["seed"]))
        elif self.scenes == "demos":
            key = ("demo", self.goal_demos[int(self.np_random.integers(len(self.goal_demos)))])
        elif self.seeds is not None:
            key = ("seed", self.seeds[self._episodes % len(self.seeds)])
        else:
            # A fresh scene every episode; the few seeds whose script fails are redrawn.
            for _ in range(20):
                seed = TRAINING_SEEDS + int(self.np_random.integers(EVAL_SEEDS - TRAINING_SEEDS))
                scene = self.scripted_scene(seed)
                if scene is not None:
                    return scene, self._desired_goal(scene)
            raise RuntimeError(f"the scripted demonstrator failed the {self.stage} stage 20 times")
        if key not in self._scenes:
            if key[0] == "demo":
                scene = self._demo_scene(key[1])
            else:
                found = self.scripted_scene(key[1])
                if found is None:
                    raise InvalidInputError(
                        f"the scripted demonstrator fails the {self.stage} stage with seed "
                        f"{key[1]}: no goal to make from it"
                    )
                scene = found
            self._scenes[key] = (scene, self._desired_goal(scene))
        return self._scenes[key]

    # -- Gymnasium API -------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        self.scene, self._desired = self._scene_for(options)
        self._episodes += 1
        if self.scene.start_snapshot is None:
            self._state = self.sim.reset(self.scene.seed)
        else:
            self._state = self.sim.restore(self.scene.start_snapshot)
        self._steps = 0
        obs = self._observe()
        return obs, self._info(obs)

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        self._advance(action)
        obs, reward, truncated, info = self._outcome(*self._features())
        return obs, reward, False, truncated, info

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray | float:
        """Vectorised over leading axes (HER relabels whole batches)."""
        distance = np.linalg.norm(
            np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1
        ).astype(np.float32)
        if self.reward_type == "sparse":
            return -(distance > self.threshold).astype(np.float32)
        return (-self.reward_scale * distance).astype(np.float32)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        # The generator's default resolution: the pad and the box are a few pixels at 64.
        return self.sim.render([self.camera], _native.generate_defaults()["resolution"])[0]

    # -- internals -----------------------------------------------------------------------------

    def _success(self) -> bool:
        return self.goal.success(self._state, self._desired)

    def _info(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        assert self.scene is not None
        demo = -1 if self.scene.demo is None else self.scene.demo
        return {
            "is_success": self._success(),
            "demo": demo,
            "scene_seed": self.scene.seed,
            "step": self._steps,
        }

    def _advance(self, action: np.ndarray) -> None:
        """Checks and scales one action and steps the physics with it."""
        try:
            action = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError):
            raise InvalidInputError(
                f"action must be {self.action_dim} numbers, got {str(action)[:80]!r}"
            ) from None
        if action.shape != (self.action_dim,):
            raise InvalidInputError(
                f"action must have shape ({self.action_dim},), got {action.shape}"
            )
        if not np.isfinite(action).all():
            raise InvalidInputError(f"action has NaN or inf values: {action}")
        action = np.clip(action, -1.0, 1.0)
        if self.actions == "joint":
            command = np.empty(8, np.float32)
            command[:7] = action[:7] * self.max_speed * self.velocity_limits
            command[7] = action[7]
        else:
            tcp = self._state["tcp_position"]
            target = np.clip(tcp + action[:3] * self.ee_step, WORKSPACE_LOW, WORKSPACE_HIGH)
            turn = action[3] * self.yaw_step if self.yaw else 0.0
            command = self.sim.end_effector_action(np.float32([*(target - tcp), turn, action[-1]]))
        self._state = self.sim.step(command)
        self._steps += 1

    def _frame(self) -> np.ndarray:
        """``1 x H x W x 3``: the encoder's camera at the data set's resolution."""
        return self.sim.render([self.camera], self.store.width)

    def _features(self, embedding: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(observation features, achieved goal) of the current state; ``embedding``: the
        current frame's, when the caller encoded it (the vector env encodes all at once)."""
        s = self._state
        if self.encoder is not None and embedding is None:
            embedding = self.encoder(self._frame())[0]
        if self.observation == "embedding":
            features = embedding
        else:
            box, tcp = s["box_position"], s["tcp_position"]
            turn = _quarter(_yaw(s["box_rotation"]) - _yaw(s["tcp_rotation"]))
            parts = [box, tcp, box - tcp, [turn]]
            if self.observation == "state":
                parts.append(s["goal_position"])
            features = np.concatenate(parts).astype(np.float32)
        achieved = self.goal.achieved(s, embedding)
        return np.asarray(features, np.float32), np.asarray(achieved, np.float32)

    def _observe(self) -> dict[str, np.ndarray]:
        return self._observation(*self._features())

    def _observation(self, features: np.ndarray, achieved: np.ndarray) -> dict[str, np.ndarray]:
        s = self._state
        gripper = np.float32([s["finger_positions"].sum()])
        observation = np.concatenate(
            [features, s["joint_positions"], s["joint_velocities"], gripper]
        ).astype(np.float32)
        return {
            "observation": observation,
            "achieved_goal": np.asarray(achieved, np.float32),
            "desired_goal": self._desired.copy(),
        }

    def _outcome(
        self, features: np.ndarray, achieved: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, dict[str, Any]]:
        """(observation, reward, truncated, info) after a step, from the state's features."""
        obs = self._observation(features, achieved)
        info = self._info(obs)
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        return obs, reward, self._steps >= self.max_steps, info


Transition = tuple[
    dict[str, np.ndarray], np.ndarray, float, dict[str, np.ndarray], dict[str, Any], np.ndarray
]
"""``(obs, action, reward, next_obs, info, expert_action)``"""


def demo_transitions(
    env: PandaPickPlaceEnv,
    options: dict[str, Any] | None = None,
    hold: int = 10,
    tolerance: float = 0.01,
    noise: float = 0.0,
    rng: np.random.Generator | None = None,
) -> list[Transition]:
    """The stage of the scene ``env.reset(options=options)`` picks (a goal demo, or a
    scripted scene: see :class:`Scene`) replayed through ``env``'s own actions: ``(obs,
    action, reward, next_obs, info, expert_action)`` per step, real transitions of this
    environment (its rendering, encoder and rewards), to seed a replay buffer (Nair et al.
    2018). :func:`follow_demos` replays several envs' scenes together.

    With ``noise`` the executed ``action`` is the expert's plus Gaussian noise of that standard
    deviation (clipped to [-1, 1]) while ``expert_action`` stays the tracker's correction: the
    demos then also show how to get back on the path (DART, Laskey et al. 2017), which a
    cloned policy needs once it drifts.

    Each step's action is the demo's own motion over its next row plus half the distance to
    the demo's current row (closed-loop; a full correction oscillates with the arm's lag):
    end-effector actions move the grasp point (the hand turned to the box), joint actions the
    joints; the gripper gets the demo's command. The demo advances one row per
    step once the grasp point is within ``tolerance`` metres of the row's (the arm lags the
    demonstrator's commands, so a strict clock would close the gripper early). Once the stage
    succeeds the demo goes on for ``hold`` more rows (pick: lifting a little higher), then its
    target stays put until ``env.max_steps``: success is judged at the episode's end, so the
    demos show keeping it.
    """
    obs, _ = env.reset(options=options)
    vec = VectorPandaEnv([env])
    try:
        return follow_demos(vec, [obs], [noise], rng, hold=hold, tolerance=tolerance)[0]
    finally:
        vec.close()


def follow_demos(
    vec: VectorPandaEnv,
    observations: list[dict[str, np.ndarray]],
    noises: list[float],
    rng: np.random.Generator | None = None,
    hold: int = 10,
    tolerance: float = 0.01,
) -> list[list[Transition]]:
    """:func:`demo_transitions` of the first ``len(observations)`` envs of ``vec`` together,
    each from its current scene, just reset (``observations``: their reset observations), in
    lockstep with one encoder call per step; ``noises[i]`` is env ``i``'s action noise."""
    followers = [_DemoFollower(env, hold, tolerance) for env in vec.envs[: len(observations)]]
    episodes: list[list[Transition]] = [[] for _ in followers]
    observations = list(observations)
    for _ in range(vec.envs[0].max_steps):
        experts = [follower.expert_action() for follower in followers]
        actions = []
        for expert, noise in zip(experts, noises, strict=True):
            if noise:
                jitter = (rng or np.random.default_rng()).normal(0.0, noise, expert.shape)
                expert = np.clip(expert + jitter, -1.0, 1.0).astype(np.float32)
            actions.append(expert)
        outcomes = vec.step_without_reset(np.stack(actions))
        for i, (next_obs, reward, _, info) in enumerate(outcomes):
            episodes[i].append(
                (observations[i], actions[i], float(reward), next_obs, info, experts[i])
            )
            followers[i].update(info)
            observations[i] = next_obs
        if all(truncated for _, _, truncated, _ in outcomes):
            break
    return episodes


class _DemoFollower:
    """The expert of :func:`demo_transitions` for one env: its action from the env's state
    and the scene's demo, and the demo row it tracks."""

    def __init__(self, env: PandaPickPlaceEnv, hold: int, tolerance: float) -> None:
        assert env.scene is not None
        self.env, self.hold, self.tolerance = env, hold, tolerance
        self.states = env.scene.states
        self.last = len(self.states["tcp_position"]) - 1  # beyond the goal: the demo lifts on
        self.dt = 1.0 / env.sim.control_hz()
        self.row, self.held = env.scene.start + 1, 0  # held: steps since the stage succeeded

    def expert_action(self) -> np.ndarray:
        env, states, row = self.env, self.states, self.row
        s = env._state
        action = np.empty(env.action_dim, np.float32)
        if env.actions == "joint":
            q = states["joint_positions"]
            speed = (q[row] - q[row - 1] + 0.5 * (q[row - 1] - s["joint_positions"])) / self.dt
            action[:7] = speed / (env.max_speed * env.velocity_limits)
        else:
            # The demo's own motion, plus half the error (a full correction oscillates).
            tcp = states["tcp_position"]
            motion = tcp[row] - tcp[row - 1] + 0.5 * (tcp[row - 1] - s["tcp_position"])
            action[:3] = motion / env.ee_step
            if env.yaw:
                # Pick: turn to the box. Place: keep the heading; the held box turns with the
                # hand, so turning to it never ends (the hand spun while carrying it).
                turn = _quarter(_yaw(s["box_rotation"]) - _yaw(s["tcp_rotation"]))
                action[3] = turn / env.yaw_step if env.stage == "pick" else 0.0
        action[-1] = states["action"][row][7]
        return np.clip(action, -1.0, 1.0)

    def update(self, info: dict[str, Any]) -> None:
        """After a step: the next row once the grasp point is close to this one."""
        target = self.states["tcp_position"][self.row]
        distance = np.linalg.norm(self.env._state["tcp_position"] - target)
        self.held += bool(self.held or info["is_success"])
        if distance < self.tolerance and self.held <= self.hold:
            self.row = min(self.row + 1, self.last)


def make_vector_env(demos: str | os.PathLike[str], num_envs: int, **kwargs: Any) -> VectorPandaEnv:
    """``num_envs`` environments stepped together, sharing one encoder; each core steps,
    renders and encodes (in one batch) its share of them. Also ``gym.make_vec(ENV_ID, num_envs,
    vectorization_mode="vector_entry_point", ...)``."""
    if num_envs < 1:
        raise InvalidInputError(f"num_envs must be at least 1, got {num_envs}")
    first = PandaPickPlaceEnv(demos, **kwargs)
    if first.encoder is not None:
        kwargs["encoder"] = first.encoder
    return VectorPandaEnv(
        [first] + [PandaPickPlaceEnv(demos, **kwargs) for _ in range(num_envs - 1)]
    )


class VectorPandaEnv(gym.vector.VectorEnv):
    """Several :class:`PandaPickPlaceEnv` stepped in lockstep, a Gymnasium ``VectorEnv``: it
    returns what ``gym.vector.SyncVectorEnv(..., autoreset_mode=SAME_STEP)`` of the same
    environments returns (a test checks it step by step), but steps them on every core and
    encodes the images of each core's share in one batch (the encoder is where the time
    goes). A finished episode resets in the same step; its last observation and info are in
    ``infos["final_obs"]`` / ``["final_info"]``."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, envs: Sequence[PandaPickPlaceEnv]) -> None:
        self.envs = list(envs)
        self.num_envs = len(self.envs)
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.max_steps = self.envs[0].max_steps
        self._workers = min(self.num_envs, len(os.sched_getaffinity(0)))
        self._pool = concurrent.futures.ThreadPoolExecutor(self._workers, "clfd-env")

    def close(self, **kwargs: Any) -> None:
        self._pool.shutdown()
        super().close(**kwargs)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        seeds = (
            [None if seed is None else seed + i for i in range(self.num_envs)]
            if seed is None or isinstance(seed, int)
            else list(seed)
        )
        if len(seeds) != self.num_envs:
            raise InvalidInputError(f"seed must be an int or {self.num_envs} seeds, got {seed!r}")
        infos: dict[str, Any] = {}
        observations = []
        for i, (env, env_seed) in enumerate(zip(self.envs, seeds, strict=True)):
            obs, info = env.reset(seed=env_seed, options=options)
            observations.append(obs)
            infos = self._add_info(infos, info, i)
        return self.stack(observations), infos

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions, dtype=np.float32)
        expected = (self.num_envs, *self.single_action_space.shape)
        if actions.shape != expected:
            raise InvalidInputError(f"actions must have shape {expected}, got {actions.shape}")
        infos: dict[str, Any] = {}
        observations, rewards, truncations = [], [], []
        for i, (env, (obs, reward, truncated, info)) in enumerate(
            zip(self.envs, self.step_without_reset(actions), strict=True)
        ):
            if truncated:
                infos = self._add_info(infos, {"final_obs": obs, "final_info": info}, i)
                obs, info = env.reset()
            infos = self._add_info(infos, info, i)
            observations.append(obs)
            rewards.append(reward)
            truncations.append(truncated)
        truncated = np.array(truncations, np.bool_)
        return (
            self.stack(observations),
            np.array(rewards, np.float64),
            np.zeros_like(truncated),
            truncated,
            infos,
        )

    def step_without_reset(
        self, actions: np.ndarray
    ) -> list[tuple[dict[str, np.ndarray], float, bool, dict[str, Any]]]:
        """The first ``len(actions)`` envs stepped in lockstep, none reset at its episode's
        end: ``(obs, reward, truncated, info)`` of each (what evaluation runs, a batch of
        held-out scenes at a time)."""
        envs = self.envs[: len(actions)]
        # Each of the pool's threads (one per core) steps, renders and encodes its share of
        # the envs, the simulator and torch letting go of the GIL. Before, one pool pass did
        # the physics and rendering of all envs, then one encoder call on all images ran its
        # convolutions on one core while the other waited: with torch on 1 thread, as `clfd
        # rl` runs, 1.8-2.0x now (with the fused, channels_last encoder; python -m
        # clfd.bench.env, 8 envs, TCN encoder, Zen 3 fp32: 232-279 against 109-143 steps/s).
        shares = [s for s in np.array_split(np.arange(len(envs)), self._workers) if len(s)]
        stepped = self._pool.map(
            lambda share: _step_share([envs[i] for i in share], actions[share]), shares
        )
        return [outcome for share in stepped for outcome in share]

    def stack(self, observations: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        """Observations of single envs as one batched observation."""
        return {k: np.stack([o[k] for o in observations]) for k in self.single_observation_space}


def _step_share(
    envs: Sequence[PandaPickPlaceEnv], actions: np.ndarray
) -> list[tuple[dict[str, np.ndarray], float, bool, dict[str, Any]]]:
    """Physics, rendering and one encoder call (all their images in one batch) of some envs
    of a vector env."""
    for env, action in zip(envs, actions, strict=True):
        env._advance(action)
    encoder = envs[0].encoder
    if encoder is None:
        features = [env._features() for env in envs]
    else:
        embeddings = encoder(np.concatenate([env._frame() for env in envs]))
        features = [env._features(e) for env, e in zip(envs, embeddings, strict=True)]
    return [env._outcome(*f) for env, f in zip(envs, features, strict=True)]


def _make_vector(num_envs: int = 1, **kwargs: Any) -> VectorPandaEnv:
    """``gym.make_vec``'s vector entry point (it passes ``num_envs`` first)."""
    kwargs.pop("render_mode", None)
    return make_vector_env(kwargs.pop("demos"), num_envs, **kwargs)


# Gymnasium's passive checker is off: a refused first reset (``seed=-1``) left it without the
# reset's data, and every later step then failed inside it with "cannot unpack non-iterable
# NoneType" (a Gymnasium bug). The env passes gymnasium's and SB3's full checkers (tested).
gym.register(
    ENV_ID,
    entry_point="clfd.env:PandaPickPlaceEnv",
    vector_entry_point="clfd.env:_make_vector",
    disable_env_checker=True,
)
