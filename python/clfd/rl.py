"""DDPG with Hindsight Experience Replay on embedding rewards: ``clfd rl``.

    clfd rl --encoder runs/clfd-tcn-s0/best.pt --data data/demos --stage pick --episodes 3000
    clfd rl --goal box --data data/demos --stage pick       # the oracle: true box position

Read top to bottom: the config, the environment, the agent (stable-baselines3's DDPG with its
HerReplayBuffer, gamma 0.99), optionally the goal demos' own transitions in its replay buffer
(``demo_episodes``, Nair et al. 2018; off by default, as in the paper), a callback that logs
each episode's accumulated reward and task success, training, then evaluation of the final
policy on ``eval_episodes`` held-out scenes. Scenes (``scenes``) are scripted by default: every
training episode is a fresh scene (box, goal) with its goal made by the scripted demonstrator
there (``clfd.env.Scene``), and evaluation takes the seeds ``clfd.env.EVAL_SEEDS`` + 0, 1, ...,
which training never draws; ``--scenes demos`` trains on the test demos' scenes and evaluates
on the validation demos' (with a small data set, a handful of scenes). Actions are end-effector
displacements by default (``actions``; the paper uses joint velocities, ``--actions joint``);
episodes are 1.5x the longest demonstrated stage unless ``max_steps`` is given. A run
directory holds::

    config.json      the settings
    episodes.csv     episode, steps, accumulated reward, success (the paper's curve), scene seed
    tensorboard/     SB3's logger: rollout/ep_rew_mean, rollout/success_rate, train/* losses
    rewards.png      accumulated reward per episode
    heldout.csv      with curve_every: the deterministic policy's success on curve_scenes
                     held-out scenes (the same ones each time) every curve_every episodes
                     (the first test scenes; with select, validation scenes apart from them)
    heldout.png      that curve, against env steps
    checkpoint.pt    networks, optimisers and replay buffer every checkpoint_every episodes
                     (resume after a kill): tensors only, read with weights_only
    demos.npz        the demo episodes' observations and expert actions (the cloning set)
    policy.pt        the final actor and critic (tensors only; :func:`load_agent` rebuilds it)
    policy-selected.pt  with select: the policy at the held-out curve's best point
    result.json      success over the last 100 training episodes and in evaluation

Nothing in a run directory is a pickle: a run directory someone sent you cannot run code when
you resume or load it (:mod:`clfd.rundir`), and one process writes it at a time.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import pathlib
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from stable_baselines3 import DDPG
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv
from tqdm import tqdm

from clfd import DataError, InvalidInputError, flags, rundir
from clfd.board import sb3_logger
from clfd.embed import Encoder
from clfd.env import (
    EVAL_SEEDS,
    TRAINING_SEEDS,
    VALIDATION_SEEDS,
    EnvConfig,
    PandaPickPlaceEnv,
    VectorPandaEnv,
    follow_demos,
)

__all__ = [
    "DemoCloningDDPG",
    "EpisodeLog",
    "RLConfig",
    "Sb3VectorEnv",
    "add_arguments",
    "evaluate_policy",
    "load_agent",
    "make_env",
    "plot_rewards",
    "run",
    "train_agent",
]


def _choice(default: str, choices: tuple[str, ...]) -> Any:
    return field(default=default, metadata={"choices": choices})


def _with_env_settings(cls: type) -> type:
    """Gives ``cls`` (before ``@dataclass`` makes it one) the environment's settings that are
    flags, as :class:`clfd.env.EnvConfig` defines them (default, allowed values, help): one
    definition for the environment and ``clfd rl``."""
    docs = flags.field_docs(EnvConfig)
    for f in dataclasses.fields(EnvConfig):
        if not f.metadata.get("cli", True):
            continue
        cls.__annotations__[f.name] = f.type
        metadata = {**f.metadata, "doc": docs.get(f.name, "")}
        setattr(cls, f.name, field(default=f.default, metadata=metadata))
    return cls


ENV_SETTINGS = tuple(f.name for f in dataclasses.fields(EnvConfig) if f.metadata.get("cli", True))
"""The RL settings that are the environment's (:meth:`RLConfig.env_config`)."""


