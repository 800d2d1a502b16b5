"""Shared fixtures: a tiny world model trained end to end on a few short real episodes; a job stopped by a signal;
a full disk."""

from __future__ import annotations

import errno
import io
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch
from huggingface_hub import constants
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import gwm_gym.atomic as atomic_module
import gwm_gym.training.loop as loop_module
from gwm_gym.hub import HUB_FILES
from gwm_gym.models.vae import GaussianVAEConfig
from gwm_gym.train import STAGES, StageConfig, TrainConfig, train

TINY_VAE = GaussianVAEConfig(num_tokens=16, gaussians_per_token=8, latent_dim=4, width=32, heads=2,
                             encoder_layers=1, decoder_layers=1)


def tiny_config(root: Path, **kw) -> TrainConfig:
    """A training run of a few seconds: 3 episodes of 8 steps, a few optimiser steps per stage, one torch thread, on
    the CPU (the CUDA tests ask for their device)."""
    return TrainConfig(
        data=root / "data", out=root / "model", episodes=3, max_episode_steps=8,
        val_fraction=0.34, seed=1, vae=TINY_VAE, dit_width=24, dit_depth=1, bank_size=4,
        vae_stage=StageConfig(4, 2, 1e-3), state_stage=StageConfig(4, 4, 1e-3),
        transition_stage=StageConfig(4, 4, 1e-3), transition_horizon=2, state_episodes=2,
        dynamics_stage=StageConfig(6, 4, 1e-3), reward_stage=StageConfig(4, 2, 1e-3), reward_window=4,
        checkpoint_every=2, progress=False, **{"task": "reach-v3", "threads": 1, "device": "cpu", **kw},
    )


COMMIT = "0123456789abcdef0123456789abcdef01234567"


def cached_repo(cache: Path, repo_id: str, model: Path) -> Path:
    """``model``'s files as the snapshot of ``repo_id`` at COMMIT, its ``main`` branch, in a hub cache."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / COMMIT
    snapshot.mkdir(parents=True)
    for name in HUB_FILES:
        if (model / name).is_file():
            shutil.copy(model / name, snapshot / name)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(COMMIT)
    return snapshot


@pytest.fixture
def offline_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    cache = tmp_path / "hub"
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    return cache


def step_async_dreams(make: Callable[[], Any], steps: int = 2) -> Any:
    """The rgb frames ``[2, H, W, 3]`` of two dreams made by ``make`` in AsyncVectorEnv workers (Gymnasium's default
    start method) after a seeded reset and ``steps`` zero-action steps; the workers are closed either way."""
    import gymnasium as gym
    import numpy as np

    workers = gym.vector.AsyncVectorEnv([make] * 2)
    try:
        frames, _ = workers.reset(seed=4)
        for _ in range(steps):
            frames, *_ = workers.step(np.zeros((2, *workers.single_action_space.shape), np.float32))
        return frames
    finally:
        workers.close()


@pytest.fixture(scope="session")
def tiny_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Checkpoint directory of a tiny reach-v3 model (episodes of 8 steps), trained once per test process."""
    root = tmp_path_factory.mktemp("tiny_model")
    train(tiny_config(root))
    return root / "model"


@pytest.fixture(scope="session")
def tiny_fetch_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Checkpoint directory of a tiny FetchReach-v4 model (episodes of 8 steps), trained once per test process."""
    root = tmp_path_factory.mktemp("tiny_fetch_model")
    train(tiny_config(root, task="FetchReach-v4"))
    return root / "model"


@pytest.fixture(scope="session")
def stateless_model_path(tiny_model_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny model's VAE with a DiT and reward head but no state head or transition (as checkpoints trained
    before state heads were), trained once per test process."""
    out = tmp_path_factory.mktemp("stateless_model") / "model"
    train(replace(tiny_config(tiny_model_path.parent), out=out, init=tiny_model_path,
                  state_stage=StageConfig(0, 4, 1e-3), transition_stage=StageConfig(0, 4, 1e-3)))
    return out


SCHEDULE = loop_module._schedule
"""the learning-rate schedule, which :func:`spy_steps` wraps"""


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

    monkeypatch.setattr(loop_module, "_schedule", schedule)
    return calls


def signalled(command: Sequence[str], ready: Callable[[str], bool], signum: int, log: Path,
              timeout: float = 300) -> tuple[int, str]:
    """Run ``command`` (unbuffered), send it ``signum`` once ``ready(output so far)`` holds, and wait for it to end;
    returns its exit code and its output (stdout and stderr)."""
    with log.open("w") as out:
        process = subprocess.Popen(list(command), stdout=out, stderr=subprocess.STDOUT,
                                   env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            deadline = time.monotonic() + timeout
            while not ready(log.read_text()):
                assert process.poll() is None, f"it ended ({process.returncode}) unready:\n{log.read_text()}"
                assert time.monotonic() < deadline, f"not ready after {timeout} s:\n{log.read_text()}"
                time.sleep(0.05)
            process.send_signal(signum)
            process.wait(timeout)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    return process.returncode, log.read_text()


class FullDisk:
    """``os`` as :mod:`gwm_gym.atomic` sees it on a disk with ``room`` bytes left: a write past them writes what fits
    and fails with ENOSPC. Set another of its functions (``fsync``, ``replace``) to make that one fail instead."""

    def __init__(self, room: int) -> None:
        self.room = room

    def __getattr__(self, name: str) -> Any:
        return getattr(os, name)

    def fdopen(self, fd: int, mode: str) -> io.BufferedWriter:
        return _FillingFile(io.FileIO(fd, "wb"), self)


class _FillingFile(io.BufferedWriter):
    """A file that takes up the room of its :class:`FullDisk`."""

    def __init__(self, raw: io.FileIO, disk: FullDisk) -> None:
        super().__init__(raw)
        self.disk = disk

    def write(self, data: Any) -> int:
        size = memoryview(data).nbytes
        if size > self.disk.room:
            super().write(memoryview(data).cast("B")[: self.disk.room])
            self.disk.room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.disk.room -= size
        return super().write(data)


def full_disk(monkeypatch: pytest.MonkeyPatch, room: int = 0) -> FullDisk:
    """From now on, every file gwm-gym writes goes to a :class:`FullDisk` with ``room`` bytes left."""
    disk = FullDisk(room)
    monkeypatch.setattr(atomic_module, "os", disk)
    return disk


def tensorboard_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the TensorBoard event files in ``folder``: tag -> ``[(step, value), ...]``."""
    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def pytest_configure(config: pytest.Config) -> None:
    """One torch thread per test process: the suite runs one process per core (``-n 2``), and more threads
    than cores slow the small models here by an order of magnitude."""
    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Back to one torch thread after every test: training, evaluation and agents set their own thread count."""
    yield
    torch.set_num_threads(1)
