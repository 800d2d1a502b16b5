"""Tests for gwm-gym train and evaluate: a tiny end-to-end run, its checkpoint, resume, and the report."""

from __future__ import annotations

import json
from pathlib import Path

import torch

import gwm_gym
from conftest import tiny_config
from gwm_gym.cli import main
from gwm_gym.train import train


def test_train_resume_and_evaluate(tmp_path: Path, capsys) -> None:
    """Training writes a loadable checkpoint with its history; a rerun resumes (nothing retrained);
    evaluation reports every method at every horizon and writes its plot and video; the checkpoint keeps the
    run's diffusion settings."""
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
    assert set(result["per_horizon"]) == {"gwm", "gwm_memory", "copy_last", "vae"}
    for metrics in result["per_horizon"].values():
        assert all(len(v) == 3 for v in metrics.values())
    copy = result["per_horizon"]["copy_last"]["psnr"]
    assert copy[0] > 20  # the real frame t0 is a fair guess of t0 + 1
    assert (tmp_path / "model" / "eval" / "rollout.gif").stat().st_size > 1000
    assert "| gwm | psnr |" in capsys.readouterr().out
    loaded = gwm_gym.load(tmp_path / "model")
    assert loaded.config.task == "reach-v3" and loaded.config.edm == config.edm  # the run's noise and sampler
