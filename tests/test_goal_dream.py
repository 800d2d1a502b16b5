"""Tests for gwm_gym.envs.goal_dream: GWMDream-Fetch-v0 against GWMReal-Fetch-v0, its rewards and HER in the dream."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import SAC, HerReplayBuffer
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import gwm_gym  # noqa: F401  (registers the IDs)
from gwm_gym.agents.vec_env import DreamVecEnv
from gwm_gym.capture import family_of


@pytest.mark.parametrize("obs_mode", ["state", "rgb", ("latent", "state")])
def test_dream_and_real_share_goal_spaces_and_pass_the_checkers(tiny_fetch_model_path: Path, obs_mode) -> None:
    """The Fetch dream and its real twin have the same goal Dict space and both pass Gymnasium's and SB3's
    checkers (SB3 sees goal envs: compute_reward is defined)."""
    model = str(tiny_fetch_model_path)
    dream = gym.make("GWMDream-Fetch-v0", obs_mode=obs_mode, model=model)
    real = gym.make("GWMReal-Fetch-v0", obs_mode=obs_mode, model=model)
    assert dream.observation_space == real.observation_space and dream.action_space == real.action_space
    assert {"achieved_goal", "desired_goal"} <= set(dream.observation_space.spaces)
    for env in (dream, real):
        check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env.unwrapped)
        env.close()


def test_dream_rewards_are_the_tasks_own_of_its_predicted_goals(tiny_fetch_model_path: Path) -> None:
    """Branched from a real twin the dream keeps the twin's goal; every step's reward is compute_reward of the
    observed goals, is_success its test, and achieved_goal the dream state's hand; compute_reward is the real
    env's on random batches."""
    model = str(tiny_fetch_model_path)
    real = gym.make("GWMReal-Fetch-v0", obs_mode="state", model=model)
    dream = gym.make("GWMDream-Fetch-v0", obs_mode="state", model=model)
    real_obs, _ = real.reset(seed=4)
    obs, info = dream.reset(seed=0, options={"from_real": real})
    np.testing.assert_array_equal(obs["desired_goal"], real_obs["desired_goal"])
    np.testing.assert_array_equal(obs["achieved_goal"], real_obs["achieved_goal"])
    rng = np.random.default_rng(0)
    for _ in range(6):
        obs, reward, _, _, info = dream.step(rng.uniform(-1, 1, 4).astype(np.float32))
        assert reward == dream.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        assert info["is_success"] == float(reward == 0) == float(info["success"])
        np.testing.assert_array_equal(obs["achieved_goal"], info["state"][:3])
        np.testing.assert_array_equal(obs["desired_goal"], real_obs["desired_goal"])
    achieved, desired = rng.uniform(1.0, 1.6, (50, 3)), rng.uniform(1.0, 1.6, (50, 3))
    desired[:10] = achieved[:10] + 0.01
    np.testing.assert_array_equal(dream.unwrapped.compute_reward(achieved, desired, {}),
                                  real.unwrapped.compute_reward(achieved, desired, {}))
    np.testing.assert_array_equal(family_of("FetchPush-v4").compute_reward(achieved, desired, {}),
                                  gym.make("FetchPush-v4").unwrapped.compute_reward(achieved, desired, {}))
    dream.close()
    real.close()


def test_vector_dream_matches_goal_semantics_through_autoreset(tiny_fetch_model_path: Path) -> None:
    """The batched Fetch dream gives goal Dicts of B envs, rewards of the states each step reached, and final
    observations in goal form on truncation (the episode of 8 steps ends at step 8)."""
    envs = gym.make_vec("GWMDream-Fetch-v0", num_envs=3, obs_mode="state", model=str(tiny_fetch_model_path))
    obs, info = envs.reset(seed=0)
    assert obs["observation"].shape == (3, 10) and obs["desired_goal"].shape == (3, 3)
    for t in range(8):
        obs, reward, _, truncated, info = envs.step(envs.action_space.sample())
        if t < 7:
            np.testing.assert_array_equal(reward, envs.unwrapped.compute_reward(obs["achieved_goal"],
                                                                                obs["desired_goal"], {}))
    assert truncated.all() and info["_final_obs"].all()
    final = info["final_obs"][1]
    assert set(final) == {"observation", "achieved_goal", "desired_goal"}
    np.testing.assert_array_equal(reward[1], envs.unwrapped.compute_reward(final["achieved_goal"],
                                                                           final["desired_goal"], {}))
    np.testing.assert_array_equal(info["final_info"]["is_success"], (reward == 0).astype(np.float64))
    assert info["final_info"]["_is_success"].all() and not info["_success"].any()
    np.testing.assert_array_equal(info["is_success"], np.zeros(3))  # the top level: the resets' infos
    assert obs["observation"].shape == (3, 10)  # the restarted envs' first observations
    envs.close()


