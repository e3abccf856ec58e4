"""The Gymnasium environment over the Rust world, and DDPG + HER from stable-baselines3."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import tempfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from clfd import DataError, InvalidInputError, _native, data, embed
from clfd.config import TrainConfig
from clfd.env import (
    ENV_ID,
    EVAL_SEEDS,
    STAGES,
    TRAINING_SEEDS,
    PandaPickPlaceEnv,
    VectorPandaEnv,
    demo_transitions,
    episode_steps,
    follow_demos,
    goal_frames,
    make_vector_env,
    stage_success,
)
from clfd.rl import RLConfig, _build_model, _check_resumable, evaluate_policy, make_env, train_agent
from clfd.train import train


@pytest.fixture(scope="module")
def encoder(small_demos, tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("enc") / "clfd"
    train(
        TrainConfig(
            data=small_demos, out=str(out), epochs=1, batch_size=16, frame_stride=6, progress=False
        )
    )
    return str(out / "best.pt")


def _env(small_demos, **kwargs) -> PandaPickPlaceEnv:
    # scenes="demos": these tests read the data set's own demos (the default is "scripted").
    settings = {"robot_urdf": None, "max_steps": 20, "scenes": "demos", **kwargs}
    return PandaPickPlaceEnv(small_demos, **settings)


def test_sim_binding_steps_renders_and_restores():
    sim = _native.Sim(seed=3)
    state = sim.reset(3)
    snapshot = sim.snapshot()
    moved = sim.step(np.full(8, 0.3, np.float32))
    assert moved["step"] == 1 and not np.array_equal(
        moved["joint_positions"], state["joint_positions"]
    )
    back = sim.restore(snapshot)
    np.testing.assert_array_equal(back["joint_positions"], state["joint_positions"])
    images = sim.render(["front", "top"], 32)
    assert images.shape == (2, 32, 32, 3) and images.dtype == np.uint8 and images.any()
    with pytest.raises(ValueError, match="expected 8 values"):
        sim.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        sim.step(np.full(8, np.nan, np.float32))
    with pytest.raises(ValueError, match="unknown camera"):
        sim.render(["side"], 32)


def test_end_effector_commands_move_the_grasp_point_through_the_worlds_ik():
    """+x, then -z, then a turn: each moves the grasp point (or hand) that way, about as far as
    asked (the arm lags: the IK commands 80 % of the correction per step), the other axes still."""
    sim = _native.Sim(seed=3)
    state = sim.reset(3)
    for axis, sign in ((0, 1.0), (2, -1.0)):
        start = state["tcp_position"].copy()
        command = np.zeros(5, np.float32)
        command[axis], command[4] = sign * 0.01, 1.0
        for _ in range(10):
            state = sim.step(sim.end_effector_action(command))
        moved = state["tcp_position"] - start
        assert 0.06 < sign * moved[axis] < 0.11, (axis, moved)
        others = np.delete(moved, axis)
        assert np.abs(others).max() < 0.01, (axis, moved)
    x_axis = lambda q: np.arctan2(2 * (q[0] * q[1] + q[3] * q[2]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))  # noqa: E731
    heading = x_axis(state["tcp_rotation"])
    for _ in range(10):
        state = sim.step(sim.end_effector_action(np.float32([0, 0, 0, 0.05, 1])))
    assert 0.3 < x_axis(state["tcp_rotation"]) - heading < 0.55
    action = sim.end_effector_action(np.float32([0, 0, 0.5, 0, -1]))  # far: the joints' limits
    assert action.shape == (8,) and action[7] == -1.0
    assert (np.abs(action[:7]) <= sim.joint_limits()[2] + 1e-6).all()
    with pytest.raises(ValueError, match="expected 5 values"):
        sim.end_effector_action(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        sim.end_effector_action(np.float32([0, np.nan, 0, 0, 0]))


def test_pick_goal_frames_were_unreachable_goal_states_pass_their_success_test(tmp_path):
    """The pick goal frame was the step before the stage switch (box 0.8 cm up) while pick
    success wanted 5 cm, so an agent reaching its goal exactly scored 0 %. Now one definition
    (the world's `picked`) drives the stage switch, the boundary, the goal frame and success:
    in 20 demos each stage's goal state passes that stage's test, stored and replayed."""
    out = tmp_path / "goals"
    report = data.generate(
        out,
        demos=20,
        resolution=16,
        cameras=["front", "top"],
        splits=(18, 1, 1),
        robot_urdf=None,
        jobs=2,
        progress=False,
    )
    assert report["written"] == 20, report
    store = data.DemoStore(str(out))
    sim = _native.Sim(seed=0)
    for demo, info in enumerate(store.demos()):
        states = store.states(demo)
        goals = {stage: goal_frames(store, demo, stage) for stage in STAGES}
        for stage, (start, goal) in goals.items():
            row = {k: v[goal] for k, v in states.items()}
            assert stage_success(stage, row), (info["index"], stage, goal)
            assert not stage_success(stage, {k: v[start] for k, v in states.items()})
        assert goals["pick"][1] == goals["place"][0] == info["stage_boundary"]
        assert not states["picked"][: info["stage_boundary"]].any()
        state = sim.reset(int(info["seed"]))
        for t, action in enumerate(states["action"][1:], start=1):
            state = sim.step(np.ascontiguousarray(action, dtype=np.float32))
            for stage, (_, goal) in goals.items():
                if t == goal:
                    assert stage_success(stage, state), (info["index"], stage, "replayed")
        np.testing.assert_allclose(
            state["joint_positions"], states["joint_positions"][-1], atol=1e-4
        )


def test_scripted_demo_is_the_data_sets_demo_of_the_same_seed(small_demos):
    """`Sim.scripted_demo(seed)` runs what `clfd gen-demos` records for that seed, minus the
    images: the same states row for row, and snapshots that restore the stage boundary."""
    store = data.DemoStore(small_demos)
    sim = _native.Sim(seed=0)
    for demo in (0, 3):
        info = store.demos()[demo]
        run = sim.scripted_demo(int(info["seed"]))
        assert run["success"] and run["failure"] is None
        assert run["steps"] == info["steps"] and run["stage_boundary"] == info["stage_boundary"]
        stored = store.states(demo)
        assert set(run["states"]) == set(stored)
        for key, values in stored.items():
            np.testing.assert_allclose(run["states"][key], values, atol=1e-5, err_msg=key)
        boundary = sim.restore(run["boundary_snapshot"])
        assert boundary["picked"] and boundary["stage"] == 1
        np.testing.assert_allclose(
            boundary["joint_positions"], stored["joint_positions"][info["stage_boundary"]]
        )
        assert sim.restore(run["last_snapshot"])["success"]


@pytest.mark.parametrize("stage", STAGES)
def test_scripted_scenes_are_fresh_reachable_and_held_out(small_demos, stage):
    """Scripted scenes: every episode a new seed from the training range, whose goal state
    passes the stage's test and whose demonstration the env's own actions can follow;
    evaluation seeds are another range, taken in turn."""
    env = _env(small_demos, stage=stage, goal="box", scenes="scripted", max_steps=None)
    seeds = set()
    for episode in range(3):
        _, info = env.reset(seed=episode)
        scene = env.scene
        assert scene is not None and scene.demo is None and info["demo"] == -1
        assert TRAINING_SEEDS <= info["scene_seed"] < EVAL_SEEDS
        seeds.add(info["scene_seed"])
        goal = {k: v[scene.goal] for k, v in scene.states.items()}
        assert stage_success(stage, goal)
        np.testing.assert_allclose(
            env._desired, scene.states["box_position"][scene.goal], atol=1e-6
        )
        assert env.sim.state()["grasped"] == (stage == "place")
    assert len(seeds) == 3
    transitions = demo_transitions(env, {"seed": TRAINING_SEEDS + 7}, hold=3)
    assert [t[4]["is_success"] for t in transitions[-10:]] == [True] * 10
    held_out = _env(
        small_demos, stage=stage, goal="box", scenes="scripted", seeds=[EVAL_SEEDS, EVAL_SEEDS + 1]
    )
    order = [held_out.reset(seed=k)[1]["scene_seed"] for k in range(3)]
    assert order == [EVAL_SEEDS, EVAL_SEEDS + 1, EVAL_SEEDS]
    with pytest.raises(ValueError, match="seeds needs scenes='scripted'"):
        _env(small_demos, seeds=[1])


def test_env_passes_the_gymnasium_and_sb3_checkers(small_demos, encoder):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = _env(small_demos, encoder=encoder)
    check_env(env, skip_render_check=True)
    sb3_check_env(env)
    made = gym.make(ENV_ID, demos=small_demos, encoder=encoder, robot_urdf=None, scenes="demos")
    obs, info = made.reset(seed=0)
    assert obs["observation"].shape == (32 + 7 + 7 + 1,)
    assert obs["desired_goal"].shape == obs["achieved_goal"].shape == (32,)
    assert "is_success" in info


def test_compute_reward_agrees_with_the_step_reward_and_is_vectorised(small_demos, encoder):
    env = _env(small_demos, encoder=encoder)
    obs, _ = env.reset(seed=1)
    achieved, desired, rewards = [], [], []
    for _ in range(5):
        obs, reward, _, _, info = env.step(env.action_space.sample())
        achieved.append(obs["achieved_goal"])
        desired.append(obs["desired_goal"])
        rewards.append(reward)
        assert reward == pytest.approx(
            float(env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        )
    batch = env.compute_reward(np.stack(achieved), np.stack(desired), [{}] * 5)
    np.testing.assert_allclose(batch, rewards, rtol=1e-6)
    assert (batch < 0).all()
    sparse = _env(small_demos, encoder=encoder, reward="sparse", threshold=1e9)
    assert sparse.compute_reward(np.zeros(32), np.ones(32), {}) == 0.0


def test_place_resets_have_the_box_in_the_gripper(small_demos):
    env = _env(small_demos, stage="place", goal="box")
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        state = env.sim.state()
        assert state["grasped"] and state["stage"] == 1
        assert state["box_position"][2] > 0.04  # lifted off the table
        assert not info["is_success"]
    pick = _env(small_demos, stage="pick", goal="box")
    pick.reset(seed=0)
    assert not pick.sim.state()["grasped"]


def test_bad_actions_and_mismatched_encoders_raise(small_demos, encoder):
    env = _env(small_demos, encoder=encoder)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        env.step(np.zeros(7, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(5, np.nan, np.float32))
    joint = _env(small_demos, encoder=encoder, actions="joint")
    joint.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        joint.step(np.zeros(5, np.float32))
    with pytest.raises(ValueError, match="actions must be one of end_effector, joint"):
        _env(small_demos, encoder=encoder, actions="torque")
    with pytest.raises(
        ValueError, match="gives 32-d embeddings but the environment expects embedding_dim=16"
    ):
        _env(small_demos, encoder=encoder, embedding_dim=16)
    with pytest.raises(ValueError, match="camera 'wrist' is not in"):
        _env(small_demos, encoder=encoder, camera="wrist")
    with pytest.raises(ValueError, match="needs an encoder"):
        _env(small_demos)


def test_vector_env_returns_what_gymnasiums_sync_vector_env_returns(small_demos, encoder):
    """Gymnasium has no vector-env checker: ours is held to its own SyncVectorEnv (same-step
    autoreset) over the same environments, step by step through two episode ends, and to the
    VectorEnv API (batched spaces, info masks, final_obs, gym.make_vec). In fp32: bf16 rounds
    a batch otherwise than one image (its own test)."""
    kwargs = {
        "encoder": encoder,
        "robot_urdf": None,
        "max_steps": 3,
        "scenes": "demos",
        "precision": "fp32",
    }
    vec = make_vector_env(small_demos, 3, **kwargs)
    assert isinstance(vec, gym.vector.VectorEnv)
    sync = gym.vector.SyncVectorEnv(
        [lambda: PandaPickPlaceEnv(small_demos, **kwargs) for _ in range(3)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    assert vec.observation_space == sync.observation_space
    assert vec.action_space == sync.action_space
    obs, infos = vec.reset(seed=5)
    expected, expected_infos = sync.reset(seed=5)
    assert obs in vec.observation_space
    for key in obs:
        np.testing.assert_allclose(obs[key], expected[key], rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(infos["demo"], expected_infos["demo"])
    vec.action_space.seed(0)
    for step in range(7):
        actions = vec.action_space.sample()
        got = vec.step(actions)
        want = sync.step(actions)
        for key in got[0]:
            np.testing.assert_allclose(got[0][key], want[0][key], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(got[2], want[2])
        np.testing.assert_array_equal(got[3], want[3])
        assert got[1].dtype == want[1].dtype and got[3].dtype == np.bool_
        assert got[4].keys() == want[4].keys(), step
        if want[3].any():
            np.testing.assert_array_equal(got[4]["_final_obs"], want[4]["_final_obs"])
            for mine, theirs in zip(got[4]["final_obs"], want[4]["final_obs"], strict=True):
                np.testing.assert_allclose(
                    mine["achieved_goal"], theirs["achieved_goal"], atol=1e-5
                )
    assert step >= 2 * kwargs["max_steps"]
    with pytest.raises(ValueError, match=r"shape \(3, 5\)"):
        vec.step(np.zeros((2, 5), np.float32))
    made = gym.make_vec(
        ENV_ID, 2, vectorization_mode="vector_entry_point", demos=small_demos, **kwargs
    )
    assert isinstance(made, type(vec)) and made.num_envs == 2
    # One copy of the encoder for all (only the first's is called: each used to load its own).
    assert all(env.encoder is vec.envs[0].encoder for env in vec.envs)
    assert made.envs[1].encoder is made.envs[0].encoder


def test_held_out_scenes_evaluated_in_a_batch_give_what_one_after_another_gives(
    small_demos, encoder
):
    """evaluate_policy on a vector env runs num_envs held-out scenes at a time (the last
    batch short) with one encoder call per step: the same scenes, successes and rewards as
    one env scene after scene (fp32: bf16 rounds a batch otherwise than one image)."""
    config = RLConfig(
        data=small_demos,
        encoder=encoder,
        robot_urdf="",
        scenes="demos",
        max_steps=6,
        precision="fp32",
        progress=False,
    )
    single = make_env(config, evaluation=True)
    model = _build_model(config, single, single.max_steps, buffer_size=100)
    one_by_one = evaluate_policy(model, single, 5, seed=10_000)
    batched = VectorPandaEnv([make_env(config, evaluation=True) for _ in range(3)])
    together = evaluate_policy(model, batched, 5, seed=10_000)
    assert together["success_rate"] == one_by_one["success_rate"]
    assert together["mean_reward"] == pytest.approx(one_by_one["mean_reward"], rel=1e-4)
    assert [env._steps for env in batched.envs] == [6, 6, 6]  # 3 + 2 scenes, none reset after
    assert batched.envs[2].scene.demo == single.goal_demos[2 % len(single.goal_demos)]


def test_episodes_last_one_and_a_half_demonstrated_stages_and_gym_make_says_so(small_demos):
    store = data.DemoStore(small_demos)
    for stage in STAGES:
        longest = max(
            goal - start
            for goal, start in (
                goal_frames(store, d, stage)[::-1] for d in range(len(store.demos()))
            )
        )
        env = PandaPickPlaceEnv(
            small_demos, goal="box", stage=stage, robot_urdf=None, scenes="demos"
        )
        assert env.max_steps == episode_steps(store, stage) == math.ceil(1.5 * longest)
        made = gym.make(
            ENV_ID, demos=small_demos, goal="box", stage=stage, robot_urdf=None, scenes="demos"
        )
        assert made.spec.max_episode_steps == env.max_steps
    assert longest > 50  # the old fixed 50 steps were shorter than a demonstration
    env = PandaPickPlaceEnv(small_demos, goal="box", robot_urdf=None, max_steps=4, scenes="demos")
    env.reset(seed=0)
    truncated = [env.step(env.action_space.sample())[3] for _ in range(4)]
    assert truncated == [False, False, False, True]


@pytest.mark.parametrize("actions", ["end_effector", "joint"])
def test_demo_transitions_through_the_envs_own_actions_do_the_stage(small_demos, actions):
    """The goal demo, replayed closed-loop through the environment's action space, picks the
    box (and places it), so the transitions that seed a replay buffer are successful ones."""
    for stage in STAGES:
        env = PandaPickPlaceEnv(
            small_demos, goal="box", stage=stage, actions=actions, robot_urdf=None, scenes="demos"
        )
        for demo in env.goal_demos:
            transitions = demo_transitions(env, {"demo": demo}, hold=3)
            successes = [t[4]["is_success"] for t in transitions]
            assert len(transitions) == env.max_steps
            assert successes[-20:] == [True] * 20, (stage, actions, successes)
            assert not successes[0]
            obs, action, reward, next_obs, info, expert = transitions[0]
            assert obs in env.observation_space and action in env.action_space
            assert reward == pytest.approx(
                float(env.compute_reward(next_obs["achieved_goal"], next_obs["desired_goal"], info))
            )


def test_demos_followed_together_give_the_transitions_of_one_after_another(small_demos, encoder):
    """follow_demos replays several envs' scenes in lockstep, one encoder call per step: the
    same actions, experts, rewards and successes as demo_transitions one scene at a time
    (fp32), with each env's noise its own."""
    kwargs = {"encoder": encoder, "stage": "pick", "precision": "fp32", "max_steps": 30}
    envs = [_env(small_demos, **kwargs) for _ in range(2)]
    demos = [envs[0].goal_demos[k % len(envs[0].goal_demos)] for k in (0, 1)]
    alone = [demo_transitions(envs[0], {"demo": d}, hold=3) for d in demos]
    vec = VectorPandaEnv(envs)
    first = [env.reset(options={"demo": d})[0] for env, d in zip(envs, demos, strict=True)]
    together = follow_demos(vec, first, [0.0, 0.0], hold=3)
    for one, other in zip(alone, together, strict=True):
        assert len(one) == len(other) == 30
        for a, b in zip(one, other, strict=True):
            np.testing.assert_allclose(a[1], b[1], atol=1e-4)  # action
            np.testing.assert_allclose(a[5], b[5], atol=1e-4)  # expert
            assert a[2] == pytest.approx(b[2], rel=1e-4, abs=1e-4)
            assert a[4]["is_success"] == b[4]["is_success"]
    noisy = follow_demos(
        vec,
        [env.reset(options={"demo": d})[0] for env, d in zip(envs, demos, strict=True)],
        [0.0, 0.5],
        np.random.default_rng(0),
        hold=3,
    )
    assert all(np.array_equal(t[1], t[5]) for t in noisy[0])
    assert not any(np.array_equal(t[1], t[5]) for t in noisy[1])


def test_end_effector_replay_carries_the_box_and_tolerates_noise_on_the_real_panda(tiny_demos):
    """With the real Panda (the default robot) the closed-loop replay swung the arm by 10 cm
    while carrying the box and dropped it in 9 of 10 place scenes, and action noise of 0.1
    broke 8 of 10 picks: end-effector commands measured from the lagging arm were added to the
    motors' targets, which run ahead of it, so every closed loop integrated twice. They are now
    position control (the motors' targets become the IK solution), and place keeps the hand's
    heading instead of turning to the box it holds."""
    rng = np.random.default_rng(0)
    for stage, noise in (("pick", 0.1), ("place", 0.0)):
        env = PandaPickPlaceEnv(tiny_demos, goal="box", stage=stage, scenes="scripted")
        for k in range(3):
            transitions = demo_transitions(env, {"seed": EVAL_SEEDS + k}, noise=noise, rng=rng)
            assert transitions[-1][4]["is_success"], (stage, k)


def test_rl_refuses_no_episodes_and_a_run_directory_with_other_settings(
    small_demos, tmp_path, capsys
):
    from clfd import cli

    for episodes in (0, -3):
        with pytest.raises(ValueError, match="episodes must be at least 1"):
            train_agent(RLConfig(data=small_demos, goal="box", episodes=episodes))
        argv = ["rl", "--data", small_demos, "--goal", "box", "--episodes", str(episodes)]
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"clfd rl: error: episodes must be at least 1, got {episodes}"], err
    out = tmp_path / "run"
    out.mkdir()
    saved = {"data": small_demos, "goal": "box", "stage": "place", "episodes": 1}
    (out / "config.json").write_text(json.dumps(saved))
    with pytest.raises(
        ValueError, match=r"holds a run with other settings \(.*stage: 'place' -> 'pick'"
    ):
        train_agent(RLConfig(data=small_demos, goal="box", robot_urdf="", out=str(out)))
    assert not (out / "episodes.csv").exists()


