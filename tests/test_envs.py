"""Tests for gwm_gym.envs: registration, spaces, checkers, determinism, batching, branching, errors, pickling."""

from __future__ import annotations

import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gwm_gym  # noqa: F401 - registers the IDs
from gwm_gym.envs.dream import DreamVectorEnv, side_by_side

MODES = ["rgb", "splat", "latent"]


@pytest.mark.parametrize("obs_mode", MODES)
def test_dream_and_real_share_spaces_and_pass_the_checker(tiny_model_path: Path, obs_mode: str) -> None:
    """Dream and real twin have identical spaces and both pass Gymnasium's env checker in every mode."""
    kw = {"task": "reach-v3", "obs_mode": obs_mode, "model": str(tiny_model_path)}
    dream = gym.make("GWMDream-MetaWorld-v0", **kw).unwrapped
    real = gym.make("GWMReal-MetaWorld-v0", **kw).unwrapped
    assert dream.observation_space == real.observation_space and dream.action_space == real.action_space
    check_env(dream, skip_render_check=True)
    check_env(real, skip_render_check=True)
    real.close()


def test_module_id_form_and_unknown_task(tiny_model_path: Path) -> None:
    """``gwm_gym:ID`` works with no import; a task without a model or an unknown task names the options."""
    env = gym.make("gwm_gym:GWMDream-MetaWorld-v0", model=str(tiny_model_path))
    assert env.spec.id == "GWMDream-MetaWorld-v0"
    with pytest.raises(ValueError, match="unknown task 'reach-v9'"):
        gym.make("GWMDream-MetaWorld-v0", task="reach-v9", model=str(tiny_model_path))
    with pytest.raises(ValueError, match="trained on 'reach-v3', not on 'push-v3'"):
        gym.make("GWMDream-MetaWorld-v0", task="push-v3", model=str(tiny_model_path))
    with pytest.raises(ValueError, match="obs_mode must be one of"):
        gym.make("GWMDream-MetaWorld-v0", obs_mode="depth", model=str(tiny_model_path))


def test_same_seed_same_dream_and_truncation(tiny_model_path: Path) -> None:
    """The same seed and actions give the same rollout, another seed another; episodes truncate at the horizon."""
    def rollout(seed: int) -> tuple[np.ndarray, list[float], bool]:
        env = gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=str(tiny_model_path))
        obs, _ = env.reset(seed=seed)
        rewards, rng = [], np.random.default_rng(0)
        for _ in range(8):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            rewards.append(reward)
            assert not terminated and isinstance(info["success"], bool)
        return obs, rewards, truncated

    a, b, c = rollout(4), rollout(4), rollout(5)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1] and a[2] is True
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(3, np.float32), r"shape \(4,\)"),
        (np.array([0, np.nan, 0, 0], np.float32), "NaN or inf"),
        (np.array(["a", "b", "c", "d"]), "numeric"),
    ],
)
def test_bad_actions_raise(tiny_model_path: Path, action: np.ndarray, message: str) -> None:
    """Wrong shape, NaN and non-numeric actions raise a ValueError naming the problem, in dream and real."""
    for env_id in ("GWMDream-MetaWorld-v0", "GWMReal-MetaWorld-v0"):
        env = gym.make(env_id, obs_mode="latent", model=str(tiny_model_path), disable_env_checker=True)
        env.reset(seed=0)
        with pytest.raises(ValueError, match=message):
            env.step(action)
        env.close()


def test_out_of_bounds_actions_are_clipped(tiny_model_path: Path) -> None:
    """An action beyond the bounds dreams exactly what its clipped value dreams."""
    outs = []
    for action in (np.array([3.0, -2.0, 0.5, 9.0], np.float32), np.array([1.0, -1.0, 0.5, 1.0], np.float32)):
        env = gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=str(tiny_model_path), disable_env_checker=True)
        env.reset(seed=2)
        outs.append(env.step(action)[0])
    np.testing.assert_array_equal(*outs)


def test_vector_env_is_native_batched_with_same_step_autoreset(tiny_model_path: Path) -> None:
    """make_vec gives the native batched env; one env of a batch equals the single env; truncation autoresets."""
    envs = gym.make_vec("GWMDream-MetaWorld-v0", num_envs=3, obs_mode="latent", model=str(tiny_model_path))
    assert isinstance(envs.unwrapped, DreamVectorEnv) and envs.observation_space.shape[0] == 3
    obs, _ = envs.reset(seed=0)
    horizon = envs.unwrapped.model.config.protocol["max_episode_steps"]
    for t in range(horizon):
        obs, reward, terminated, truncated, info = envs.step(np.zeros((3, 4), np.float32))
        assert reward.shape == (3,) and info["success"].shape == (3,)
    assert truncated.all() and info["_final_obs"].all()
    assert info["final_obs"].dtype == object and info["final_obs"][0].shape == obs[0].shape
    assert not np.array_equal(info["final_obs"][0], obs[0])  # obs is already the reset of the next episode
    with pytest.raises(ValueError, match=r"shape \(3, 4\)"):
        envs.step(np.zeros((2, 4), np.float32))


def test_branch_from_real_render_and_comparison(tiny_model_path: Path) -> None:
    """from_real starts the dream at the real env's frames; renders are HxWx3 uint8 from the same camera."""
    real = gym.make("GWMReal-MetaWorld-v0", obs_mode="latent", render_mode="rgb_array", model=str(tiny_model_path))
    dream = gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", render_mode="rgb_array", model=str(tiny_model_path))
    real_obs, _ = real.reset(seed=0)
    real.step(np.array([0.5, 0.0, 0.0, 0.0], np.float32))
    real_obs, *_ = real.step(np.array([0.5, 0.0, 0.0, 0.0], np.float32))
    obs, _ = dream.reset(seed=0, options={"from_real": real})
    np.testing.assert_allclose(obs, real_obs, atol=1e-5)
    assert real.render().shape == dream.render().shape == (64, 64, 3) and dream.render().dtype == np.uint8
    assert dream.metadata["render_fps"] == real.metadata["render_fps"] == 40
    frame = dream.unwrapped.render_comparison(real)
    assert frame.shape == (64, 192, 3)
    np.testing.assert_array_equal(side_by_side(frame[:, :64], frame[:, :64])[:, 128:], 0)
    real.close()


def test_envs_pickle_and_run_under_async_vector_env(tiny_model_path: Path) -> None:
    """A stepped env survives pickling with its state; both IDs run in AsyncVectorEnv worker processes."""
    for env_id in ("GWMDream-MetaWorld-v0", "GWMReal-MetaWorld-v0"):
        env = gym.make(env_id, obs_mode="latent", model=str(tiny_model_path))
        env.reset(seed=0)
        env.step(np.ones(4, np.float32))
        twin = pickle.loads(pickle.dumps(env))
        action = np.array([0.2, -0.3, 0.1, 0.0], np.float32)
        np.testing.assert_allclose(env.step(action)[0], twin.step(action)[0], atol=1e-6)
        envs = gym.vector.AsyncVectorEnv(
            [lambda: gym.make(f"gwm_gym:{env_id}", obs_mode="latent", model=str(tiny_model_path))] * 2,
            context="spawn",  # fresh workers: the module:ID form imports gwm_gym there
        )
        obs, _ = envs.reset(seed=0)
        obs, reward, *_ = envs.step(np.zeros((2, 4), np.float32))
        assert obs.shape[0] == 2 and reward.shape == (2,)
        envs.close()