@pytest.mark.parametrize("vector", [False, True])
@pytest.mark.slow
def test_her_trains_in_the_dream(tiny_fetch_model_path: Path, vector: bool) -> None:
    """SB3's SAC with HerReplayBuffer trains on the single dream and on the batched one (its compute_reward
    reached through DreamVecEnv.env_method)."""
    model = str(tiny_fetch_model_path)
    if vector:
        env = DreamVecEnv(gym.make_vec("GWMDream-Fetch-v0", num_envs=2, obs_mode="state", model=model))
    else:
        env = gym.make("GWMDream-Fetch-v0", obs_mode="state", model=model)
    agent = SAC("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer, learning_starts=40, batch_size=16,
                policy_kwargs={"net_arch": [32, 32]}, seed=0)
    agent.learn(80)
    assert agent.num_timesteps >= 80 and agent.replay_buffer.size() > 0
    env.close()


def test_ids_refuse_the_other_familys_tasks(tiny_fetch_model_path: Path) -> None:
    """The MetaWorld dream refuses a Fetch model and the Fetch dream a MetaWorld task, naming the right ID."""
    with pytest.raises(ValueError, match="goal-conditioned Fetch task: use GoalDreamEnv \\(GWMDream-Fetch-v0\\)"):
        gym.make("GWMDream-MetaWorld-v0", task="FetchReach-v4", model=str(tiny_fetch_model_path))
    with pytest.raises(ValueError, match="not goal-conditioned MetaWorld task: use DreamEnv"):
        gym.make("GWMDream-Fetch-v0", task="reach-v3")


@pytest.mark.slow
def test_agent_trains_sac_her_in_the_fetch_dream_and_scores_it_in_the_real_twin(tiny_fetch_model_path: Path,
                                                                                 tmp_path: Path) -> None:
    """``gwm-gym agent --her`` trains SAC+HER in the batched Fetch dream and scores it and a random policy on
    real layouts, success counted at an episode's last step; a rerun with another eval_seed resumes the agent and
    its HER buffer and scores it on other layouts; ``her`` is refused where it does not apply."""
    from gwm_gym.agents.sac_config import SACConfig
    from gwm_gym.agents.train import AgentConfig, train_in_dream

    config = AgentConfig(task="FetchReach-v4", model=str(tiny_fetch_model_path), obs_mode="state", her=True,
                         num_envs=2, total_timesteps=64, learning_starts=32, sac=SACConfig(batch_size=16),
                         eval_episodes=2, out=tmp_path / "agent", progress=False)
    report = train_in_dream(config)
    assert report["train"]["timesteps"] == 64 and report["eval_seeds"] == [0, 1]
    for policy in ("agent", "random"):
        assert len(report[policy]["successes"]) == 2 and all(r <= 0 for r in report[policy]["returns"])
    again = train_in_dream(replace(config, eval_seed=50))  # the trained agent (and HER buffer) scored anew
    assert again["train"]["resumed_from"] == 64 and again["eval_seeds"] == [50, 51]
    with pytest.raises(ValueError, match="her needs algo 'sac' and a goal-conditioned task"):
        AgentConfig(task="reach-v3", her=True)


@pytest.mark.slow
def test_a_real_reference_needs_no_world_model(tmp_path: Path) -> None:
    """``--world real`` with state observations trains and scores SAC+HER on the real twin of a task that has no
    world model at all, as the reference for a dream-trained agent."""
    from gwm_gym.agents.sac_config import SACConfig
    from gwm_gym.agents.train import AgentConfig, train_in_dream

    assert "FetchSlide-v4" not in gwm_gym.available_models()
    config = AgentConfig(task="FetchSlide-v4", obs_mode="state", her=True, world="real", num_envs=2,
                         total_timesteps=128, learning_starts=110, sac=SACConfig(batch_size=16), eval_episodes=1,
                         out=tmp_path / "real", progress=False)
    report = train_in_dream(config)
    assert report["world"] == "real" and report["train"]["timesteps"] == 128
    assert len(report["agent"]["successes"]) == 1