def test_rl_killed_after_its_last_checkpoint_could_never_finish(small_demos, tmp_path, monkeypatch):
    # The rerun found every episode in the checkpoint, skipped learning and then failed on
    # every attempt with "'EpisodeLog' object has no attribute 'model'".
    import clfd.rl

    config = RLConfig(
        data=small_demos, goal="box", robot_urdf="", out=str(tmp_path / "run"), episodes=2,
        max_steps=8, learning_starts=4, batch_size=8, checkpoint_every=1, eval_episodes=1,
        progress=False,
    )  # fmt: skip

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # as if killed during evaluation, after the last checkpoint

    monkeypatch.setattr(clfd.rl, "evaluate_policy", killed)
    with pytest.raises(KeyboardInterrupt):
        train_agent(config)
    assert (tmp_path / "run/checkpoint.pt").exists()
    monkeypatch.undo()
    result = train_agent(config)
    assert result["episodes"] == 2 and (tmp_path / "run/result.json").exists()


def test_rl_logs_sb3_scalars_to_tensorboard_and_keeps_episodes_csv(small_demos, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    config = RLConfig(
        data=small_demos, goal="box", out=str(out), episodes=3, max_steps=8, learning_starts=4,
        batch_size=8, eval_episodes=1, progress=False,
    )  # fmt: skip
    train_agent(config)  # robot_urdf "auto": the data set's own (bundled) robot
    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"rollout/ep_rew_mean", "rollout/success_rate", "train/actor_loss"} <= tags, tags
    rows = (out / "episodes.csv").read_text().splitlines()
    assert len(rows) == 1 + 3
    first = float(rows[1].split(",")[2])
    # SB3 dumps after each episode: the first point is the first episode's reward.
    assert events.Scalars("rollout/ep_rew_mean")[0].value == pytest.approx(first, rel=1e-5)


