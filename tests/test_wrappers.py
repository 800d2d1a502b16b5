"""Tests for gwm_gym.wrappers: splat and latent observations, the learned reward, and real/dream switching."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import gwm_gym  # noqa: F401 - registers the IDs
from gwm_gym.capture import CaptureConfig, MetaWorldTask
from gwm_gym.data import open_dataset
from gwm_gym.wrappers import LatentObservation, RealDreamSwitch, RewardHead, SplatObservation


@pytest.mark.slow
def test_observation_wrappers_match_the_real_twin(tiny_model_path: Path) -> None:
    """Wrapping a plain MetaWorld task gives exactly the real twin's splat and latent observations."""
    for wrapper, mode in ((SplatObservation, "splat"), (LatentObservation, "latent")):
        twin = gym.make("GWMReal-MetaWorld-v0", task="reach-v3", obs_mode=mode, model=str(tiny_model_path))
        protocol = twin.unwrapped.model.config.protocol
        task = MetaWorldTask(CaptureConfig(task="reach-v3", **protocol))
        wrapped = wrapper(task, model=str(tiny_model_path))
        assert wrapped.observation_space == twin.observation_space
        twin_obs, _ = twin.reset(seed=3)
        # the twin seeds its task with the first draw of its own generator: replay that draw on the plain task
        twin_seed = int(np.random.Generator(np.random.PCG64(3)).integers(2**31))
        obs, _ = wrapped.reset(seed=twin_seed)
        np.testing.assert_allclose(obs, twin_obs, atol=1e-5)
        action = np.array([0.5, -0.2, 0.1, 0.0], np.float32)
        np.testing.assert_allclose(wrapped.step(action)[0], twin.step(action)[0], atol=1e-5)
        twin.close()
        wrapped.close()


@pytest.mark.slow
def test_reward_head_is_the_heads_prediction_and_keeps_the_env_values(tiny_model_path: Path) -> None:
    """Step by step the wrapper returns the head's reward and success on the twin's latents, clipped actions and its
    own previous reward, with the LSTM state carried (one call over the whole episode gives the same), and the
    state observations it was trained on (the tiny model has a state transition: the env's own 39-dim states),
    and keeps the env's own reward and success in info."""
    path = str(tiny_model_path)
    env = RewardHead(gym.make("GWMReal-MetaWorld-v0", task="reach-v3", obs_mode="latent", model=path), model=path)
    actions = np.random.default_rng(0).uniform(-1.5, 1.5, (6, 4)).astype(np.float32)  # partly beyond [-1, 1]
    obs, reset_info = env.reset(seed=0)
    latents, rewards, successes, env_values, states = [obs], [], [], [], [reset_info["state"]]
    for action in actions:
        obs, reward, _, _, info = env.step(action)
        states.append(info["state"])
        assert isinstance(reward, float) and isinstance(info["success"], bool)
        latents.append(obs)
        rewards.append(reward)
        successes.append(info["success"])
        env_values.append((info["env_reward"], info["env_success"]))
    clipped = torch.from_numpy(np.clip(actions, -1, 1))[None]
    assert env.model.config.reward.state_dim == 39 and env.model.transition is not None
    with torch.no_grad():
        frames, anchors = torch.from_numpy(np.stack(latents))[None], env.unwrapped.anchors
        head = env.model.reward(frames, clipped, torch.tensor([[0.0, *rewards[:-1]]]), anchors,
                                observation=torch.from_numpy(np.stack(states)).float()[None])
    np.testing.assert_allclose(rewards, head.reward[0].numpy(), rtol=1e-4, atol=1e-5)
    assert successes == (head.success_logit[0] > 0).tolist()
    plain = gym.make("GWMReal-MetaWorld-v0", task="reach-v3", obs_mode="latent", model=path)
    plain.reset(seed=0)
    assert env_values == [(step[1], step[4]["success"]) for step in map(plain.step, actions)]
    env.close()
    plain.close()


@pytest.mark.slow
def test_switch_runs_both_worlds_and_records_real_episodes(tiny_model_path: Path, tmp_path: Path) -> None:
    """Forced and ratio-chosen worlds; dream episodes start from the real scene; real ones are recorded as
    agent episodes that ``gwm-gym train`` then collects beside and trains on."""
    import json

    from conftest import tiny_config

    from gwm_gym.data.episode import AGENT_INDEX_START
    from gwm_gym.train import train

    real = gym.make("GWMReal-MetaWorld-v0", task="reach-v3", obs_mode="latent", model=str(tiny_model_path))
    dream = gym.make("GWMDream-MetaWorld-v0", task="reach-v3", obs_mode="latent", model=str(tiny_model_path))
    env = RealDreamSwitch(real, dream, dream_ratio=0.5, record_to=tmp_path / "data")
    horizon = real.unwrapped.model.config.protocol["max_episode_steps"]
    for world in ("real", "dream"):
        env.use(world)
        obs, info = env.reset(seed=1)
        assert info["world"] == world and env.observation_space.contains(obs)
        if world == "dream":
            np.testing.assert_allclose(obs, real.unwrapped.context_latents()[0, -1].numpy(), atol=1e-5)
        for _ in range(horizon):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert info["world"] == world
        assert truncated
    (record,) = open_dataset(tmp_path / "data").records
    assert (record.kind, record.index, record.steps) == ("agent", AGENT_INDEX_START, horizon)
    env.use(None)
    worlds = {env.reset(seed=s)[1]["world"] for s in range(12)}
    assert worlds == {"real", "dream"}
    with pytest.raises(ValueError, match="dream_ratio"):
        RealDreamSwitch(real, dream, dream_ratio=1.5)
    with pytest.raises(ValueError, match="identical observation"):
        RealDreamSwitch(gym.make("GWMReal-MetaWorld-v0", task="reach-v3", obs_mode="rgb", model=str(tiny_model_path)),
                        dream)
    env.close()
    train(tiny_config(tmp_path))  # collects 3 episodes into the recorder's dataset, then trains on all 4
    training = json.loads((tmp_path / "model" / "config.json").read_text())["training"]
    assert sorted(training["train_episodes"] + training["val_episodes"]) == [0, 1, 2, AGENT_INDEX_START]