def test_evaluate_scores_a_fetch_model_with_its_layout(tiny_fetch_model_path: Path, tmp_path: Path) -> None:
    """gwm-gym evaluate runs on a Fetch model: its "gwm" hand error is the transition's open loop against the real
    gripper (FetchReach's achieved goal), and the task without an object scores no object error."""
    import torch

    from gwm_gym.data import open_dataset
    from gwm_gym.evaluate import EvaluateConfig, evaluate

    H = 3
    result = evaluate(EvaluateConfig(model=tiny_fetch_model_path, data=tiny_fetch_model_path.parent / "data",
                                     out=tmp_path / "eval", horizon=H, starts=(0,), report_horizons=(1, H),
                                     state_horizons=(1, H), progress=False, threads=1))
    gwm = result["state_errors"]["gwm"]
    model = gwm_gym.load(tiny_fetch_model_path)
    dataset = open_dataset(tiny_fetch_model_path.parent / "data")
    val = model.meta["training"]["val_episodes"]
    episodes = [dataset[i] for i, r in enumerate(dataset.records) if r.index in val]
    A, D = model.config.dit.action_history, model.config.dit.action_dim
    errors = []
    for episode in episodes:
        obs = torch.from_numpy(episode.obs).float()
        taken = torch.cat([torch.zeros(A - 1, D), torch.from_numpy(episode.action).float()])
        histories = torch.stack([taken[k : k + A] for k in range(H)])[None]
        with torch.no_grad():
            predicted = model.transition.rollout(obs[:1], histories)[0]
        errors.append(((predicted[-1, :3] - obs[H, :3]).norm() * 100).item())
    assert gwm["hand_cm"][-1] == pytest.approx(np.mean(errors), rel=1e-4)
    assert gwm["object_cm"] == [0.0, 0.0]
    card = (tmp_path / "eval" / "MODEL_CARD.md").read_text()
    assert "Gaussian World Model for Fetch `FetchReach-v4`" in card
    assert "held-out episodes of 8 agent steps" in card  # the protocol's, resolved, not the run's None
    assert "robot-state values: hand and gripper of the last and the next frame" in card  # Reach has no object


@pytest.mark.parametrize("world", ["dream", "real"])
@pytest.mark.slow
def test_expert_demonstrations_fill_the_her_buffer_before_learning(tiny_fetch_model_path: Path, world: str) -> None:
    """``add_demonstrations`` plays whole expert episodes into the agent's HER buffer through SB3's own storage:
    every stored action is the expert's on the stored observation (no noise), episodes end where the env's do, the
    real expert reaches its goals, and learning then goes on from the env's next observation."""
    from gwm_gym.agents.demos import add_demonstrations, expert_input
    from gwm_gym.agents.train import AgentConfig, _training_envs

    config = AgentConfig(task="FetchReach-v4", model=str(tiny_fetch_model_path), obs_mode="state", her=True,
                         num_envs=2, world=world)
    model = gwm_gym.load(tiny_fetch_model_path)
    env = DreamVecEnv(_training_envs(config, model))
    agent = SAC("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer, learning_starts=0, batch_size=8,
                policy_kwargs={"net_arch": [16]}, seed=0)
    added = add_demonstrations(agent, config.task, "state", episodes=3, noise_std=0.0, seed=0)
    steps = int(model.config.protocol["max_episode_steps"])
    buffer = agent.replay_buffer
    assert added == 4 * steps and buffer.pos == 2 * steps and agent.num_timesteps == 0  # 3 rounded up to 2 x 2
    obs = {k: v[: buffer.pos].reshape(-1, *v.shape[2:]) for k, v in buffer.observations.items()}
    expert = family_of(config.task).expert(config.task)
    wanted = np.stack([expert(s) for s in expert_input(obs, config.task, "state")])
    np.testing.assert_allclose(buffer.actions[: buffer.pos].reshape(-1, 4), wanted, atol=1e-6)
    assert (buffer.ep_length[: buffer.pos] == steps).all()
    if world == "real":  # the scripted expert reaches every goal by its episode's last step
        assert (buffer.rewards[steps - 1 :: steps, :] == 0).all()
    agent.learn(2 * steps, reset_num_timesteps=False)
    assert agent.num_timesteps == 2 * steps and buffer.pos == 3 * steps
    env.close()