def test_the_env_simulates_the_data_sets_robot_and_refuses_another(small_demos):
    # #18: small_demos has the bundled Panda; "auto" took example-robot-data's and the place
    # stage then failed with a replay mismatch unless one passed an undocumented "".
    env = PandaPickPlaceEnv(small_demos, goal="box", stage="place", max_steps=4, scenes="demos")
    assert env.robot_urdf is None
    env.reset(seed=0)  # replays a demo to its stage boundary
    real = data.panda_urdf()
    assert real is not None, "example-robot-data is a dependency"
    with pytest.raises(ValueError, match=r"was made with robot panda_lowpoly .*not panda"):
        PandaPickPlaceEnv(small_demos, goal="box", robot_urdf=real, scenes="demos")


def test_rl_without_val_demos_fails_before_training(tmp_path):
    out = tmp_path / "noval"
    data.generate(out, demos=2, resolution=16, cameras=["front"], splits=(1, 0, 1),
                  robot_urdf=None, jobs=2, progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="no demos in split 'val'"):
        train_agent(
            RLConfig(
                data=str(out), goal="box", scenes="demos", robot_urdf="", out=str(tmp_path / "r")
            )
        )
    assert not (tmp_path / "r").exists()


def test_ddpg_her_learns_to_reach_the_box_beyond_random(small_demos, tmp_path):
    from clfd.rl import evaluate_policy, make_env

    config = RLConfig(
        data=small_demos,
        goal="reach",
        robot_urdf="",
        out=str(tmp_path / "rl"),
        episodes=60,
        max_steps=25,
        learning_starts=100,
        train_every=1,
        batch_size=128,
        eval_episodes=6,
        checkpoint_every=20,
        progress=False,
    )
    result = train_agent(config)
    assert result["episodes"] == 60 and len(result["rewards"]) == 60
    assert (tmp_path / "rl/rewards.png").read_bytes()[:4] == b"\x89PNG"

    class Random:
        def __init__(self, space):
            self.space = space

        def predict(self, obs, deterministic=True):  # a batch of observations, as SB3's
            return np.stack([self.space.sample() for _ in obs["observation"]]), None

    env = make_env(config, evaluation=True)
    env.action_space.seed(0)
    random = evaluate_policy(Random(env.action_space), env, 6, seed=10_000)
    assert result["eval_mean_reward"] > random["mean_reward"], (result, random)


