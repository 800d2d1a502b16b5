"""Tests for gwm-gym train and evaluate: a tiny end-to-end run, its checkpoint, resume, and the report."""

from __future__ import annotations

import json
from pathlib import Path

import torch

import gwm_gym
from gwm_gym.cli import main
from gwm_gym.models.vae import GaussianVAEConfig
from gwm_gym.train import StageConfig, TrainConfig, train

TINY_VAE = GaussianVAEConfig(num_tokens=16, gaussians_per_token=8, latent_dim=4, width=32, heads=2,
                             encoder_layers=1, decoder_layers=1)


def tiny_config(root: Path, **kw) -> TrainConfig:
    return TrainConfig(
        task="reach-v3", data=root / "data", out=root / "model", episodes=3, max_episode_steps=8,
        val_fraction=0.34, seed=1, vae=TINY_VAE, dit_width=24, dit_depth=1, bank_size=4,
        vae_stage=StageConfig(4, 2, 1e-3), dynamics_stage=StageConfig(6, 4, 1e-3),
        reward_stage=StageConfig(4, 2, 1e-3), reward_window=4, checkpoint_every=2, progress=False, **kw,
    )


def test_train_resume_and_evaluate(tmp_path: Path, capsys) -> None:
    """Training writes a loadable checkpoint with its history; a rerun resumes (nothing retrained);
    evaluation reports every method at every horizon and writes its plot and video."""
    config = tiny_config(tmp_path)
    model = train(config)
    meta = json.loads((tmp_path / "model" / "config.json").read_text())
    history = meta["training"]["history"]
    assert history["done"] == ["vae", "dynamics", "reward"]
    assert [h["step"] for h in history["vae"]] == [2, 4] and "val_psnr" in history["vae"][-1]
    assert meta["training"]["val_episodes"] and meta["training"]["train_episodes"]
    assert 1 <= model.bank_latents.shape[0] <= 4

    again = train(config)
    for key, value in model.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key

    main(["evaluate", "--model", str(tmp_path / "model"), "--data", str(tmp_path / "data"), "--horizon", "3",
          "--starts", "0", "2", "--report-horizons", "1", "3", "--no-progress"])
    result = json.loads((tmp_path / "model" / "eval" / "metrics.json").read_text())
    assert set(result["per_horizon"]) == {"gwm", "copy_last", "vae"}
    for metrics in result["per_horizon"].values():
        assert all(len(v) == 3 for v in metrics.values())
    copy = result["per_horizon"]["copy_last"]["psnr"]
    assert copy[0] > 20  # the real frame t0 is a fair guess of t0 + 1
    assert (tmp_path / "model" / "eval" / "rollout.gif").stat().st_size > 1000
    assert "| gwm | psnr |" in capsys.readouterr().out
    assert gwm_gym.load(tmp_path / "model").config.task == "reach-v3"
