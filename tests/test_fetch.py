"""Tests for gwm_gym.capture.fetch and GWMReal-Fetch-v0: views, hidden goal, layouts, exact restore, the goal
reward, the scripted experts, Gymnasium's and SB3's checkers, HER and collection."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import SAC, HerReplayBuffer
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import gwm_gym  # noqa: F401  (registers the IDs)
from gwm_gym.capture import CaptureConfig, family_of
from gwm_gym.capture.fetch import FetchState, FetchTask
from gwm_gym.data import CollectConfig, ProtocolConfig, collect, load_episode

TASKS = ("FetchReach-v4", "FetchPush-v4")


@pytest.fixture(scope="module", params=TASKS)
def task(request: pytest.FixtureRequest) -> FetchTask:
    env = FetchTask(CaptureConfig(task=request.param))
    yield env
    env.close()


def test_views_are_fixed_and_the_goal_marker_hidden(task: FetchTask) -> None:
    """Both views see the scene at table depth and stay put while the arm moves; the goal marker (red) shows only
    with hide_goal=False, and only there do the frames differ."""
    task.reset(seed=0)
    before = task.capture()
    assert before.rgb.shape == (2, 64, 64, 3) and before.depth.shape == (2, 64, 64)
    assert np.all(np.median(before.depth.reshape(2, -1), axis=1) < 3)  # metres: the table fills both views
    for _ in range(5):
        task.step(np.array([1.0, -1.0, 0.5, 0.0]))
    after = task.capture()
    np.testing.assert_allclose(before.camera.world_to_cam, after.camera.world_to_cam, atol=1e-6)  # micrometres
    assert np.abs(before.rgb.astype(int) - after.rgb).max() > 100  # the arm moved in the images
    shown = FetchTask(CaptureConfig(task=task.config.task, hide_goal=False))
    try:
        shown.reset(seed=0)
        task.reset(seed=0)
        visible, hidden = shown.capture().rgb.astype(int), task.capture().rgb.astype(int)
    finally:
        shown.close()
    red = lambda rgb: (rgb[..., 0] > 150) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)  # noqa: E731
    assert red(visible).sum() > 0 and red(hidden).sum() == 0


def test_layouts_follow_the_seed(task: FetchTask) -> None:
    """The same seed gives the same goal, object and frames; other seeds give other goals."""
    _, info = task.reset(seed=3)
    layout, frame = task.layout, task.capture().rgb
    _, again = task.reset(seed=3)
    np.testing.assert_array_equal(task.layout, layout)
    np.testing.assert_array_equal(task.capture().rgb, frame)
    np.testing.assert_array_equal(again["state"], info["state"])
    goals = {tuple(np.round(task.reset(seed=s)[1]["state"][-3:], 6)) for s in range(5)}
    assert len(goals) == 5
    assert len(layout) == (3 if task.config.task == "FetchReach-v4" else 5)


def test_state_restore_is_exact(task: FetchTask) -> None:
    """A state stored as arrays and restored in a fresh env reproduces the frame and 20 more noisy steps exactly."""
    fam = family_of(task.config.task)
    expert, rng = fam.expert(task.config.task), np.random.default_rng(0)
    _, info = task.reset(seed=5)
    for _ in range(8):
        _, _, _, _, info = task.step(expert(info["state"]))
    stored, frame = task.get_state().to_arrays(), task.capture()
    actions = [np.clip(expert(info["state"]) + rng.normal(0, 0.3, 4), -1, 1) for _ in range(20)]
    original = [task.step(a)[4]["state"] for a in actions]
    other = FetchTask(CaptureConfig(task=task.config.task))
    try:
        other.reset(seed=99)
        other.set_state(fam.state_from_arrays(stored))
        np.testing.assert_array_equal(other.capture().rgb, frame.rgb)
        replay = [other.step(a)[4]["state"] for a in actions]
    finally:
        other.close()
    np.testing.assert_array_equal(np.array(replay), np.array(original))
    with pytest.raises(ValueError, match="lacks \\['goal'\\]"):
        FetchState.from_arrays({k: v for k, v in stored.items() if k != "goal"})


@pytest.mark.parametrize("name", TASKS)
@pytest.mark.shipped
def test_compute_reward_matches_the_real_env(name: str) -> None:
    """The env's compute_reward is gymnasium-robotics' own, on random batches and on every step's goals."""
    env = gym.make("GWMReal-Fetch-v0", task=name, obs_mode="state")
    reference = gym.make(name).unwrapped
    rng = np.random.default_rng(1)
    achieved, desired = rng.uniform(1.0, 1.6, (64, 3)), rng.uniform(1.0, 1.6, (64, 3))
    desired[:16] = achieved[:16] + rng.normal(0, 0.02, (16, 3))  # some within the 5 cm threshold
    batch = env.unwrapped.compute_reward(achieved, desired, {})
    np.testing.assert_array_equal(batch, reference.compute_reward(achieved, desired, {}))
    assert batch.shape == (64,) and 0 < -batch.sum() < 64
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        obs, reward, _, _, info = env.step(env.action_space.sample())
        assert reward == env.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        assert info["is_success"] == float(reward == 0)
    env.close()