def test_oracle_learns_to_pick_in_scenes_it_never_saw(small_demos, tmp_path):
    """The issue's smallest claim that RL works: a seeded oracle (true box position) with
    end-effector actions, trained on scripted scenes (a fresh one every episode) with 20 demo
    episodes in its replay buffer and the cloning loss on them, picks the box in held-out
    scenes after 10 episodes, judged by the task's own success test (box held 2 cm clear of
    the table at the episode's end). Measured: 75 % of 20 held-out scenes for seed 0 (on a
    Sapphire Rapids Xeon; torch's kernels differ by CPU, so other machines follow other
    trajectories): the test asks for one success in 8 scenes from one of two seeds."""
    outcomes = []
    for seed in (0, 1):
        config = RLConfig(
            data=small_demos,
            goal="box",
            stage="pick",
            robot_urdf="",
            out=str(tmp_path / f"pick-s{seed}"),
            episodes=10,
            demo_episodes=20,
            demo_cloning=1.0,
            eval_episodes=8,
            checkpoint_every=100,
            seed=seed,
            progress=False,
            tensorboard=False,
        )
        result = train_agent(config)
        assert result["max_steps"] == episode_steps(data.DemoStore(small_demos), "pick")
        assert result["actions"] == "end_effector" and result["scenes"] == "scripted"
        with open(config.run_dir() / "episodes.csv") as f:
            scenes = [int(row["scene_seed"]) for row in csv.DictReader(f)]
        assert len(set(scenes)) == 10 and all(TRAINING_SEEDS <= s < EVAL_SEEDS for s in scenes)
        outcomes.append(result["eval_success_rate"])
        if outcomes[-1] > 0:
            break
    assert max(outcomes) > 0, outcomes


