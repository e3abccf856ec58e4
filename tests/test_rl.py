"""The Gymnasium environment over the Rust world, and DDPG + HER from stable-baselines3."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from clfd import _native, data
from clfd.env import ENV_ID, STAGES, PandaPickPlaceEnv, goal_frames, make_vector_env, stage_success
from clfd.rl import RLConfig, train_agent
from clfd.train import TrainConfig, train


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
    return PandaPickPlaceEnv(small_demos, **{"robot_urdf": None, "max_steps": 20, **kwargs})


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


def test_env_passes_the_gymnasium_and_sb3_checkers(small_demos, encoder):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = _env(small_demos, encoder=encoder)
    check_env(env, skip_render_check=True)
    sb3_check_env(env)
    made = gym.make(ENV_ID, demos=small_demos, encoder=encoder, robot_urdf=None)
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
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        env.step(np.zeros(7, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(8, np.nan, np.float32))
    with pytest.raises(
        ValueError, match="gives 32-d embeddings but the environment expects embedding_dim=16"
    ):
        _env(small_demos, encoder=encoder, embedding_dim=16)
    with pytest.raises(ValueError, match="camera 'wrist' is not in"):
        _env(small_demos, encoder=encoder, camera="wrist")
    with pytest.raises(ValueError, match="needs an encoder"):
        _env(small_demos)


def test_vector_env_encodes_all_environments_in_one_call(small_demos, encoder):
    vec = make_vector_env(small_demos, 3, encoder=encoder, robot_urdf=None, max_steps=4)
    obs = vec.reset(seed=0)
    assert obs["observation"].shape == (3, 47)
    single = _env(small_demos, encoder=encoder, max_steps=4)
    single_obs, _ = single.reset(seed=0)
    np.testing.assert_allclose(obs["desired_goal"][0], single_obs["desired_goal"], rtol=1e-5)
    for _ in range(4):
        obs, rewards, terminated, truncated, infos = vec.step(np.zeros((3, 8), np.float32))
    assert truncated.all() and "final_observation" in infos[0] and rewards.shape == (3,)
    with pytest.raises(ValueError, match=r"shape \(3, 8\)"):
        vec.step(np.zeros((2, 8), np.float32))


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

        def predict(self, obs, deterministic=True):
            return self.space.sample(), None

    env = make_env(config, goal_split="val")
    env.action_space.seed(0)
    random = evaluate_policy(Random(env.action_space), env, 6, seed=10_000)
    assert result["eval_mean_reward"] > random["mean_reward"], (result, random)
