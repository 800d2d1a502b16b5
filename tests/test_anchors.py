"""Tests for the ``anchors`` observation: where the latent tokens sit, in the real twin, the dream and SB3."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import gwm_gym
from agents.extractors import ANCHOR_FEATURES, AnchorExtractor, ModesExtractor, policy_for, policy_kwargs_for

DREAM, REAL = "GWMDream-MetaWorld-v0", "GWMReal-MetaWorld-v0"
MODES = ("latent", "anchors", "proprio")


def test_the_twin_and_a_dream_branched_from_it_observe_the_episodes_anchors(tiny_model_path: Path) -> None:
    """The twin's anchors are its episode's (fixed without hand tokens), and a dream branched from it starts with
    the same ones and keeps them while its latents move."""
    model = gwm_gym.load(tiny_model_path)
    real = gym.make(REAL, task="reach-v3", model=model, obs_mode=MODES)
    M = model.config.vae.num_tokens
    assert real.observation_space["anchors"] == gym.spaces.Box(-np.inf, np.inf, (M, 3), np.float32)
    obs, _ = real.reset(seed=4)
    twin = real.unwrapped
    np.testing.assert_array_equal(obs["anchors"], twin.anchors[0].numpy())
    for _ in range(2):
        obs, *_ = real.step(np.array([1.0, 0.0, 0.0, 0.0], np.float32))
    np.testing.assert_array_equal(obs["anchors"], twin.anchors[0].numpy())
    assert real.observation_space.contains(obs)

    dream = gym.make(DREAM, model=model, obs_mode=MODES)
    first, _ = dream.reset(options={"from_real": twin})
    np.testing.assert_array_equal(first["anchors"], obs["anchors"])
    np.testing.assert_array_equal(first["latent"], obs["latent"])
    for _ in range(2):
        later, *_ = dream.step(np.array([-1.0, 1.0, 0.0, 0.0], np.float32))
    np.testing.assert_array_equal(later["anchors"], obs["anchors"])
    assert not np.array_equal(later["latent"], first["latent"])
    for env in (real, dream):
        env.close()


def test_the_anchors_need_a_model_and_are_refused_without_capture() -> None:
    with pytest.raises(ValueError, match=r"capture=False needs obs_modes of \('state', 'proprio', 'goal'\)"):
        gym.make(REAL, task="reach-v3", obs_mode=("anchors", "proprio"), capture=False)
    with pytest.raises(ValueError, match="obs_mode must be one of .*'anchors'"):
        gym.make(REAL, task="reach-v3", obs_mode="anchor")


def test_the_paired_extractor_reads_each_tokens_channels_beside_its_anchor() -> None:
    """``latent`` and ``anchors`` together are one set of tokens: the features change when only the anchors move,
    do not change when the tokens and their anchors are permuted together, and do when the anchors alone are."""
    space = gym.spaces.Dict({
        "latent": gym.spaces.Box(-np.inf, np.inf, (6, 4), np.float32),
        "anchors": gym.spaces.Box(-np.inf, np.inf, (6, 3), np.float32),
        "proprio": gym.spaces.Box(-np.inf, np.inf, (4,), np.float64),
    })
    torch.manual_seed(0)
    extractor = ModesExtractor(space, features_dim=16)
    assert extractor.paired and extractor.features_dim == 16 + 4 and set(extractor.extractors) == {"latent", "proprio"}
    assert extractor.extractors["latent"].token_mlp[0].in_features == 4 + ANCHOR_FEATURES
    obs = {"latent": torch.randn(2, 6, 4), "anchors": torch.rand(2, 6, 3), "proprio": torch.randn(2, 4)}
    features = extractor(obs)
    order = torch.randperm(6)
    together = {**obs, "latent": obs["latent"][:, order], "anchors": obs["anchors"][:, order]}
    torch.testing.assert_close(extractor(together), features)
    assert not torch.allclose(extractor({**obs, "anchors": obs["anchors"][:, order]}), features)
    assert not torch.allclose(extractor({**obs, "anchors": obs["anchors"] + 0.05}), features)

    with pytest.raises(ValueError, match="one xyz anchor per token: got 6 tokens and anchors of shape \\(5, 3\\)"):
        ModesExtractor(gym.spaces.Dict({**space.spaces, "anchors": gym.spaces.Box(-1, 1, (5, 3), np.float32)}))


def test_anchors_alone_are_a_set_of_points_for_sb3() -> None:
    space = gym.spaces.Box(-np.inf, np.inf, (6, 3), np.float32)
    extractor = AnchorExtractor(space, features_dim=8)
    assert extractor.features_dim == 8 and extractor.token_mlp[0].in_features == ANCHOR_FEATURES
    points = torch.rand(3, 6, 3)
    torch.testing.assert_close(extractor(points[:, torch.randperm(6)]), extractor(points))
    assert policy_for("anchors") == "MlpPolicy" and policy_for(MODES) == "MultiInputPolicy"
    assert policy_kwargs_for("anchors")["features_extractor_class"] is AnchorExtractor
    with pytest.raises(ValueError, match="AnchorExtractor needs anchors of 3 coordinates, got 4"):
        AnchorExtractor(gym.spaces.Box(-1, 1, (6, 4), np.float32))


def test_dreams_observe_anchors_and_goal_in_async_vector_env_workers(tiny_model_path: Path) -> None:
    """The reach-v3 agents' observation (tokens, their places, the hand and the goal), in two worker processes of
    Gymnasium's default start method."""
    def make() -> gym.Env:
        return gym.make(DREAM, model=str(tiny_model_path), obs_mode=(*MODES, "goal"), sampling_steps=1)

    M = gwm_gym.load(tiny_model_path).config.vae.num_tokens
    workers = gym.vector.AsyncVectorEnv([make] * 2)
    try:
        obs, _ = workers.reset(seed=4)
        first = obs["anchors"].copy()
        obs, _, _, _, info = workers.step(np.zeros((2, 4), np.float32))
        assert obs["anchors"].shape == (2, M, 3) and obs["anchors"].dtype == np.float32
        np.testing.assert_array_equal(obs["anchors"], first)  # no hand tokens: the episode's anchors throughout
        assert not np.array_equal(first[0], first[1])  # each worker's own layout
        np.testing.assert_array_equal(obs["goal"], info["state"][:, 36:39])
    finally:
        workers.close()