def test_rl_with_several_envs_learns_from_all_of_them(small_demos, tmp_path):
    """`clfd rl --envs 2`: SB3's DDPG + HER over the batched vector env, demo episodes added
    two at a time, every finished episode of either env logged with its own scene."""
    config = RLConfig(
        data=small_demos,
        goal="box",
        robot_urdf="",
        out=str(tmp_path / "two"),
        envs=2,
        episodes=4,
        max_steps=12,
        demo_episodes=3,  # rounded up to 4: two parallel pairs
        demo_cloning=1.0,
        eval_episodes=1,
        checkpoint_every=2,
        progress=False,
        tensorboard=False,
    )
    result = train_agent(config)
    assert result["envs"] == 2 and result["episodes"] == 4
    assert result["encoder_precision"] is None  # the oracle has no encoder
    with open(config.run_dir() / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["steps"]) for r in rows] == [12] * 4
    assert len({r["scene_seed"] for r in rows}) == 4
    with pytest.raises(ValueError, match="envs must be at least 1"):
        train_agent(dataclasses.replace(config, envs=0))


def test_rl_without_tensorboard_leaves_no_sb3_folder_in_tmp(small_demos, tmp_path, monkeypatch):
    """SB3's default logger made a /tmp/SB3-<date> folder per run when TensorBoard was off."""
    system_tmp = tmp_path / "system-tmp"
    system_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(system_tmp))
    config = RLConfig(
        data=small_demos,
        goal="box",
        robot_urdf="",
        out=str(tmp_path / "run"),
        episodes=1,
        max_steps=4,
        eval_episodes=1,
        progress=False,
        tensorboard=False,
    )
    train_agent(config)
    assert [p.name for p in system_tmp.iterdir()] == []