@dataclass
@_with_env_settings
class RLConfig:
    """Every setting of an RL run; each is also a command-line flag (``--demo-episodes``). The
    environment's (``--stage``, ``--goal``, ...) come from :class:`clfd.env.EnvConfig`."""

    data: str = field(default="", metadata={"required": True})
    """demo store: the goals and start states come from its held-out demos"""
    encoder: str = ""
    """checkpoint of clfd train (needed for --goal embedding)"""
    out: str = ""
    """run directory (default: runs/rl-<goal>-<stage>-s<seed>)"""
    envs: int = 1
    """environments stepped together (images encoded in one batch, physics on all cores)"""
    episodes: int = 3000
    """training episodes"""
    seed: int = 0
    """seed of the agent and of the training scenes"""
    robot_urdf: str = "auto"
    """auto (the data set's recorded robot), bundled, or a URDF path"""
    demo_episodes: int = 0
    """goal-demo episodes put in the replay buffer first (default: 0, as the paper)"""
    demo_cloning: float = 0.0
    """weight of a cloning loss on the demo transitions (Nair et al.; default: 0, off)"""
    demo_noise: float = 0.3
    """action noise of the demo episodes after the first pass (DART)"""
    learning_starts: int = 200
    """random-action steps before learning"""
    train_every: int = 1
    """environment steps per gradient step"""
    batch_size: int = 256
    """transitions per gradient step"""
    hidden: int = 256
    """units of each of the two hidden layers of actor and critic"""
    learning_rate: float = 1e-3
    """Adam learning rate of actor and critic"""
    action_noise: float = 0.2
    """standard deviation of the Gaussian exploration noise"""
    algorithm: str = _choice("ddpg", ("ddpg", "sac"))
    """ddpg (the paper's) or sac, both with HER and the same budget"""
    her_goals: int = 4
    """relabelled goals per transition (HER's "future" strategy)"""
    eval_episodes: int = 100
    """held-out episodes the final policy is evaluated on"""
    lockstep_envs: int = 8
    """environments the held-out and demo episodes run in together (their images encoded in
    one batch; figures as one by one's up to float rounding)"""
    curve_every: int = 0
    """episodes between evaluations for the held-out learning curve (0: none)"""
    curve_scenes: int = 20
    """held-out scenes of each point of the learning curve (the first of the final ones; with
    --select, validation scenes apart from them)"""
    select: bool = False
    """also keep the policy at the held-out curve's best point (its first, where points tie)
    and evaluate it on the test scenes beside the final one; the curve then runs on validation
    scenes, so that the test scenes choose nothing (needs curve_every and scripted scenes)"""
    checkpoint_every: int = 50
    """episodes between checkpoints"""
    progress: bool = True
    """progress bar"""
    tensorboard: bool = True
    """SB3's logger into <out>/tensorboard (episodes.csv is always written)"""

    def run_dir(self) -> pathlib.Path:
        return pathlib.Path(self.out or f"runs/rl-{self.goal}-{self.stage}-s{self.seed}")

    def env_config(self, **changes: Any) -> EnvConfig:
        """The environment's settings of this run (with ``changes``)."""
        return EnvConfig(**{k: getattr(self, k) for k in ENV_SETTINGS}, **changes)

    def validate(self) -> None:
        """Raises InvalidInputError for settings no run can have, before anything is written."""
        flags.check_choices(self)
        self.env_config().validate()
        if self.episodes < 1:
            raise InvalidInputError(f"episodes must be at least 1, got {self.episodes}")
        if self.curve_every < 0 or self.curve_scenes < 1:
            raise InvalidInputError(
                f"curve_every must be 0 or more and curve_scenes at least 1, got "
                f"{self.curve_every} and {self.curve_scenes}"
            )
        if self.select and (not self.curve_every or self.scenes != "scripted"):
            raise InvalidInputError(
                "select chooses the policy on the held-out curve's validation scenes: it needs "
                f"curve_every > 0 and scenes='scripted' (got {self.curve_every} and "
                f"{self.scenes!r})"
            )
        if self.eval_episodes < 0 or self.demo_episodes < 0:
            raise InvalidInputError(
                f"eval_episodes and demo_episodes cannot be negative, got {self.eval_episodes} "
                f"and {self.demo_episodes}"
            )
        if self.demo_cloning and self.algorithm != "ddpg":
            raise InvalidInputError("demo_cloning is DDPG's (Nair et al.); with sac it must be 0")
        if self.demo_cloning < 0 or (self.demo_cloning and not self.demo_episodes):
            raise InvalidInputError(
                f"demo_cloning (got {self.demo_cloning}) must be 0, or positive with "
                "demo_episodes > 0 (it clones the demo transitions)"
            )
        if (
            min(
                self.checkpoint_every,
                self.batch_size,
                self.train_every,
                self.hidden,
                self.envs,
                self.lockstep_envs,
            )
            < 1
        ):
            raise InvalidInputError(
                "checkpoint_every, batch_size, train_every, hidden, envs and lockstep_envs must "
                "be at least 1"
            )


# Settings a rerun may change without making it another run (a run directory may be moved).
# The encoder's precision is how it computes, not what: ``auto`` resolves per machine anyway
# (result.json records what the run's end used), and runs of before it was a choice ran fp32.
RESUMABLE_CHANGES = {
    "progress",
    "checkpoint_every",
    "episodes",
    "tensorboard",
    "out",
    "lockstep_envs",
    "precision",
}


def _check_resumable(run_dir: pathlib.Path, config: RLConfig) -> None:
    """Refuses a run directory that holds a run with other settings, naming them."""
    saved_path = run_dir / "config.json"
    if not saved_path.exists():
        return
    # A run saved before a setting existed had that setting's default, except the actions
    # (joint velocities before end-effector actions came) and the scenes (the test demos
    # before scripted scenes came).
    saved = {**dataclasses.asdict(RLConfig()), "actions": "joint", "scenes": "demos"}
    saved.update(rundir.read_json(saved_path))
    mine = dataclasses.asdict(config)
    saved = {k: v for k, v in saved.items() if k in mine}  # a setting since removed
    may_change = set(RESUMABLE_CHANGES)
    if (run_dir / "result.json").exists():  # a finished run cannot train more episodes
        may_change.discard("episodes")
    rundir.refuse_other_settings(run_dir, "a run", saved, mine, may_change=may_change)


def make_env(
    config: RLConfig,
    evaluation: bool = False,
    encoder: Encoder | None = None,
    validation: bool = False,
):
    """The training environment, or (``evaluation``) the held-out one: for scripted scenes
    the seeds ``EVAL_SEEDS``, ``EVAL_SEEDS + 1``, ... in turn (never a training seed), or
    with ``validation`` (the curve of a run that selects on it) ``VALIDATION_SEEDS``, ...;
    for demo scenes the validation demos (training takes the test demos). ``encoder``: an
    already loaded :class:`clfd.embed.Encoder` of ``config.encoder`` to share (the envs of
    one run use one copy), else it is loaded."""
    seeds = None
    if config.scenes == "scripted" and validation:
        seeds = [VALIDATION_SEEDS + k for k in range(config.curve_scenes)]
    elif config.scenes == "scripted" and evaluation:
        seeds = [EVAL_SEEDS + k for k in range(max(config.eval_episodes, config.curve_scenes))]
    return PandaPickPlaceEnv(
        config.data,
        encoder=encoder or config.encoder or None,
        config=config.env_config(goal_split="val" if evaluation or validation else "test"),
        seeds=seeds,
        robot_urdf=config.robot_urdf or None,
    )


