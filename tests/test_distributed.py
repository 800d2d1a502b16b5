"""Tests for training on several processes (torch.distributed, gloo on the CPU): the weights of a run on two
processes match those of one process with the same global batches, and resuming works as in one process."""

from __future__ import annotations

import os
import signal
import socket
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from conftest import spy_steps, tiny_config

import gwm_gym
from gwm_gym.distributed import BatchDraw, Processes
from gwm_gym.interrupts import Interrupted, StopRequest
from gwm_gym.models.noise import normal
from gwm_gym.models.vae import GaussianVAE
from gwm_gym.train import STATE_FILE, TrainConfig, train


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _process(rank: int, world_size: int, port: int, config: TrainConfig, stopped_rank: int | None) -> None:
    """One of the processes torchrun would start: its environment, then the training command's work; process
    ``stopped_rank`` alone has been asked to stop (as by a signal), and every one must stop at the same step."""
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    try:
        train(config, StopRequest(signal.SIGTERM if rank == stopped_rank else None))
        assert stopped_rank is None, "a process was asked to stop, and this one trained on to the end"
    except Interrupted as stopped:
        assert stopped_rank is not None and stopped.saved == config.out / STATE_FILE
    torch.distributed.destroy_process_group()


def train_on_processes(config: TrainConfig, world_size: int = 2, stopped_rank: int | None = None) -> None:
    mp.start_processes(_process, args=(world_size, _free_port(), config, stopped_rank), nprocs=world_size,
                       start_method="spawn")


def test_batch_draws_partition_the_global_batch() -> None:
    """Each process keeps its own rows of the batch one process draws, indices and per-row noise alike."""
    whole = BatchDraw(torch.Generator().manual_seed(3), Processes())
    indices, noise = whole.indices(100, 6), normal((6, 5), whole.generators(6))
    parts = [BatchDraw(torch.Generator().manual_seed(3), Processes(rank, 3)) for rank in range(3)]
    assert torch.equal(torch.cat([p.indices(100, 6) for p in parts]), indices)
    assert torch.equal(torch.cat([normal((2, 5), p.generators(6)) for p in parts]), noise)
    assert Processes(1, 3).rows(6) == slice(2, 4)
    with pytest.raises(ValueError, match="a batch of 5 does not split over 2 processes"):
        Processes(0, 2).rows(5)
    with pytest.raises(ValueError, match=r"one per row \(3\), got 2"):
        normal((3, 4), [torch.Generator(), torch.Generator()])


@pytest.mark.slow
def test_two_processes_train_the_weights_of_one(tiny_model_path: Path, tmp_path: Path) -> None:
    """Every stage on two gloo processes, each on half of each batch, ends at the single-process run's weights;
    only the main process writes, and the finished run's checkpoint loads."""
    config = replace(tiny_config(tiny_model_path.parent), out=tmp_path / "two")
    train_on_processes(config)
    assert_same_weights(tmp_path / "two", tiny_model_path)
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(p.name for p in tiny_model_path.iterdir())


@pytest.mark.slow
def test_two_processes_resume_a_run_of_one(tiny_model_path: Path, tmp_path: Path, monkeypatch) -> None:
    """A run interrupted in its dynamics stage on one process resumes on two and ends at the weights of the
    uninterrupted single-process run."""
    config = replace(tiny_config(tiny_model_path.parent), out=tmp_path / "resumed")
    spy_steps(monkeypatch, config, stop=("dynamics", 3))  # the state saved after step 2 of 6
    with pytest.raises(KeyboardInterrupt):
        train(config)
    monkeypatch.undo()
    assert torch.load(tmp_path / "resumed" / STATE_FILE, weights_only=True)["step"] == 2
    train_on_processes(config)
    assert_same_weights(tmp_path / "resumed", tiny_model_path)


@pytest.mark.slow
def test_a_stop_asked_of_one_process_stops_all_at_the_same_step(tiny_model_path: Path, tmp_path: Path) -> None:
    """A stop that reaches one process alone (a signal to one of them) stops both at its next step, the main one
    saving the state there; the run then resumes on one process and ends at the uninterrupted run's weights."""
    config = replace(tiny_config(tiny_model_path.parent), out=tmp_path / "stopped")
    train_on_processes(config, stopped_rank=1)
    state = torch.load(tmp_path / "stopped" / STATE_FILE, weights_only=True)
    assert (state["stage"], state["step"]) == ("vae", 0) and not (tmp_path / "stopped" / "config.json").exists()
    train(config)
    assert_same_weights(tmp_path / "stopped", tiny_model_path)


def assert_same_weights(path: Path, reference_path: Path) -> None:
    """The weights at ``path`` are those at ``reference_path`` to float rounding (the sums of the processes'
    gradients are taken in another order), and far from the untrained ones."""
    weights, reference = gwm_gym.load(path).state_dict(), gwm_gym.load(reference_path).state_dict()
    for key, value in weights.items():
        torch.testing.assert_close(value, reference[key], rtol=1e-4, atol=1e-4, msg=key)
    config = gwm_gym.load(reference_path).config
    torch.manual_seed(1)  # the tiny run's seed, which its model is initialised from, the VAE first
    fresh = GaussianVAE(config.vae).state_dict()
    assert max((reference[f"vae.{k}"] - v).abs().max().item() for k, v in fresh.items()) > 1e-3