def test_fused_encoder_gives_the_eager_embeddings(small_demos, encoder):
    """The env's encoder runs with batch norm folded into the convolutions (torch.fx), in
    channels_last like the network it was made from, and embeds as eager mode does."""
    env = _env(small_demos, encoder=encoder, precision="fp32")
    frames = data.DemoStore(small_demos).read_batch([0, 0, 1], [0, 5, 9], ["front"] * 3)
    assert env.encoder.optimize
    fused = env.encoder(frames)
    network = env.encoder._fused
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in network.modules())
    conv = next(m for m in network.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    env.encoder.optimize = False
    eager = env.encoder(frames)
    np.testing.assert_allclose(fused, eager, rtol=1e-4, atol=1e-4)
    assert fused.shape == (3, 32) and fused.dtype == np.float32


def test_bf16_encoder_runs_channels_last_and_stays_near_the_fp32_embeddings(small_demos, encoder):
    """The env's precision: bf16 (what auto picks on CPUs with AMX or AVX512-BF16) moves the
    network to channels_last, where oneDNN's bf16 kernels are fast, and keeps the embeddings
    within a few percent of fp32's; auto is fp32 where the CPU has no bf16."""
    frames = data.DemoStore(small_demos).read_batch(
        [0, 0, 1, 1], [0, 5, 9, 3], ["front", "top", "front", "overhead"]
    )
    fp32 = _env(small_demos, encoder=encoder, precision="fp32").encoder
    bf16 = _env(small_demos, encoder=encoder, precision="bf16").encoder
    assert not fp32.bf16 and bf16.bf16
    weights = next(p for p in bf16.model.parameters() if p.dim() == 4)
    assert weights.is_contiguous(memory_format=torch.channels_last)
    want, got = fp32(frames), bf16(frames)
    assert got.dtype == np.float32 and got.shape == want.shape
    relative = np.linalg.norm(got - want, axis=1) / np.linalg.norm(want, axis=1)
    assert relative.max() < 0.05, relative
    moved = np.linalg.norm(want[1:] - want[:-1], axis=1)  # what another frame changes
    assert relative.max() * np.linalg.norm(want, axis=1).max() < moved.min(), (relative, moved)
    auto = _env(small_demos, encoder=encoder, precision="auto").encoder
    assert auto.bf16 == embed.cpu_has_fast_bf16()


def test_runs_saved_before_the_precision_setting_are_reused_under_any_precision(
    small_demos, tmp_path
):
    """Before the env's precision was a choice its encoder ran fp32; such a run's config.json
    lacks the key. Precision is how the encoder computes (auto resolves per machine), so the
    run resumes or is reused under any precision, while another stage is still refused."""
    config = RLConfig(data=small_demos, goal="box", robot_urdf="", out=str(tmp_path / "run"))
    saved = dataclasses.asdict(config)
    del saved["precision"]
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text(json.dumps(saved))
    for precision in ("auto", "fp32", "bf16"):
        _check_resumable(tmp_path / "run", dataclasses.replace(config, precision=precision))
    with pytest.raises(DataError, match="stage"):
        _check_resumable(tmp_path / "run", dataclasses.replace(config, stage="place"))


def _kill_after_the_first_checkpoint(config: RLConfig, monkeypatch) -> None:
    """Runs ``config`` until its first checkpoint is written, then interrupts it, as a kill."""
    import clfd.rl

    original = clfd.rl._save_tensors

    def killed(state, path):
        original(state, path)
        if path.name == "checkpoint.pt":
            raise KeyboardInterrupt

    monkeypatch.setattr(clfd.rl, "_save_tensors", killed)
    with pytest.raises(KeyboardInterrupt):
        train_agent(config)
    monkeypatch.undo()


def test_the_held_out_curve_measures_the_same_scenes_without_noise_and_survives_a_kill(
    small_demos, tmp_path, monkeypatch
):
    # #29: the success plot showed training episodes with exploration noise (flat zeros while
    # the held-out figure was 69 %): the curve is now the deterministic policy on fixed scenes.
    from clfd.rl import evaluate_policy, load_agent, make_env

    config = RLConfig(
        data=small_demos, goal="box", robot_urdf="", out=str(tmp_path / "run"), episodes=4,
        max_steps=8, learning_starts=4, batch_size=8, checkpoint_every=2, eval_episodes=2,
        curve_every=2, curve_scenes=2, progress=False, tensorboard=False,
    )  # fmt: skip
    _kill_after_the_first_checkpoint(config, monkeypatch)
    result = train_agent(config)
    curve = result["heldout_curve"]
    assert [p["episode"] for p in curve] == [0, 2, 4], curve  # kept through the kill
    assert [p["env_steps"] for p in curve] == [0, 16, 32]
    rows = list(csv.DictReader(open(tmp_path / "run/heldout.csv")))
    assert [int(r["episode"]) for r in rows] == [0, 2, 4]
    assert (tmp_path / "run/heldout.png").read_bytes()[:4] == b"\x89PNG"
    agent, env = load_agent(tmp_path / "run"), make_env(config, evaluation=True)
    first = evaluate_policy(agent, env, 2, seed=10_000)
    again = evaluate_policy(agent, env, 2, seed=10_000)  # the same scenes, the same policy
    assert first == again
    assert math.isclose(first["success_rate"], curve[-1]["success_rate"])


def test_select_keeps_the_policy_of_the_curves_best_validation_point_through_a_kill(
    small_demos, tmp_path, monkeypatch
):
    # #29: the curve's scenes were the first test scenes, so a policy chosen on the curve was
    # chosen on the test; with select the curve runs on validation scenes apart from them.
    from clfd.env import VALIDATION_SEEDS
    from clfd.rl import load_agent

    config = RLConfig(
        data=small_demos, goal="box", robot_urdf="", out=str(tmp_path / "run"), episodes=4,
        max_steps=8, learning_starts=4, batch_size=8, checkpoint_every=2, eval_episodes=2,
        curve_every=2, curve_scenes=2, select=True, progress=False, tensorboard=False,
    )  # fmt: skip
    validation, test = make_env(config, validation=True), make_env(config, evaluation=True)
    assert validation.seeds == [VALIDATION_SEEDS, VALIDATION_SEEDS + 1]
    assert not set(validation.seeds) & set(test.seeds)
    _kill_after_the_first_checkpoint(config, monkeypatch)  # the selection so far is in it
    result = train_agent(config)
    curve, chosen = result["heldout_curve"], result["selected"]
    best = max(curve, key=lambda p: p["success_rate"])  # the first of equal points
    assert (chosen["episode"], chosen["success_rate"]) == (best["episode"], best["success_rate"])
    agent = load_agent(tmp_path / "run", selected=True)
    on_validation = evaluate_policy(agent, validation, 2, seed=10_000)
    assert math.isclose(on_validation["success_rate"], chosen["success_rate"])
    on_test = evaluate_policy(agent, test, 2, seed=10_000)
    assert math.isclose(on_test["success_rate"], chosen["eval_success_rate"])
    final = torch.load(tmp_path / "run/policy.pt", weights_only=True)["policy"]
    picked = torch.load(tmp_path / "run/policy-selected.pt", weights_only=True)["policy"]
    same = all(torch.equal(final[k], picked[k]) for k in final)
    assert same == (chosen["episode"] == curve[-1]["episode"])
    with pytest.raises(InvalidInputError, match="select chooses the policy"):
        RLConfig(data=small_demos, goal="box", select=True).validate()  # no curve


def test_select_does_not_evaluate_the_final_policy_twice_when_it_is_the_best_point(
    small_demos, tmp_path, monkeypatch
):
    # #29: with select, a run whose best curve point was its last evaluated the same policy on
    # the same 100 test scenes twice (a minute or more of a bench run).
    import clfd.rl
    from clfd.env import VALIDATION_SEEDS

    real, on_test, on_validation = clfd.rl.evaluate_policy, [], []

    def rising_curve(model, env, episodes, seed):  # every curve point beats the one before
        result = real(model, env, episodes, seed)
        first = env.envs[0] if hasattr(env, "envs") else env
        if first.seeds[0] == VALIDATION_SEEDS:
            on_validation.append(episodes)
            return {**result, "success_rate": len(on_validation) / 10}
        on_test.append(episodes)
        return result

    monkeypatch.setattr(clfd.rl, "evaluate_policy", rising_curve)
    config = RLConfig(
        data=small_demos, goal="box", robot_urdf="", out=str(tmp_path / "run"), episodes=4,
        max_steps=8, learning_starts=4, batch_size=8, eval_episodes=2, curve_every=2,
        curve_scenes=2, select=True, progress=False, tensorboard=False,
    )  # fmt: skip
    result = train_agent(config)
    chosen = result["selected"]
    assert chosen["episode"] == result["heldout_curve"][-1]["episode"] == 4
    assert on_test == [2]  # the final policy, once
    assert chosen["eval_success_rate"] == result["eval_success_rate"]
    assert chosen["eval_mean_reward"] == result["eval_mean_reward"]


def test_every_agent_can_see_the_same_state_so_that_only_the_reward_differs(small_demos, encoder):
    # #29: the oracle saw the box and was rewarded by the true distance, an embedding agent
    # saw only the embedding: two differences at once. observation="state" gives both the
    # oracle's features and the goal pad's position; the goal (and so the reward) stays theirs.
    rewarded_by_embedding = _env(small_demos, encoder=encoder, observation="state")
    oracle = _env(small_demos, goal="box", observation="state")
    a, _ = rewarded_by_embedding.reset(
        seed=0, options={"demo": rewarded_by_embedding.goal_demos[0]}
    )
    b, _ = oracle.reset(seed=0, options={"demo": oracle.goal_demos[0]})
    np.testing.assert_allclose(a["observation"], b["observation"], atol=1e-6)
    assert a["observation"].shape == (13 + 15,)
    np.testing.assert_allclose(a["observation"][10:13], oracle._state["goal_position"])
    assert a["achieved_goal"].shape == (32,) and b["achieved_goal"].shape == (3,)
    action = np.zeros(oracle.action_space.shape, np.float32)
    _, reward, *_ = rewarded_by_embedding.step(action)
    obs, *_ = rewarded_by_embedding.step(action)
    expected = -np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"])
    assert math.isfinite(reward) and reward <= 0
    assert rewarded_by_embedding.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}) == (
        pytest.approx(expected)
    )
    # The embedding as the observation of an oracle-rewarded agent, and the default unchanged.
    seeing = _env(small_demos, goal="box", encoder=encoder, observation="embedding")
    assert seeing.observation_space["observation"].shape == (32 + 15,)
    assert _env(small_demos, goal="box").observation_space["observation"].shape == (10 + 15,)
    with pytest.raises(InvalidInputError, match="needs an encoder checkpoint"):
        _env(small_demos, goal="box", observation="embedding")
    with pytest.raises(InvalidInputError, match="observation must be one of"):
        _env(small_demos, goal="box", observation="pixels")


