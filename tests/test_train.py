"""Tests for gwm-gym train: a tiny end-to-end run, its checkpoint, and resuming it (or refusing to)."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from conftest import tiny_config

import gwm_gym
import gwm_gym.train as train_module
from gwm_gym.data import open_dataset
from gwm_gym.models.state import OBS_DIM
from gwm_gym.train import STAGES, STATE_FILE, StageConfig, TrainConfig, train

SCHEDULE = train_module._schedule


def spy_steps(monkeypatch: pytest.MonkeyPatch, config: TrainConfig, stop: tuple[str, int] | None = None) -> list:
    """Record ``(stage, step)`` of every optimiser step that ``train(config)`` takes from now on; raise
    KeyboardInterrupt instead of taking step ``stop`` (an interruption after ``stop[1]`` steps of that stage)."""
    names = {id(getattr(config, f"{name}_stage")): name for name in STAGES}
    calls: list[tuple[str, int]] = []

    def schedule(optimizer: torch.optim.Optimizer, stage: StageConfig, step: int) -> None:
        calls.append((names[id(stage)], step))
        if calls[-1] == stop:
            raise KeyboardInterrupt
        SCHEDULE(optimizer, stage, step)

    monkeypatch.setattr(train_module, "_schedule", schedule)
    return calls


def fixture_config(tiny_model_path: Path, out: Path, **changes) -> TrainConfig:
    """The settings of the ``tiny_model_path`` run (its dataset included), writing to ``out``."""
    return replace(tiny_config(tiny_model_path.parent), out=out, **changes)


def assert_same_weights(model: torch.nn.Module, reference: torch.nn.Module) -> None:
    state = model.state_dict()
    for key, value in reference.state_dict().items():
        assert torch.equal(state[key], value), key


def test_train_writes_checkpoint_with_history(tiny_model_path: Path) -> None:
    """Training writes a loadable checkpoint with its history and split; it keeps the run's diffusion settings."""
    meta = json.loads((tiny_model_path / "config.json").read_text())
    history = meta["training"]["history"]
    assert history["done"] == ["vae", "state", "dynamics", "reward"]
    assert [h["step"] for h in history["vae"]] == [2, 4] and "val_psnr" in history["vae"][-1]
    assert [h["step"] for h in history["state"]] == [2, 4]
    assert {"val_hand_cm", "val_object_cm", "const_hand_cm", "const_object_cm"} <= history["state"][-1].keys()
    assert meta["heads"] == ["dynamics", "reward", "state"]
    assert [h["step"] for h in history["dynamics"]] == [2, 4, 6]
    assert meta["training"]["val_episodes"] and meta["training"]["train_episodes"]
    loaded = gwm_gym.load(tiny_model_path)
    assert 1 <= loaded.bank_latents.shape[0] <= 4
    assert loaded.config.task == "reach-v3" and loaded.config.edm == tiny_config(tiny_model_path.parent).edm


def test_rerun_of_finished_run_trains_nothing(tmp_path: Path, tiny_model_path: Path, monkeypatch) -> None:
    """Rerunning a finished run takes no optimiser step and rebuilds the same model; where it lives and how fast it
    runs (out, threads, workers, progress) may change."""
    shutil.copytree(tiny_model_path, tmp_path / "model")
    config = fixture_config(tiny_model_path, tmp_path / "model", threads=1, workers=1)
    steps = spy_steps(monkeypatch, config)
    assert_same_weights(train(config), gwm_gym.load(tiny_model_path))
    assert steps == []