class Sb3VectorEnv(VecEnv):
    """A :class:`clfd.env.VectorPandaEnv` behind stable-baselines3's ``VecEnv`` interface,
    which wants lists of infos with the last observation of a finished episode in
    ``info["terminal_observation"]``."""

    def __init__(self, vector) -> None:
        self.vector = vector
        super().__init__(
            vector.num_envs, vector.single_observation_space, vector.single_action_space
        )
        self._actions = np.zeros((vector.num_envs, *vector.single_action_space.shape))

    def reset(self) -> dict[str, np.ndarray]:
        seeds = [None if s is None else int(s) for s in self._seeds] or None
        obs, infos = self.vector.reset(seed=seeds)
        self.reset_infos = [self._info(infos, i) for i in range(self.num_envs)]
        self._reset_seeds()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, rewards, terminated, truncated, infos = self.vector.step(self._actions)
        out = []
        for i in range(self.num_envs):
            if terminated[i] or truncated[i]:
                info = self._info(infos["final_info"], i)
                info["terminal_observation"] = infos["final_obs"][i]
                info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            else:
                info = self._info(infos, i)
            out.append(info)
        return obs, rewards.astype(np.float32), terminated | truncated, out

    @staticmethod
    def _info(infos: dict[str, Any], i: int) -> dict[str, Any]:
        return {
            k: v[i]
            for k, v in infos.items()
            if not k.startswith("_") and k not in ("final_obs", "final_info")
        }

    def close(self) -> None:
        self.vector.close()

    def _targets(self, indices) -> list:
        return [self.vector.envs[i] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(env, attr_name) for env in self._targets(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for env in self._targets(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        return [getattr(env, method_name)(*args, **kwargs) for env in self._targets(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [isinstance(env, wrapper_class) for env in self._targets(indices)]


def _sb3_vector_env(config: RLConfig, first=None):
    """``config.envs`` training environments as stable-baselines3's ``VecEnv``: one
    :class:`clfd.env.VectorPandaEnv` (a Gymnasium ``VectorEnv`` that encodes every env's
    image in one batch and steps the physics on all cores) behind SB3's interface, which
    wants lists of infos with the last observation of a finished episode in
    ``info["terminal_observation"]``. ``first``: an environment of ``config`` already made,
    to be the first of them."""
    envs = [first] if first is not None else []
    shared = first.encoder if first is not None else None
    envs += [make_env(config, encoder=shared) for _ in range(config.envs - len(envs))]
    return Sb3VectorEnv(VectorPandaEnv(envs))


class DemoCloningDDPG(DDPG):
    """stable-baselines3's DDPG plus the behaviour-cloning loss of Nair et al. 2018
    ("Overcoming Exploration in RL with Demonstrations") with their Q filter: after each of
    DDPG's updates, one more actor step on ``demo_cloning * ||pi(s) - a_demo||^2`` over a batch
    of demo transitions, counted only where the critic rates the demo's action above the
    policy's. With ``demo_cloning = 0`` (or no demos) it is DDPG unchanged."""

    demo_cloning: float = 0.0
    q_filter: bool = False
    demo_obs: dict[str, torch.Tensor] | None = None
    demo_actions: torch.Tensor | None = None

    def set_demos(
        self,
        obs: dict[str, np.ndarray],
        actions: np.ndarray,
        weight: float,
        q_filter: bool = False,
    ) -> None:
        self.demo_obs = {k: torch.as_tensor(v) for k, v in obs.items()}
        self.demo_actions = torch.as_tensor(actions)
        self.demo_cloning, self.q_filter = weight, q_filter

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "demo_obs", "demo_actions"]

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        super().train(gradient_steps, batch_size)
        if self.demo_actions is None or not self.demo_cloning:
            return
        for _ in range(gradient_steps):
            pick = torch.randint(len(self.demo_actions), (batch_size,))
            obs = {k: v[pick] for k, v in self.demo_obs.items()}
            demo = self.demo_actions[pick]
            action = self.actor(obs)
            error = ((action - demo) ** 2).sum(dim=1)
            if self.q_filter:
                with torch.no_grad():
                    q_demo = self.critic.q1_forward(obs, demo)
                    better = (q_demo > self.critic.q1_forward(obs, action)).squeeze(1)
                error = better.float() * error
            loss = self.demo_cloning * error.mean()
            self.actor.optimizer.zero_grad()
            loss.backward()
            self.actor.optimizer.step()
            self.logger.record("train/demo_cloning_loss", loss.item())


def _add_demo_episodes(
    model, vec: VectorPandaEnv, episodes: int, noise: float = 0.0, seed: int = 0
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Puts ``episodes`` demo episodes in the model's replay buffer, each replayed through
    the env's own actions (:func:`clfd.env.demo_transitions`), ``vec.num_envs`` at a time
    (:func:`clfd.env.follow_demos`), and ending as a time-out so that its last value is
    bootstrapped; returns their observations and the expert's actions (stacked), for the
    cloning loss. With demo scenes they cycle over the envs' goal demos, with scripted scenes
    each is a fresh scene. The first pass over the goal demos (scripted: the first half) is
    clean; later ones get ``noise`` (DART, see :func:`clfd.env.demo_transitions`). A buffer
    of ``n`` parallel environments takes them ``n`` at a time (every demo episode lasts
    ``max_steps``), so ``episodes`` is rounded up to a multiple of ``n``."""
    env = vec.envs[0]
    parallel = model.replay_buffer.n_envs
    episodes = -(-episodes // parallel) * parallel
    rng = np.random.default_rng(seed)
    scripted = env.scenes == "scripted"
    clean = (episodes + 1) // 2 if scripted else len(env.goal_demos)
    recorded: list = []
    k = 0
    while len(recorded) < episodes:
        observations, noises = [], []
        for single in vec.envs[: min(vec.num_envs, episodes - len(recorded))]:
            while True:
                if scripted:
                    seed_of = TRAINING_SEEDS + int(rng.integers(EVAL_SEEDS - TRAINING_SEEDS))
                    options = {"seed": seed_of}
                else:
                    options = {"demo": env.goal_demos[k % len(env.goal_demos)]}
                k += 1
                try:
                    observations.append(single.reset(options=options)[0])
                    break
                except InvalidInputError:
                    if scripted:  # the script fails this seed's stage: no demo to learn from
                        continue
                    raise
            noises.append(noise if len(recorded) + len(noises) >= clean else 0.0)
        recorded += follow_demos(vec, observations, noises, rng)
    for group in range(0, episodes, parallel):
        batch = recorded[group : group + parallel]
        for t in range(env.max_steps):
            rows = [episode[t] for episode in batch]
            last = t == env.max_steps - 1
            model.replay_buffer.add(
                {key: np.stack([r[0][key] for r in rows]) for key in rows[0][0]},
                {key: np.stack([r[3][key] for r in rows]) for key in rows[0][3]},
                np.stack([r[1] for r in rows]),
                np.float32([r[2] for r in rows]),
                np.array([last] * parallel),
                [{**r[4], "TimeLimit.truncated": last} for r in rows],
            )
    transitions = [t for episode in recorded for t in episode]
    stacked = {key: np.stack([t[0][key] for t in transitions]) for key in transitions[0][0]}
    return stacked, np.stack([t[5] for t in transitions])


class EpisodeLog(BaseCallback):
    """Appends one row per finished episode to episodes.csv; saves checkpoints, which
    carry the rows too (a kill between the two files loses no episode's row), the held-out
    curve and, with ``select``, the policy at its best point so far."""

    def __init__(
        self,
        path: pathlib.Path,
        total: int,
        progress: bool,
        rows: list[dict[str, Any]],
        curve: list[dict[str, Any]],
    ) -> None:
        super().__init__()
        self.path, self.total = path, total
        self.rows: list[dict[str, Any]] = rows
        self.curve: list[dict[str, Any]] = curve  # held-out points, see measure()
        self.curve_every, self.curve_scenes, self.eval_env = 0, 0, None
        self.select = False
        # With select: {"episode", "env_steps", "success_rate", "policy"} of the best point.
        self.selected: dict[str, Any] | None = None
        self.reward: np.ndarray | None = None  # per environment, the running episode's
        self.steps: np.ndarray | None = None
        self.bar = tqdm(
            total=total,
            initial=len(self.rows),
            desc="episodes",
            disable=not progress,
            leave=False,
        )
        self.save_every: int = 0
        self.checkpoint: pathlib.Path | None = None

    def _on_step(self) -> bool:
        rewards, dones = self.locals["rewards"], self.locals["dones"]
        if self.reward is None or self.steps is None:
            self.reward, self.steps = np.zeros(len(dones)), np.zeros(len(dones), int)
        self.reward += rewards
        self.steps += 1
        for i in np.flatnonzero(dones):
            if len(self.rows) >= self.total:
                break
            info = self.locals["infos"][i]
            self.rows.append(
                {
                    "episode": len(self.rows),
                    "steps": int(self.steps[i]),
                    "reward": float(self.reward[i]),
                    "success": int(info["is_success"]),
                    "scene_seed": int(info["scene_seed"]),
                }
            )
            recent = self.rows[-100:]
            self.bar.update(1)
            self.bar.set_postfix(
                reward=f"{self.reward[i]:.1f}",
                success=f"{np.mean([r['success'] for r in recent]):.2f}",
            )
            self.reward[i], self.steps[i] = 0.0, 0
            if self.curve_every and len(self.rows) % self.curve_every == 0:
                self.measure()
            if self.save_every and len(self.rows) % self.save_every == 0:
                self.save()
        return len(self.rows) < self.total

    def _on_training_start(self) -> None:
        if self.curve_every and not self.curve:
            self.measure()  # the untrained policy: where the curve starts

    def measure(self) -> None:
        """One point of the held-out curve: the deterministic policy (no exploration
        noise) on the same curve_scenes held-out scenes every time."""
        evaluation = evaluate_policy(self.model, self.eval_env, self.curve_scenes, 10_000)
        point = {
            "episode": len(self.rows),
            "env_steps": sum(r["steps"] for r in self.rows),
            "success_rate": evaluation["success_rate"],
            "mean_reward": evaluation["mean_reward"],
        }
        self.curve.append(point)
        if self.select and (
            self.selected is None or point["success_rate"] > self.selected["success_rate"]
        ):
            policy = {k: v.detach().clone() for k, v in self.model.policy.state_dict().items()}
            self.selected = {**point, "policy": policy}

    def save(self) -> None:
        path = self.path
        tmp = path.with_name(path.name + ".partial")
        with rundir.open_new(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, list(EPISODE_FIELDS))
            writer.writeheader()
            writer.writerows(self.rows)
        if self.curve:
            curve = path.with_name("heldout.csv")
            with rundir.open_new(curve.with_name("heldout.csv.partial"), "w", newline="") as f:
                writer = csv.DictWriter(f, list(CURVE_FIELDS))
                writer.writeheader()
                writer.writerows(self.curve)
            os.replace(curve.with_name("heldout.csv.partial"), curve)
        if self.checkpoint is not None:
            state = {**_agent_state(self.model), "episodes": self.rows, "curve": self.curve}
            if self.selected is not None:
                state["selected"] = self.selected
            _save_tensors(state, self.checkpoint)
        os.replace(tmp, path)


# The rows a checkpoint carries beside the agent: episodes.csv's and the held-out curve's.
EPISODE_FIELDS = {"episode": int, "steps": int, "reward": float, "success": int, "scene_seed": int}
CURVE_FIELDS = {"episode": int, "env_steps": int, "success_rate": float, "mean_reward": float}


def _same_tensors(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _checkpointed_selection(state: dict[str, Any], path: pathlib.Path) -> dict[str, Any] | None:
    """The best curve point so far and its policy (``select``), or None before the first."""
    selected = state.get("selected")
    if selected is None:
        return None
    try:
        point = {k: kind(selected[k]) for k, kind in CURVE_FIELDS.items()}
        policy = dict(selected["policy"])
        if not all(isinstance(v, torch.Tensor) for v in policy.values()):
            raise TypeError("a policy of other than tensors")
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{path} is not a checkpoint of this run ({e!r})") from None
    return {**point, "policy": policy}


def _checkpointed_rows(
    state: dict[str, Any], key: str, fields: dict[str, type], path: pathlib.Path
) -> list[dict[str, Any]]:
    """``state[key]``'s rows, each of ``fields`` converted to its type; anything else is
    refused, naming the file."""
    try:
        return [{k: kind(r[k]) for k, kind in fields.items()} for r in state.get(key, [])]
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{path} is not a checkpoint of this run ({e!r})") from None


# ----------------------------------------------------------------------------------------------
# The agent's state as tensors: no pickle is written or read (SB3's own save files are pickles,
# and a crafted one runs code on load).

_REPLAY_ARRAYS = ("actions", "rewards", "dones", "timeouts", "ep_start", "ep_length")


def _agent_state(model) -> dict[str, Any]:
    """Everything a resume needs: networks, optimisers, counters and the replay buffer."""
    buffer = model.replay_buffer
    replay: dict[str, Any] = {k: torch.from_numpy(getattr(buffer, k)) for k in _REPLAY_ARRAYS}
    for group in ("observations", "next_observations"):
        replay[group] = {k: torch.from_numpy(v) for k, v in getattr(buffer, group).items()}
    replay["current_ep_start"] = torch.from_numpy(buffer._current_ep_start)
    replay["pos"], replay["full"] = int(buffer.pos), bool(buffer.full)
    entropy = {}
    if getattr(model, "ent_coef_optimizer", None) is not None:  # SAC's learned entropy bonus
        entropy = {
            "log_ent_coef": model.log_ent_coef.detach().clone(),
            "ent_coef_optimizer": model.ent_coef_optimizer.state_dict(),
        }
    return {
        **entropy,
        "policy": model.policy.state_dict(),
        "actor_optimizer": model.actor.optimizer.state_dict(),
        "critic_optimizer": model.critic.optimizer.state_dict(),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "episode_num": int(model._episode_num),
        "replay": replay,
    }


def _restore_agent(model, state: dict[str, Any], path: pathlib.Path) -> None:
    """Loads :func:`_agent_state` into a model built with the run's settings; a file of
    another run (other shapes) or a crafted one (other keys or types) is refused by name."""
    try:
        model.policy.load_state_dict(state["policy"])
        model.actor.optimizer.load_state_dict(state["actor_optimizer"])
        model.critic.optimizer.load_state_dict(state["critic_optimizer"])
        if getattr(model, "ent_coef_optimizer", None) is not None:
            with torch.no_grad():
                model.log_ent_coef.copy_(state["log_ent_coef"])
            model.ent_coef_optimizer.load_state_dict(state["ent_coef_optimizer"])
        model.num_timesteps = int(state["num_timesteps"])
        model._n_updates = int(state["n_updates"])
        model._episode_num = int(state["episode_num"])
        replay, buffer = state["replay"], model.replay_buffer
        targets = {k: getattr(buffer, k) for k in _REPLAY_ARRAYS}
        targets["_current_ep_start"] = buffer._current_ep_start
        saved = {k: replay[k] for k in _REPLAY_ARRAYS}
        saved["_current_ep_start"] = replay["current_ep_start"]
        for group in ("observations", "next_observations"):
            if set(replay[group]) != set(getattr(buffer, group)):
                raise ValueError(f"replay {group} keys {sorted(replay[group])}")
            for k, target in getattr(buffer, group).items():
                targets[f"{group}/{k}"], saved[f"{group}/{k}"] = target, replay[group][k]
        for name, target in targets.items():
            array = saved[name].numpy()
            if array.shape != target.shape or array.dtype != target.dtype:
                raise ValueError(
                    f"replay {name} is {array.dtype}{list(array.shape)}, this run's "
                    f"{target.dtype}{list(target.shape)}"
                )
            target[...] = array
        pos = int(replay["pos"])
        if not 0 <= pos < buffer.buffer_size:
            raise ValueError(f"replay position {pos} outside the buffer")
        buffer.pos, buffer.full = pos, bool(replay["full"])
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError, IndexError) as e:
        raise DataError(f"{path} is not a checkpoint of this run ({rundir.one_line(e)})") from None


def _save_tensors(state: dict[str, Any], path: pathlib.Path) -> None:
    """torch.save to a temporary file, then rename: a kill never leaves a half file."""
    tmp = path.with_name(path.name + ".partial")
    with rundir.open_new(tmp) as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _replay_rows(state: dict[str, Any], path: pathlib.Path) -> int:
    """The saved replay buffer's length per environment (a resume may have raised
    ``episodes``, which sizes a new buffer: the resumed one keeps its own size)."""
    try:
        return int(state["replay"]["rewards"].shape[0])
    except (KeyError, TypeError, AttributeError, IndexError) as e:
        raise DataError(f"{path} is not a checkpoint of this run ({e!r})") from None


def load_agent(run_dir: str | os.PathLike[str], selected: bool = False):
    """The trained agent of a finished run (its ``policy.pt``, or with ``selected`` its
    ``policy-selected.pt``, in a model built from its ``config.json``), for
    :func:`evaluate_policy` or ``model.predict``; the run's data set and encoder must be where
    the config says.

    Raises:
        FileNotFoundError: the run has no ``policy.pt`` (not finished; ``policy-selected.pt``:
            or not run with select).
        DataError: the files are not the run's (crafted, truncated, another run's).
    """
    run_dir = pathlib.Path(run_dir)
    saved = rundir.read_json(run_dir / "config.json")
    known = {f.name for f in dataclasses.fields(RLConfig)}
    try:
        config = RLConfig(**{k: v for k, v in saved.items() if k in known})
        config.validate()
    except (TypeError, ValueError) as e:
        raise DataError(f"{run_dir / 'config.json'} is not a clfd rl config ({e})") from None
    config.progress = False
    env = make_env(config)
    model = _build_model(config, env, env.max_steps, buffer_size=1)
    path = run_dir / ("policy-selected.pt" if selected else "policy.pt")
    state = rundir.load_tensors(path)
    try:
        model.policy.load_state_dict(state["policy"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise DataError(f"{path} is not this run's policy ({rundir.one_line(e)})") from None
    return model


def evaluate_policy(
    model, env: PandaPickPlaceEnv | VectorPandaEnv, episodes: int, seed: int
) -> dict[str, float]:
    """Success rate and mean accumulated reward of the deterministic policy on ``env``'s first
    ``episodes`` held-out scenes (its ``seeds``, or its goal demos, in order: the same scenes
    every call); success is the task's own test (box lifted and held / on the plane) at the
    episode's end. ``model`` is anything with SB3's ``predict(obs, deterministic=True)`` on
    a batch of observations. A vector env runs ``num_envs`` scenes at a time (every episode lasts
    ``max_steps``), its images encoded in one batch: the same scenes and policy as one env
    scene after scene (a test checks it), 2.3x faster for 8 envs in fp32 and 2.8x in bf16
    (place stage, CLfD encoder, one torch thread, Zen 4). Its figures differ from one env's
    only by float rounding, which a long episode amplifies (fp32: mean reward 0.3 % apart over
    8 episodes of 176 steps)."""
    vec = env if isinstance(env, VectorPandaEnv) else VectorPandaEnv([env])
    first = vec.envs[0]
    successes, rewards = [], []
    for start in range(0, episodes, vec.num_envs):
        scenes = range(start, min(start + vec.num_envs, episodes))
        observations = []
        for single, k in zip(vec.envs, scenes, strict=False):  # the last batch may be short
            if first.seeds is not None:
                options = {"seed": first.seeds[k % len(first.seeds)]}
            else:
                options = {"demo": first.goal_demos[k % len(first.goal_demos)]}
            observations.append(single.reset(seed=seed + k, options=options)[0])
        totals = np.zeros(len(scenes))
        while True:
            actions, _ = model.predict(vec.stack(observations), deterministic=True)
            outcomes = vec.step_without_reset(np.reshape(actions, (len(observations), -1)))
            observations = [obs for obs, _, _, _ in outcomes]
            totals += [reward for _, reward, _, _ in outcomes]
            if all(truncated for _, _, truncated, _ in outcomes):
                break
        successes += [float(info["is_success"]) for _, _, _, info in outcomes]
        rewards += list(totals)
    if vec is not env:
        vec.close()
    return {"success_rate": float(np.mean(successes)), "mean_reward": float(np.mean(rewards))}


def plot_rewards(curves: dict[str, list[float]], path: pathlib.Path, title: str) -> None:
    """Accumulated reward per episode: faint raw curves, solid running means."""
    from clfd.plots import pyplot, save_curves

    fig, ax = pyplot().subplots(figsize=(6, 4), dpi=110)
    for k, (label, rewards) in enumerate(curves.items()):
        rewards = np.asarray(rewards)
        ax.plot(rewards, color=f"C{k}", alpha=0.25)
        window = max(1, min(20, len(rewards) // 5))
        smooth = np.convolve(rewards, np.ones(window) / window, mode="valid")
        ax.plot(np.arange(window - 1, len(rewards)), smooth, color=f"C{k}", label=label)
    save_curves(fig, ax, path, title=title, xlabel="episode", ylabel="accumulated reward")


def _plot_heldout(
    curves: dict[str, list[list[dict[str, Any]]]], path: pathlib.Path, title: str
) -> None:
    """Held-out success against env steps: per agent the mean over its runs (seeds) and,
    with several, a band from their lowest to their highest."""
    from clfd.plots import pyplot, save_curves

    fig, ax = pyplot().subplots(figsize=(6, 4), dpi=110)
    for k, (label, runs) in enumerate(curves.items()):
        points = min(len(run) for run in runs)
        if points == 0:
            continue
        steps = np.array([p["env_steps"] for p in runs[0][:points]])
        success = np.array([[p["success_rate"] for p in run[:points]] for run in runs])
        seeds = f" ({len(runs)} seeds)" if len(runs) > 1 else ""
        ax.plot(steps, success.mean(0), color=f"C{k}", marker="o", ms=3, label=label + seeds)
        if len(runs) > 1:
            ax.fill_between(steps, success.min(0), success.max(0), color=f"C{k}", alpha=0.2)
    ax.set_ylim(-0.02, 1.02)
    save_curves(fig, ax, path, title=title, xlabel="env steps",
                ylabel="held-out success (deterministic policy)")  # fmt: skip


def train_agent(config: RLConfig) -> dict[str, Any]:
    """Trains (or resumes, or finds finished) one agent; returns its result."""
    # The networks are small MLPs: more threads only add synchronisation (measured: a 256x256
    # update took 88 ms with 2 threads on a busy 2-core machine).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train_agent(config)
    finally:
        torch.set_num_threads(threads)


def _build_model(config: RLConfig, env, max_steps: int, buffer_size: int):
    """A fresh DDPG + HER (or SAC + HER) agent of ``config`` on ``env`` with a replay buffer
    of ``buffer_size`` transitions (new runs, resumes and :func:`load_agent` all build it
    here, then load state into it). SAC explores through its own stochastic policy and
    entropy bonus (learned, SB3's "auto"), DDPG through Gaussian action noise."""
    from stable_baselines3 import SAC, HerReplayBuffer
    from stable_baselines3.common.noise import NormalActionNoise

    action_dim = env.action_space.shape[0]
    if config.algorithm == "sac":
        algorithm, exploration = SAC, {}
    else:
        noise = NormalActionNoise(np.zeros(action_dim), config.action_noise * np.ones(action_dim))
        algorithm, exploration = DemoCloningDDPG, {"action_noise": noise}
    return algorithm(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={
            "n_sampled_goal": config.her_goals,
            "goal_selection_strategy": "future",
        },
        buffer_size=buffer_size,  # transitions over all environments
        gamma=0.99,
        learning_rate=config.learning_rate,
        batch_size=config.batch_size,
        # HER samples whole episodes: without demos in the buffer, wait for the first.
        learning_starts=(
            config.learning_starts
            if config.demo_episodes
            else max(config.learning_starts, config.envs * max_steps + 1)
        ),
        # One gradient step per transition, however many environments make them.
        train_freq=(config.train_every, "step"),
        gradient_steps=config.envs,
        **exploration,
        policy_kwargs={"net_arch": [config.hidden, config.hidden]},
        seed=config.seed,
        device="cpu",
        verbose=0,
    )


def _refuse_pickled_checkpoints(run_dir: pathlib.Path) -> None:
    """A run of a clfd before #32 checkpointed with SB3's pickles: refused, never loaded."""
    old = [name for name in ("checkpoint.zip", "replay.pkl") if (run_dir / name).exists()]
    if old:
        raise DataError(
            f"{run_dir} holds {' and '.join(old)}, an older clfd's checkpoint (pickles, which "
            "clfd no longer loads: they can run code); delete them and episodes.csv to start "
            "the run over, or use another --out"
        )


def _train_agent(config: RLConfig) -> dict[str, Any]:
    config.validate()
    run_dir = config.run_dir()
    _check_resumable(run_dir, config)
    if (run_dir / "result.json").exists():
        return _read_result(run_dir / "result.json")
    # Refuses bad data, encoder or camera before anything is written.
    single = make_env(config)  # demo episodes run in it; with --envs it is the first of them
    env = single if config.envs == 1 else _sb3_vector_env(config, first=single)
    # Evaluation (demo scenes: the val demos) must be possible: find out now, not after training.
    scenes = max(config.eval_episodes, config.curve_scenes if config.curve_every else 1)
    eval_env = VectorPandaEnv(
        [
            make_env(config, evaluation=True, encoder=single.encoder)
            for _ in range(min(config.lockstep_envs, scenes))
        ]
    )
    curve_env = eval_env  # the curve's scenes: the first test scenes, or validation ones
    if config.select:
        curve_env = VectorPandaEnv(
            [
                make_env(config, validation=True, encoder=single.encoder)
                for _ in range(min(config.lockstep_envs, config.curve_scenes))
            ]
        )
    with rundir.exclusive(run_dir, "clfd rl"):
        _check_resumable(run_dir, config)  # again: another writer may have been before us
        if (run_dir / "result.json").exists():
            return _read_result(run_dir / "result.json")
        return _train_holding_the_run(config, run_dir, single, env, eval_env, curve_env)


def _precision_of(encoder: Encoder | None) -> str | None:
    return None if encoder is None else "bf16" if encoder.bf16 else "fp32"


def _read_result(path: pathlib.Path) -> dict[str, Any]:
    result = rundir.read_json(path)
    numbers = ("episodes", "train_success_last_100", "eval_success_rate", "eval_episodes")
    if not all(isinstance(result.get(k), (int, float)) for k in numbers):
        raise DataError(f"{path} is not the result clfd rl writes (it needs {', '.join(numbers)})")
    return result


def _train_holding_the_run(
    config: RLConfig, run_dir: pathlib.Path, single, env, eval_env, curve_env
):
    rundir.write_json(run_dir / "config.json", dataclasses.asdict(config))
    started = time.perf_counter()

    checkpoint = run_dir / "checkpoint.pt"
    _refuse_pickled_checkpoints(run_dir)
    episodes: list[dict[str, Any]] = []
    curve: list[dict[str, Any]] = []
    selected = None
    if checkpoint.exists():
        state = rundir.load_tensors(checkpoint)
        episodes = _checkpointed_rows(state, "episodes", EPISODE_FIELDS, checkpoint)
        curve = _checkpointed_rows(state, "curve", CURVE_FIELDS, checkpoint)
        selected = _checkpointed_selection(state, checkpoint) if config.select else None
        rows = _replay_rows(state, checkpoint)  # per environment
        model = _build_model(config, env, single.max_steps, rows * config.envs)
        _restore_agent(model, state, checkpoint)
        if config.demo_cloning:  # the demos are in the replay buffer, the cloning set here (DDPG)
            saved = rundir.load_arrays(run_dir / "demos.npz")
            obs = {k.removeprefix("obs/"): v for k, v in saved.items() if k.startswith("obs/")}
            if "actions" not in saved or not obs:
                raise DataError(f"{run_dir / 'demos.npz'} holds no demo actions and observations")
            model.set_demos(obs, saved["actions"], config.demo_cloning)
    else:
        # The whole run fits (SB3's default of 1e6 transitions costs seconds to allocate).
        rows = (config.episodes + config.demo_episodes + config.envs) * single.max_steps
        model = _build_model(config, env, single.max_steps, min(10**6, rows))
        if config.demo_episodes:
            # The training env and more of its kind, the demo episodes run together.
            together = min(config.lockstep_envs, config.demo_episodes)
            demo_envs = VectorPandaEnv(
                [single] + [make_env(config, encoder=single.encoder) for _ in range(together - 1)]
            )
            obs, actions = _add_demo_episodes(
                model, demo_envs, config.demo_episodes, config.demo_noise, config.seed
            )
            demo_envs.close()
            if config.algorithm == "ddpg":
                model.set_demos(obs, actions, config.demo_cloning)
            tmp = run_dir / "demos.partial.npz"
            with rundir.open_new(tmp) as f:
                np.savez(f, actions=actions, **{f"obs/{k}": v for k, v in obs.items()})
            os.replace(tmp, run_dir / "demos.npz")
    log = EpisodeLog(run_dir / "episodes.csv", config.episodes, config.progress, episodes, curve)
    log.save_every, log.checkpoint = config.checkpoint_every, checkpoint
    log.curve_every, log.curve_scenes, log.eval_env = (
        config.curve_every,
        config.curve_scenes,
        curve_env,
    )
    log.select, log.selected = config.select, selected
    remaining = config.episodes - len(log.rows)
    board = sb3_logger(run_dir, config.tensorboard)
    model.set_logger(board)
    if remaining > 0:
        model.learn(
            total_timesteps=(remaining + config.envs) * single.max_steps,
            callback=log,
            log_interval=1,  # SB3 dumps rollout/ep_rew_mean, success_rate every episode
            reset_num_timesteps=not checkpoint.exists(),
        )
        log.save()
    # else: killed after its last checkpoint, which holds every episode: nothing to redo (the
    # logger, never started, used to fail here on every rerun).
    board.close()
    final_policy = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
    _save_tensors({"policy": final_policy}, run_dir / "policy.pt")
    train_seconds = time.perf_counter() - started

    evaluation = evaluate_policy(model, eval_env, config.eval_episodes, seed=10_000)
    chosen = None
    if config.select and log.selected is not None:
        chosen = {k: v for k, v in log.selected.items() if k != "policy"}
        _save_tensors({"policy": log.selected["policy"]}, run_dir / "policy-selected.pt")
        try:
            model.policy.load_state_dict(log.selected["policy"])
        except (RuntimeError, KeyError) as e:  # a checkpoint's, checked only here
            raise DataError(
                f"{checkpoint}'s selected policy is not this run's ({rundir.one_line(e)})"
            ) from None
        # The best point is often the final policy: its test figures are already measured.
        picked = (
            evaluation
            if _same_tensors(log.selected["policy"], final_policy)
            else evaluate_policy(model, eval_env, config.eval_episodes, seed=10_000)
        )
        chosen.update(
            eval_success_rate=picked["success_rate"], eval_mean_reward=picked["mean_reward"]
        )
    eval_env.close()
    if curve_env is not eval_env:
        curve_env.close()
    rewards = [r["reward"] for r in log.rows]
    result = {
        "stage": config.stage,
        "scenes": config.scenes,
        "goal": config.goal,
        "algorithm": config.algorithm,
        "observation": config.observation,
        "encoder": config.encoder,
        "encoder_precision": _precision_of(eval_env.envs[0].encoder),
        "actions": config.actions,
        "demo_episodes": config.demo_episodes,
        "demo_cloning": config.demo_cloning,
        "episodes": len(log.rows),
        "max_steps": single.max_steps,
        "envs": config.envs,
        "env_steps": sum(r["steps"] for r in log.rows),
        "train_success_last_100": float(np.mean([r["success"] for r in log.rows[-100:]])),
        "eval_success_rate": evaluation["success_rate"],
        "eval_mean_reward": evaluation["mean_reward"],
        "eval_episodes": config.eval_episodes,
        "train_wall_s": train_seconds,
        "env_steps_per_s": sum(r["steps"] for r in log.rows) / max(train_seconds, 1e-9),
        "rewards": rewards,
        "heldout_curve": log.curve,
        # With select: the curve's best point (on validation scenes) and that policy's test
        # figures, beside the final policy's above.
        "selected": chosen,
    }
    label = (
        pathlib.Path(config.encoder).parent.name if config.encoder else f"oracle ({config.goal})"
    )
    plot_rewards({label: rewards}, run_dir / "rewards.png", f"{config.stage} stage")
    if log.curve:
        scenes = "validation scenes" if config.select else "first test scenes"
        _plot_heldout(
            {label: [log.curve]}, run_dir / "heldout.png", f"{config.stage} stage, {scenes}"
        )
    rundir.write_json(run_dir / "result.json", result)
    for leftover in (checkpoint, run_dir / "demos.npz"):
        leftover.unlink(missing_ok=True)  # the run is complete: policy.pt is what stays
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``clfd rl``'s flags: one per :class:`RLConfig` field (:mod:`clfd.flags`)."""
    flags.add_arguments(parser, RLConfig)


def run(args: argparse.Namespace) -> int:
    """DDPG + HER on embedding rewards: trains (or resumes) one agent and evaluates it."""
    config = RLConfig(**flags.given(args, RLConfig))
    if not config.data:
        raise InvalidInputError("--data DIR is required (the demos the goals come from)")
    config.validate()
    result = train_agent(config)
    print(
        f"{config.run_dir()}: {result['episodes']} episodes, success over the last 100: "
        f"{100 * result['train_success_last_100']:.0f} %, evaluation on "
        f"{result['eval_episodes']} held-out episodes: {100 * result['eval_success_rate']:.0f} %"
    )
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="clfd rl", description=run.__doc__)
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