def test_xirls_goal_is_the_mean_of_the_training_demos_ends_and_a_start_is_rewarded_about_minus_1(
    small_demos, encoder
):
    # #29: XIRL's reward beside the paper's: one goal (the mean stage-end embedding of the
    # training demos), distances on L2-normalised embeddings, scaled by the start distance.
    env = _env(small_demos, encoder=encoder, goal_embedding="mean", distance="normalised")
    first, _ = env.reset(seed=0, options={"demo": env.goal_demos[0]})
    scripted, _ = env.reset(seed=1, options={"seed": EVAL_SEEDS})
    np.testing.assert_array_equal(first["desired_goal"], scripted["desired_goal"])
    assert np.linalg.norm(first["desired_goal"]) == pytest.approx(1.0, abs=1e-5)
    assert np.linalg.norm(first["achieved_goal"]) == pytest.approx(1.0, abs=1e-5)
    start = float(env.compute_reward(first["achieved_goal"], first["desired_goal"], {}))
    assert -3.0 < start < -0.2, start  # about -1: the scale is the training starts' distance
    paper = _env(small_demos, encoder=encoder)
    obs, _ = paper.reset(seed=0, options={"demo": paper.goal_demos[0]})
    assert paper.reward_scale == 1.0 and not np.allclose(obs["desired_goal"], first["desired_goal"])
    batch = env.compute_reward(np.stack([first["achieved_goal"]] * 4), first["desired_goal"], {})
    assert batch.shape == (4,) and np.allclose(batch, start)
    with pytest.raises(InvalidInputError, match="goal_embedding must be one of"):
        _env(small_demos, encoder=encoder, goal_embedding="last")


