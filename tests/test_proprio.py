"""Tests for the ``proprio`` observation: the robot's hand and gripper alone, in the real twin, the dream and SB3."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC

from agents.extractors import ModesExtractor, policy_for, policy_kwargs_for
from gwm_gym.capture import family_of

DREAM, REAL = "GWMDream-MetaWorld-v0", "GWMReal-MetaWorld-v0"


@pytest.mark.parametrize("task, dims", [("reach-v3", [0, 1, 2, 3]), ("FetchReach-v4", None)])
def test_the_layouts_proprio_is_the_hand_then_the_gripper(task: str, dims: list[int] | None) -> None:
    layout = family_of(task).state_layout(task)
    hand, gripper = range(layout.hand.start, layout.hand.stop), range(layout.gripper.start, layout.gripper.stop)
    assert layout.proprio == [*hand, *gripper] == (dims or layout.proprio)
    assert not set(layout.proprio) & set(range(layout.goal.start, layout.goal.stop))
    if layout.object is not None:
        assert not set(layout.proprio) & set(range(layout.object.start, layout.object.stop))


def test_the_real_twin_observes_the_hand_and_gripper_of_its_state_without_capturing() -> None:
    env = gym.make(REAL, task="reach-v3", obs_mode="proprio", capture=False)
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
    obs, info = env.reset(seed=3)
    np.testing.assert_array_equal(obs, info["state"][:4])
    for _ in range(3):
        obs, _, _, _, info = env.step(np.array([1.0, 0.0, 0.0, -1.0], np.float32))
    np.testing.assert_array_equal(obs, info["state"][:4])
    assert env.observation_space.contains(obs)
    env.close()


def test_dreams_observe_the_proprio_of_their_own_state_beside_the_latents(tiny_model_path: Path) -> None:
    """A ``Dict`` of latents and proprio, single and batched: the proprio is the dream's predicted state's hand and
    gripper (it moves with the actions), and the latents are those of the latent mode alone."""
    env = gym.make(DREAM, obs_mode=("latent", "proprio"), model=str(tiny_model_path), start="bank")
    alone = gym.make(DREAM, obs_mode="latent", model=str(tiny_model_path), start="bank")
    assert env.observation_space["proprio"] == gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
    (obs, info), (latent, _) = env.reset(seed=2), alone.reset(seed=2)
    first = obs["proprio"].copy()
    for _ in range(3):
        action = np.array([1.0, -1.0, 1.0, 1.0], np.float32)
        (obs, _, _, _, info), (latent, *_) = env.step(action), alone.step(action)
        np.testing.assert_array_equal(obs["proprio"], info["state"][:4])
        np.testing.assert_array_equal(obs["latent"], latent)
    assert env.observation_space.contains(obs) and np.abs(obs["proprio"] - first).max() > 1e-3
    vector = gym.make_vec(DREAM, num_envs=2, obs_mode="proprio", model=str(tiny_model_path), start="bank")
    obs, info = vector.reset(seed=0)
    assert obs.shape == (2, 4) and not vector.unwrapped._batch.draw_frames  # the state alone: no frames drawn
    np.testing.assert_array_equal(obs, info["state"][:, :4])
    for closing in (env, alone, vector):
        closing.close()


def test_a_model_without_a_state_head_refuses_proprio(stateless_model_path: Path) -> None:
    with pytest.raises(ValueError, match="obs_mode 'proprio' needs a state head"):
        gym.make(DREAM, obs_mode=("latent", "proprio"), model=str(stateless_model_path))


def test_sb3_takes_latents_and_proprio_through_the_modes_extractor(tiny_model_path: Path) -> None:
    assert policy_for(("latent", "proprio")) == "MultiInputPolicy" and policy_kwargs_for("proprio") == {}
    env = gym.make(DREAM, obs_mode=("latent", "proprio"), model=str(tiny_model_path), start="bank")
    agent = SAC(policy_for(("latent", "proprio")), env, learning_starts=4, batch_size=4, buffer_size=64,
                policy_kwargs=policy_kwargs_for(("latent", "proprio"), features_dim=8), seed=0)
    extractor = agent.policy.actor.features_extractor
    assert isinstance(extractor, ModesExtractor) and extractor.features_dim == 8 + 4
    agent.learn(8)
    obs, _ = env.reset(seed=1)
    with torch.no_grad():
        features = extractor({k: torch.as_tensor(v[None]).float() for k, v in obs.items()})
    np.testing.assert_allclose(features[0, -4:].numpy(), obs["proprio"], rtol=1e-6)  # the proprio flattened as is
    env.close()


@pytest.mark.slow
def test_proprio_dreams_in_bfloat16_run_in_async_vector_env_workers(tiny_model_path: Path) -> None:
    """Gymnasium's default start method pickles the env maker: latents and proprio from real starts, one bfloat16
    DiT call per frame, in two worker processes."""
    def make() -> gym.Env:
        return gym.make(DREAM, model=str(tiny_model_path), obs_mode=("latent", "proprio"), sampling_steps=1,
                        sampling_precision="bfloat16")

    workers = gym.vector.AsyncVectorEnv([make] * 2)
    try:
        obs, info = workers.reset(seed=4)
        for _ in range(2):
            obs, _, _, _, info = workers.step(np.zeros((2, 4), np.float32))
        assert obs["latent"].dtype == np.float32 and np.isfinite(obs["latent"]).all()
        np.testing.assert_array_equal(obs["proprio"], info["state"][:, :4])
    finally:
        workers.close()


def test_the_goal_observation_is_the_layouts_goal_in_the_twin_and_the_dream_branched_from_it(
        tiny_model_path: Path) -> None:
    """reach-v3's frames hide its goal (the capture protocol's ``hide_goal``): ``goal`` gives a policy the goal of
    the layout, the real one in the twin and the same carried through a dream branched from it."""
    real = gym.make(REAL, task="reach-v3", obs_mode=("proprio", "goal"), capture=False)
    assert real.observation_space["goal"] == gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    obs, info = real.reset(seed=5)
    np.testing.assert_array_equal(obs["goal"], info["state"][36:39])
    goal = obs["goal"].copy()
    obs, _, _, _, info = real.step(np.array([1.0, 0.0, 0.0, 0.0], np.float32))
    np.testing.assert_array_equal(obs["goal"], goal)
    real.close()

    twin = gym.make(REAL, task="reach-v3", obs_mode="state", model=str(tiny_model_path))
    _, info = twin.reset(seed=5)
    dream = gym.make(DREAM, model=str(tiny_model_path), obs_mode=("latent", "goal"))
    obs, _ = dream.reset(options={"from_real": twin.unwrapped})
    np.testing.assert_array_equal(obs["goal"], info["state"][36:39])
    for _ in range(2):
        obs, _, _, _, dreamed = dream.step(np.array([0.0, 1.0, 0.0, 0.0], np.float32))
    np.testing.assert_array_equal(obs["goal"], info["state"][36:39])
    np.testing.assert_array_equal(obs["goal"], dreamed["state"][36:39])
    assert policy_kwargs_for(("latent", "goal"))["features_extractor_class"] is ModesExtractor
    for env in (twin, dream):
        env.close()


def test_a_goal_env_refuses_the_goal_observation_it_holds_as_desired_goal(tiny_fetch_model_path: Path) -> None:
    for env_id in ("GWMReal-Fetch-v0", "GWMDream-Fetch-v0"):
        with pytest.raises(ValueError, match="a goal env's observation holds the goal already, as desired_goal"):
            gym.make(env_id, task="FetchReach-v4", obs_mode=("proprio", "goal"), model=str(tiny_fetch_model_path))
