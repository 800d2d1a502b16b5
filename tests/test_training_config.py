"""Tests for gwm_gym.training.config: the settings a run refuses, and the one rule for what its reward head reads."""

from __future__ import annotations

from dataclasses import replace

import pytest

from gwm_gym.data import ProtocolConfig
from gwm_gym.data.scenes import SceneConfig
from gwm_gym.reconstruct import ReconstructConfig
from gwm_gym.train import StageConfig, TrainConfig, world_model_config


@pytest.mark.parametrize("value", [None, 2048])
def test_the_reconstructors_gaussian_count_may_be_left_unset_or_equal_to_the_scenes(value: int | None) -> None:
    """``scenes.reconstruct.num_gaussians`` unset (as every shipped config stores it) or equal to
    ``scenes.num_gaussians`` is accepted; the scenes reduce each frame to ``scenes.num_gaussians`` either way."""
    config = TrainConfig(scenes=SceneConfig(reconstruct=ReconstructConfig(num_gaussians=value)))
    assert config.scenes.reconstruct.num_gaussians == value


def test_a_reconstructor_gaussian_count_that_would_be_overwritten_is_refused() -> None:
    """A ``--scenes.reconstruct.num-gaussians`` other than ``--scenes.num-gaussians``, which the scenes would
    silently replace, is refused naming both and the flag to set."""
    scenes = SceneConfig(num_gaussians=2048, reconstruct=ReconstructConfig(num_gaussians=1024))
    with pytest.raises(ValueError, match=r"scenes.reconstruct.num_gaussians 1024 differs from scenes.num_gaussians "
                                         r"2048.*set --scenes.num-gaussians instead"):
        TrainConfig(scenes=scenes)


NO_TRANSITION = {"transition_stage": StageConfig(0, 4, 1e-3)}
NO_STATE = {**NO_TRANSITION, "state_stage": StageConfig(0, 4, 1e-3)}
SCENE_TASKS = {"tasks": ("reach-v3", "push-v3"), "task_input": "scene"}


@pytest.mark.parametrize(
    ("changes", "reads"),
    [
        ({}, False),
        ({"reward_latents": True}, True),
        (NO_TRANSITION, True),
        (NO_STATE, True),
        ({"tasks": ("reach-v3", "push-v3")}, False),
        (SCENE_TASKS, True),
    ],
)
def test_the_run_and_the_model_config_agree_on_what_the_reward_head_reads(changes: dict, reads: bool) -> None:
    """Whether the reward head reads the latents comes from one rule: the run's ``reward_latent_input``, the model
    config it builds, and the model config's own default head (``reward=None``, not asked for latents) agree."""
    config = TrainConfig(**changes)
    model = world_model_config(config, ProtocolConfig().resolved(config.task))
    assert config.reward_latent_input == model.reward.latent_input == reads
    if not config.reward_latents:
        assert replace(model, reward=None).reward.latent_input == reads