def test_mean_goal_contrast_compares_the_held_out_demos_stage_ends_and_starts_with_the_goal(
    small_demos, encoder
):
    # #29: XIRL's reward failed on place (0-5 %); its one goal is as far from a held-out
    # demo's successful end as from its start. The figure is the held-out demos', not the
    # training demos' that make the goal.
    env = _env(small_demos, encoder=encoder, goal_embedding="mean", distance="normalised")
    infos = env.store.demos()
    held_out = [d for d, info in enumerate(infos) if info["split"] != "train"]
    assert held_out and len(held_out) < len(infos)
    goal = env.reset(seed=0)[0]["desired_goal"]
    bounds = [goal_frames(env.store, demo, "pick") for demo in held_out]
    distances = []
    for which in (0, 1):  # the starts in one batch, the ends in another, as the env encodes
        frames = [
            env.store.read_frame(d, b[which], "front")
            for d, b in zip(held_out, bounds, strict=True)
        ]
        embeddings = env.encoder(np.stack(frames))  # bf16 may differ with the batch: keep it
        embeddings /= np.linalg.norm(embeddings, axis=1, keepdims=True)
        distances.append(np.linalg.norm(embeddings - goal, axis=1))
    expected = float(np.mean(distances[1] / distances[0]))
    assert env.mean_goal_contrast() == pytest.approx(expected, rel=1e-4)
    assert 0.0 < expected < 3.0
    with pytest.raises(InvalidInputError, match="needs goal_embedding='mean'"):
        _env(small_demos, encoder=encoder).mean_goal_contrast()


def test_sac_with_her_trains_resumes_with_its_entropy_coefficient_and_loads(
    small_demos, tmp_path, monkeypatch
):
    # #29: SAC + HER beside DDPG + HER, at the same budget and through the same run directory.
    import torch
    from clfd.rl import load_agent

    config = RLConfig(
        data=small_demos, goal="box", robot_urdf="", out=str(tmp_path / "run"), episodes=4,
        max_steps=8, learning_starts=4, batch_size=8, checkpoint_every=2, eval_episodes=1,
        algorithm="sac", progress=False, tensorboard=False,
    )  # fmt: skip
    _kill_after_the_first_checkpoint(config, monkeypatch)
    saved = torch.load(tmp_path / "run/checkpoint.pt", weights_only=True)
    assert "log_ent_coef" in saved and "ent_coef_optimizer" in saved
    result = train_agent(config)
    assert result["algorithm"] == "sac" and result["episodes"] == 4
    agent = load_agent(tmp_path / "run")
    assert type(agent).__name__ == "SAC"
    with pytest.raises(ValueError, match="demo_cloning is DDPG's"):
        RLConfig(data=small_demos, algorithm="sac", demo_episodes=2, demo_cloning=1.0).validate()


def test_env_bench_counts_the_multiply_adds_of_convolutions_and_linear_layers():
    from clfd.bench.env import _multiply_adds

    network = torch.nn.Sequential(
        torch.nn.Conv2d(3, 8, 3),  # 8 x 8 x 8 outputs of 3 * 3 * 3 each
        torch.nn.Conv2d(8, 8, 1, groups=4),  # 8 x 8 x 8 outputs of 2 each
        torch.nn.Flatten(),
        torch.nn.Linear(512, 4),  # 4 outputs of 512 each
    )
    assert _multiply_adds(network, torch.zeros(2, 3, 10, 10)) == 2 * (512 * 27 + 512 * 2 + 4 * 512)


def test_env_bench_ceiling_is_the_cores_over_one_env_steps_stages(small_demos, encoder):
    import os

    from clfd.bench.env import _describe_ceiling, _multiply_adds, ceiling

    limit = ceiling(small_demos, encoder, "front", 8, 0.05)
    cores = os.cpu_count()
    assert limit["cores"] == cores and limit["share"] == -(-8 // cores)
    stages = limit["physics"] + limit["render"] + limit["encode"] + limit["rest"]
    assert min(limit["physics"], limit["render"], limit["encode"]) > 0 <= limit["rest"]
    assert limit["steps_per_s"] == pytest.approx(cores / stages)
    loaded = embed.Encoder.load(encoder)
    size = loaded.config.image_size
    assert limit["multiply_adds"] == _multiply_adds(loaded.model, torch.zeros(1, 3, size, size)) > 0
    assert f"at most {limit['steps_per_s']:.0f} steps/s" in _describe_ceiling(limit, 8)
