"""Goal-conditioned Gymnasium environment over the Rust world: ``clfd/PandaPickPlace-v0``.

    >>> import gymnasium as gym, clfd.env
    >>> env = gym.make("clfd/PandaPickPlace-v0", encoder="runs/clfd-tcn-s0/best.pt",
    ...                demos="data/demos", stage="pick", camera="front")

Observations follow Gymnasium-Robotics' convention, a dict of

- ``observation``: the features (the 32-d embedding of the current image from ``camera``; for
  the oracle goals the box and gripper positions instead), 7 joint angles, 7 joint velocities
  and the gripper opening;
- ``achieved_goal``: the current embedding (oracle: the box position; ``reach``: the gripper);
- ``desired_goal``: the embedding of the last frame of the current stage in a held-out demo
  (test split of ``demos``), from the same camera (oracle: that frame's box position).

Each episode replays one held-out demo's scene (its seed gives the box and goal positions, so
the goal frame is reachable): ``pick`` starts from the reset, ``place`` from the demo's state
at the stage boundary with the box in the gripper (the demo's recorded actions are replayed in
the simulator, which is deterministic). ``reward = -||achieved - desired||`` (``sparse``:
``-1`` until within ``threshold``). ``info["is_success"]`` is the task's own success test, the
world's: :func:`stage_success` (pick: the box held with its bottom 2 cm clear of the table, the
same test that switches the world to the place stage; place: the box at rest on the goal
plane, released). The goal frame of each stage passes it.

Actions are 8 values in [-1, 1]: 7 joint velocities as a fraction of ``max_speed`` times the
URDF limits, and the gripper (-1 closes, +1 opens).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from clfd import _native
from clfd.data import DemoStore, panda_urdf
from clfd.datasets import FrameIndex, Preprocess

__all__ = ["GOALS", "STAGES", "PandaPickPlaceEnv", "goal_frames", "stage_success"]

STAGES = ("pick", "place")
GOALS = ("embedding", "box", "reach")
ENV_ID = "clfd/PandaPickPlace-v0"


class _Encoder:
    """A trained encoder as the environment uses it: frames in, float32 embeddings out."""

    def __init__(self, checkpoint: str | os.PathLike[str], embedding_dim: int, device: str):
        from clfd.train import load_checkpoint

        self.model, self.config = load_checkpoint(checkpoint, device)
        if self.config.embedding_dim != embedding_dim:
            raise ValueError(
                f"encoder {os.fspath(checkpoint)} gives {self.config.embedding_dim}-d "
                f"embeddings but the environment expects embedding_dim={embedding_dim}"
            )
        self.device = device
        self.preprocess: Preprocess | None = None

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        if self.preprocess is None:
            self.preprocess = Preprocess(
                self.config.image_size or frames.shape[1], self.config.normalization
            )
        with torch.inference_mode():
            x = self.preprocess(frames).to(self.device)
            return self.model(x).float().cpu().numpy()


def stage_success(stage: str, state: dict[str, Any]) -> bool:
    """Whether a world state (``Sim.state()`` or one row of ``DemoStore.states()``) has done
    ``stage``: pick, the box picked (held, 2 cm clear of the table: the world's own stage
    switch); place, the box at rest on the goal plane."""
    if stage == "pick":
        return bool(state["picked"])
    if stage == "place":
        return bool(state["success"])
    raise ValueError(f"stage must be one of {', '.join(STAGES)}, got {stage!r}")


def goal_frames(store: DemoStore, demo: int, stage: str) -> tuple[int, int]:
    """(start step, goal step) of ``stage`` in demo ``demo``. The stage boundary is the first
    state in which the box is picked: it is the pick stage's goal and the place stage's start;
    the place goal is the last frame (the box at rest on the goal)."""
    info = store.demos()[demo]
    boundary = int(info["stage_boundary"])
    return (0, boundary) if stage == "pick" else (boundary, int(info["steps"]) - 1)


class PandaPickPlaceEnv(gym.Env):
    """See the module docstring. ``encoder`` is a checkpoint of ``clfd train`` (needed for the
    ``embedding`` goal); ``demos`` a data set of ``clfd gen-demos`` made with the same robot."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        demos: str | os.PathLike[str],
        *,
        encoder: str | os.PathLike[str] | None = None,
        stage: str = "pick",
        goal: str = "embedding",
        camera: str = "front",
        reward: str = "dense",
        threshold: float | None = None,
        max_steps: int = 100,
        max_speed: float = 0.5,
        goal_split: str = "test",
        embedding_dim: int = 32,
        robot_urdf: str | os.PathLike[str] | None = "auto",
        device: str = "cpu",
        render_mode: str | None = None,
    ) -> None:
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {', '.join(STAGES)}, got {stage!r}")
        if goal not in GOALS:
            raise ValueError(f"goal must be one of {', '.join(GOALS)}, got {goal!r}")
        if reward not in ("dense", "sparse"):
            raise ValueError(f"reward must be dense or sparse, got {reward!r}")
        if goal == "embedding" and encoder is None:
            raise ValueError("goal='embedding' needs an encoder checkpoint (encoder=PATH)")
        self.store = DemoStore(os.fspath(demos))
        if camera not in self.store.cameras:
            raise ValueError(
                f"camera {camera!r} is not in {demos} (it has {', '.join(self.store.cameras)})"
            )
        infos = self._infos = self.store.demos()
        self.goal_demos = FrameIndex(self.store, goal_split).demos
        no_state = [infos[d]["index"] for d in self.goal_demos if not infos[d]["has_robot_state"]]
        if no_state:
            raise ValueError(
                f"{demos}: demos {no_state[:5]} have no robot state (imported video?): the "
                "environment needs simulated demos to reset to"
            )
        self.stage, self.goal, self.camera, self.reward_type = stage, goal, camera, reward
        self.threshold = (
            threshold if threshold is not None else (0.05 if goal != "embedding" else 1.0)
        )
        self.max_steps, self.max_speed = max_steps, max_speed
        self.render_mode = render_mode
        urdf = panda_urdf() if robot_urdf == "auto" else robot_urdf
        self.sim = _native.Sim(robot_urdf=os.fspath(urdf) if urdf else None, seed=0)
        _, _, self.velocity_limits = self.sim.joint_limits()
        self.encoder = _Encoder(encoder, embedding_dim, device) if goal == "embedding" else None
        self._goals: dict[int, tuple[np.ndarray, bytes | None]] = {}

        goal_dim = embedding_dim if goal == "embedding" else 3
        feature_dim = embedding_dim if goal == "embedding" else 6
        box = lambda n: spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)  # noqa: E731
        self.observation_space = spaces.Dict(
            {
                "observation": box(feature_dim + 7 + 7 + 1),
                "achieved_goal": box(goal_dim),
                "desired_goal": box(goal_dim),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(8,), dtype=np.float32)
        self._state: dict[str, Any] = {}
        self._desired = np.zeros(goal_dim, np.float32)
        self._steps = 0

    # -- goals ---------------------------------------------------------------------------------

    def _goal_for(self, demo: int) -> tuple[np.ndarray, bytes | None]:
        """(desired goal, start snapshot for place), cached per demo."""
        if demo in self._goals:
            return self._goals[demo]
        info = self._infos[demo]
        states = self.store.states(demo)
        start, end = goal_frames(self.store, demo, self.stage)
        state = self.sim.reset(int(info["seed"]))
        if np.abs(state["box_position"] - states["box_position"][0]).max() > 1e-4:
            raise ValueError(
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
                raise ValueError(
                    f"{self.store.path}: replaying demo {info['index']} to its stage boundary "
                    f"ends {drift:.4f} rad from the recorded state (grasped: "
                    f"{state['grasped']}): the data set was made with another scene or robot"
                )
            snapshot = self.sim.snapshot()
        if self.goal == "embedding":
            assert self.encoder is not None
            desired = self.encoder(self.store.read_frame(demo, end, self.camera)[None])[0]
        elif self.goal == "box":
            desired = states["box_position"][end].astype(np.float32)
        else:  # reach: the gripper just above the box's start
            desired = states["box_position"][0].astype(np.float32) + np.float32([0, 0, 0.02])
        self._goals[demo] = (desired, snapshot)
        return self._goals[demo]

    # -- Gymnasium API -------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        demo = self.goal_demos[int(self.np_random.integers(len(self.goal_demos)))]
        self._desired, snapshot = self._goal_for(demo)
        info = self._infos[demo]
        if snapshot is None:
            self._state = self.sim.reset(int(info["seed"]))
        else:
            self._state = self.sim.restore(snapshot)
        self._steps = 0
        self._demo = demo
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
        return -distance

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.sim.render([self.camera], 128)[0]

    # -- internals -----------------------------------------------------------------------------

    def _success(self) -> bool:
        s = self._state
        if self.goal == "reach":
            distance = np.linalg.norm(s["tcp_position"] - self._desired)
            return bool(distance < self.threshold)
        return stage_success(self.stage, s)

    def _info(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        return {"is_success": self._success(), "demo": self._demo, "step": self._steps}

    def _advance(self, action: np.ndarray) -> None:
        """Checks and scales one action and steps the physics with it."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (8,):
            raise ValueError(f"action must have shape (8,), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"action has NaN or inf values: {action}")
        action = np.clip(action, -1.0, 1.0)
        command = np.empty(8, np.float32)
        command[:7] = action[:7] * self.max_speed * self.velocity_limits
        command[7] = action[7]
        self._state = self.sim.step(command)
        self._steps += 1

    def _frame(self) -> np.ndarray:
        """``1 x H x W x 3``: the encoder's camera at the data set's resolution."""
        return self.sim.render([self.camera], self.store.width)

    def _features(self) -> tuple[np.ndarray, np.ndarray]:
        """(observation features, achieved goal) of the current state."""
        s = self._state
        if self.goal == "embedding":
            assert self.encoder is not None
            embedding = self.encoder(self._frame())[0]
            return embedding, embedding
        features = np.concatenate([s["box_position"], s["tcp_position"]]).astype(np.float32)
        achieved = s["tcp_position"] if self.goal == "reach" else s["box_position"]
        return features, np.asarray(achieved, np.float32)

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


def make_vector_env(demos: str | os.PathLike[str], num_envs: int, **kwargs: Any) -> VectorPandaEnv:
    """``num_envs`` environments stepped together; their images are encoded in one batch."""
    return VectorPandaEnv([PandaPickPlaceEnv(demos, **kwargs) for _ in range(num_envs)])


class VectorPandaEnv:
    """Several :class:`PandaPickPlaceEnv` stepped in lockstep, with the encoder run once per
    call on all their images (that is where the time goes). Finished episodes reset
    automatically; the final observation is in ``info["final_observation"]``."""

    def __init__(self, envs: Sequence[PandaPickPlaceEnv]) -> None:
        self.envs = list(envs)
        self.num_envs = len(self.envs)
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        obs = [e.reset(seed=None if seed is None else seed + i)[0] for i, e in enumerate(self.envs)]
        return {k: np.stack([o[k] for o in obs]) for k in obs[0]}

    def step(self, actions: np.ndarray):
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, 8):
            raise ValueError(f"actions must have shape ({self.num_envs}, 8), got {actions.shape}")
        # Physics for every env, then one render per env and one batched encoder call.
        for env, action in zip(self.envs, actions, strict=True):
            env._advance(action)
        encoder = self.envs[0].encoder
        if encoder is not None:
            embeddings = encoder(np.concatenate([env._frame() for env in self.envs]))
            features = [(e, e) for e in embeddings]
        else:
            features = [env._features() for env in self.envs]
        results = []
        for env, (feature, achieved) in zip(self.envs, features, strict=True):
            obs, reward, truncated, info = env._outcome(feature, achieved)
            if truncated:
                info["final_observation"] = obs
                obs, _ = env.reset()
            results.append((obs, reward, truncated, info))
        observations = {k: np.stack([r[0][k] for r in results]) for k in results[0][0]}
        rewards = np.array([r[1] for r in results], np.float32)
        truncated = np.array([r[2] for r in results])
        return observations, rewards, np.zeros_like(truncated), truncated, [r[3] for r in results]


gym.register(ENV_ID, entry_point="clfd.env:PandaPickPlaceEnv")