@pytest.mark.parametrize(("name", "least"), [("FetchReach-v4", 10), ("FetchPush-v4", 8), ("FetchPickAndPlace-v4", 8)])
@pytest.mark.shipped
def test_scripted_experts_succeed(name: str, least: int) -> None:
    """The family's expert ends at the goal in most of 10 fresh layouts (Reach in all)."""
    env = gym.make("GWMReal-Fetch-v0", task=name, obs_mode="state")
    expert = family_of(name).expert(name)
    successes = 0
    for seed in range(100, 110):
        _, info = env.reset(seed=seed)
        truncated = False
        while not truncated:
            _, _, _, truncated, info = env.step(expert(info["state"]))
        successes += info["is_success"]
    assert successes >= least
    with pytest.raises(ValueError, match="no scripted Fetch expert for 'FetchSlide-v4'"):
        family_of(name).expert("FetchSlide-v4")
    env.close()


@pytest.mark.parametrize("obs_mode", ["state", "rgb", ("rgb", "state")])
@pytest.mark.shipped
def test_checkers_pass_on_the_real_fetch_env(obs_mode: str | tuple) -> None:
    """Gymnasium's and SB3's env checkers pass; the observation is a goal Dict whose state is Fetch's own."""
    env = gym.make("GWMReal-Fetch-v0", task="FetchPush-v4", obs_mode=obs_mode)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert {"achieved_goal", "desired_goal"} <= set(obs)
    np.testing.assert_array_equal(obs["achieved_goal"], info["state"][3:6])  # the object's position
    np.testing.assert_array_equal(obs["desired_goal"], info["state"][-3:])
    if obs_mode == "state":
        assert obs["observation"].shape == (25,)
    env.close()


def test_ids_name_their_family_and_need_a_model_only_to_branch() -> None:
    """The MetaWorld ID refuses a Fetch task; a Fetch twin without a model has no dream context to give."""
    with pytest.raises(ValueError, match="'FetchReach-v4' is a Fetch task, not a MetaWorld one"):
        gym.make("GWMReal-MetaWorld-v0", task="FetchReach-v4", obs_mode="state")
    env = gym.make("GWMReal-Fetch-v0", task="FetchSlide-v4", obs_mode="state")
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="no world model"):
        env.unwrapped.past_actions()
    with pytest.raises(ValueError, match="no shipped model for 'FetchSlide-v4'"):
        gym.make("GWMReal-Fetch-v0", task="FetchSlide-v4", obs_mode="latent")
    env.close()


@pytest.mark.shipped
def test_the_shipped_fetch_reach_model_runs_the_default_dream() -> None:
    """``gym.make("GWMDream-Fetch-v0")`` runs the shipped FetchReach-v4 model: from a real start its predicted
    gripper follows an action towards the goal, and the reward is the task's own of the predicted gripper."""
    assert "FetchReach-v4" in gwm_gym.available_models()
    env = gym.make("GWMDream-Fetch-v0", obs_mode="state")
    obs, _ = env.reset(seed=5)
    start = np.linalg.norm(obs["desired_goal"] - obs["achieved_goal"])
    for _ in range(10):  # the Reach expert's rule, on the dream's own predicted gripper
        toward = np.append(np.clip(10 * (obs["desired_goal"] - obs["achieved_goal"]), -1, 1), 0).astype(np.float32)
        obs, reward, _, _, info = env.step(toward)
    assert np.linalg.norm(obs["desired_goal"] - obs["achieved_goal"]) < 0.3 * start
    assert reward == env.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
    env.close()