def test_resume_mid_stage_continues_at_saved_step_and_matches_uninterrupted(
    tmp_path: Path, tiny_model_path: Path, monkeypatch
) -> None:
    """A run interrupted in the middle of the dynamics stage resumes at its last saved step, takes exactly the
    remaining steps, and ends with the weights and history of the uninterrupted run (``tiny_model_path``);
    the settings of the not yet started reward stage may change on resume, those of the dynamics may not."""
    config = fixture_config(tiny_model_path, tmp_path / "model")
    steps = spy_steps(monkeypatch, config, stop=("dynamics", 3))
    with pytest.raises(KeyboardInterrupt):
        train(config)
    assert steps == [(stage, s) for stage in ("vae", "state", "dynamics") for s in range(4)]
    state = torch.load(tmp_path / "model" / STATE_FILE, weights_only=True)
    assert (state["stage"], state["step"]) == ("dynamics", 2)  # saved every 2 steps: step 3 is lost

    with pytest.raises(ValueError, match=r"dynamics_stage\.lr: 0\.001 vs 0\.002"):
        train(replace(config, dynamics_stage=StageConfig(6, 4, 2e-3)))
    later = replace(config, reward_stage=StageConfig(8, 2, 1e-3))
    steps = spy_steps(monkeypatch, later, stop=("dynamics", 2))
    with pytest.raises(KeyboardInterrupt):
        train(later)  # accepted: it resumes the dynamics at step 2
    assert steps == [("dynamics", 2)]

    steps = spy_steps(monkeypatch, config)
    resumed = train(config)
    assert steps == [("dynamics", s) for s in range(2, 6)] + [("reward", s) for s in range(4)]
    assert_same_weights(resumed, gwm_gym.load(tiny_model_path))
    history = json.loads((tmp_path / "model" / "config.json").read_text())["training"]["history"]
    reference = json.loads((tiny_model_path / "config.json").read_text())["training"]["history"]
    for stage in STAGES:
        assert history[stage] == reference[stage], stage


def test_resume_refuses_other_settings_and_unreadable_states(tmp_path: Path, tiny_model_path: Path) -> None:
    """A state whose weight-shaping settings differ (another task, more steps of a finished stage) is refused with
    each difference and how to start over; so are a state of other episodes, one without settings and a corrupt
    one."""
    out = tmp_path / "model"
    out.mkdir()
    path = out / STATE_FILE
    shutil.copy(tiny_model_path / STATE_FILE, path)
    other = fixture_config(tiny_model_path, out, task="push-v3", vae_stage=StageConfig(8, 2, 1e-3))
    with pytest.raises(ValueError, match="stored vs requested") as error:
        train(other)
    message = str(error.value)
    assert "  task: 'reach-v3' vs 'push-v3'" in message and "  vae_stage.steps: 4 vs 8" in message
    assert f"delete {path} or choose another --out" in message
    assert "threads" not in message and "out:" not in message

    state = torch.load(path, weights_only=True)
    state["episodes"]["train"].append(99)  # trained on a dataset that held one more episode
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"was trained on other episodes of .* \(stored vs requested\)"):
        train(fixture_config(tiny_model_path, out))
    del state["config"]
    torch.save(state, path)
    with pytest.raises(ValueError, match=f"{re.escape(str(path))} records no run settings.*delete"):
        train(fixture_config(tiny_model_path, out))
    path.write_bytes(b"not a training state")
    with pytest.raises(ValueError, match=f"{re.escape(str(path))} is corrupt"):
        train(fixture_config(tiny_model_path, out))


def test_bank_holds_the_real_start_observations(tiny_model_path: Path) -> None:
    """Bank start k holds the real observation (goal included) of training episode k's first frame, and a frame-0
    start's previous reward and past actions are 0, as in training."""
    model = gwm_gym.load(tiny_model_path)
    dataset = open_dataset(tiny_model_path.parent / "data")
    first = {r.index: dataset[i].obs[0] for i, r in enumerate(dataset.records) if r.task == "reach-v3"}
    train_episodes = model.meta["training"]["train_episodes"]
    K = model.bank_latents.shape[0]
    expected = torch.stack([torch.from_numpy(first[i]).float() for i in train_episodes[:K]])
    assert model.bank_obs.shape == (K, OBS_DIM) and torch.equal(model.bank_obs, expected)
    assert not model.bank_rewards.any() and not model.bank_actions.any()


def test_zero_state_steps_train_a_model_without_a_state_head(tmp_path: Path, tiny_model_path: Path) -> None:
    """A run with ``state_stage.steps`` 0 trains no state head, and its reward head takes no observation."""
    model = train(fixture_config(tiny_model_path, tmp_path / "model", state_stage=StageConfig(0, 4, 1e-3)))
    assert model.state_head is None and model.config.reward.state_dim == 0
    loaded = gwm_gym.load(tmp_path / "model")
    assert loaded.heads == ["dynamics", "reward"] and "bank_obs" not in loaded.state_dict()
    assert loaded.meta["training"]["history"]["done"] == list(STAGES)