@pytest.mark.shipped
def test_the_shipped_fetch_push_model_dreams_the_experts_pushes() -> None:
    """``GWMDream-Fetch-v0`` with ``task="FetchPush-v4"`` runs the shipped FetchPush model: the scripted push expert,
    acting on the dream's own predicted state from real starts, pushes the predicted block to the goal, and the
    reward is the task's own of the predicted goals."""
    from gwm_gym.agents.demos import expert_input

    assert "FetchPush-v4" in gwm_gym.available_models()
    env = gym.make("GWMDream-Fetch-v0", task="FetchPush-v4", obs_mode="state")
    expert, reached = family_of("FetchPush-v4").expert("FetchPush-v4"), 0
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        for _ in range(50):
            state = expert_input({k: v[None] for k, v in obs.items()}, "FetchPush-v4", "state")[0]
            obs, reward, _, truncated, info = env.step(expert(state))
        assert truncated and reward == env.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        reached += int(info["is_success"])
    assert reached >= 3
    env.close()


@pytest.mark.slow
def test_her_trains_in_the_real_fetch_env() -> None:
    """SB3's SAC with HerReplayBuffer runs on the goal env (compute_reward reached through the vec env)."""
    env = gym.make("GWMReal-Fetch-v0", task="FetchReach-v4", obs_mode="state")
    agent = SAC("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer, learning_starts=60, batch_size=32,
                policy_kwargs={"net_arch": [32, 32]}, seed=0)
    agent.learn(120)
    assert agent.num_timesteps == 120 and agent.replay_buffer.size() > 0
    env.close()


@pytest.mark.slow
def test_collect_a_fetch_dataset(tmp_path: Path) -> None:
    """gwm-gym's collection writes Fetch episodes under Fetch's protocol; a stored state restores its frame."""
    config = CollectConfig(tasks=("FetchPush-v4",), episodes=2, capture=ProtocolConfig(max_episode_steps=6))
    manifest = collect(tmp_path, config, progress=False)
    assert tuple(manifest.protocol["cameras"]) == ("external_camera_0", "side")
    assert (manifest.protocol["action_repeat"], manifest.protocol["max_episode_steps"]) == (1, 6)
    episode = load_episode(tmp_path / manifest.episodes[1].file)
    assert episode.rgb.shape == (7, 2, 64, 64, 3) and episode.obs.shape == (7, 28)
    env = FetchTask(config.capture.for_task("FetchPush-v4"))
    try:
        env.reset(seed=episode.seed)
        env.set_state(FetchState.from_arrays({k: v[4] for k, v in episode.state.items()}))
        np.testing.assert_array_equal(env.capture().rgb, episode.rgb[4])
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.shipped
def test_real_fetch_env_runs_in_async_vector_env_with_the_default_start_method() -> None:
    """Forked AsyncVectorEnv workers (Gymnasium's default) run the Fetch twin, RGB capture included, and give the
    goal Dict batched, with rewards that are the envs' own compute_reward."""
    envs = gym.make_vec("GWMReal-Fetch-v0", num_envs=2, vectorization_mode="async", task="FetchReach-v4",
                        obs_mode="rgb")
    try:
        obs, _ = envs.reset(seed=0)
        assert obs["observation"].shape == (2, 64, 64, 3) and obs["desired_goal"].shape == (2, 3)
        assert not np.array_equal(obs["desired_goal"][0], obs["desired_goal"][1])
        for _ in range(3):
            obs, reward, _, _, _ = envs.step(envs.action_space.sample())
        expected = family_of("FetchReach-v4").compute_reward(obs["achieved_goal"], obs["desired_goal"], {})
        np.testing.assert_array_equal(reward, expected)
    finally:
        envs.close()
