"""Tests for gwm_gym.device and the ``device`` / ``precision`` options: device names and their errors, bfloat16
autocast, a bf16 training run, dreams whose state lives on a chosen device; the CUDA paths where CUDA is."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import tiny_config

import gwm_gym
from gwm_gym.device import autocast, check_precision, resolve_device
from gwm_gym.envs.models import resolve_model
from gwm_gym.train import TrainConfig, train

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_device_names_resolve_and_bad_ones_are_named() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    expected = torch.device("cuda", torch.cuda.current_device()) if torch.cuda.is_available() else torch.device("cpu")
    assert resolve_device("auto") == resolve_device(None) == expected
    with pytest.raises(ValueError, match=r"device must be auto, cpu, cuda or cuda:N, got 'tpu'"):
        resolve_device("tpu")
    with pytest.raises(ValueError, match=r"device must be auto, cpu, cuda or cuda:N, got 'meta'"):
        resolve_device("meta")
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    with pytest.raises(ValueError, match=rf"device 'cuda:{count}' asked for, and this machine has {count} CUDA"):
        resolve_device(f"cuda:{count}")
    with pytest.raises(ValueError, match=r"precision must be one of \('fp32', 'bf16'\), got 'fp16'"):
        check_precision("fp16")
    with pytest.raises(ValueError, match="precision must be one of"):
        TrainConfig(precision="half")


def test_bf16_autocast_runs_matrix_products_in_bfloat16() -> None:
    layer, x = torch.nn.Linear(4, 3), torch.randn(2, 4)
    with autocast(torch.device("cpu"), "fp32"):
        assert layer(x).dtype == torch.float32
    with autocast(torch.device("cpu"), "bf16"):
        out = layer(x)
    assert out.dtype == torch.bfloat16 and layer.weight.dtype == torch.float32
    torch.testing.assert_close(out.float(), layer(x), atol=0.05, rtol=0.02)


@pytest.mark.slow
def test_bf16_training_takes_nearby_but_other_steps(tiny_model_path: Path, tmp_path: Path) -> None:
    """The same run in bf16 ends near the fp32 run's weights (same start, a few steps) but not on them, and its
    checkpoint loads; a resume may change the precision (it is not a setting that shapes the weights)."""
    config = replace(tiny_config(tiny_model_path.parent), out=tmp_path / "bf16", precision="bf16", device="cpu")
    model = train(config)
    reference = gwm_gym.load(tiny_model_path).state_dict()
    weights = gwm_gym.load(tmp_path / "bf16").state_dict()
    difference = max((weights[k] - reference[k]).abs().max().item() for k in reference if k.startswith("denoiser."))
    assert 0 < difference < 0.05
    assert all(torch.isfinite(v).all() for v in weights.values() if v.is_floating_point())
    assert model.device == torch.device("cpu")
    train(replace(config, precision="fp32"))  # the finished run resumes under the other precision: nothing to do


def test_a_model_given_to_a_device_is_moved_in_place_and_a_named_one_loaded_there(tiny_fetch_model_path: Path) -> None:
    model = gwm_gym.load(tiny_fetch_model_path)
    assert resolve_model("FetchReach-v4", model, "cpu") is model and model.device == torch.device("cpu")
    assert resolve_model("FetchReach-v4", str(tiny_fetch_model_path), "auto").device == resolve_device("auto")
    with pytest.raises(ValueError, match="device must be"):
        gym.make("GWMDream-Fetch-v0", model=model, device="gpu")


def _drive(env: gym.Env, steps: int) -> list[np.ndarray]:
    obs, _ = env.reset(seed=3)
    rng, seen = np.random.default_rng(0), [obs["observation"]]
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        seen.append(obs["observation"])
    return seen


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=[CUDA, pytest.mark.cuda])])
def test_a_dream_on_a_device_follows_the_cpu_dream(tiny_fetch_model_path: Path, device: str) -> None:
    """A state dream (deterministic: the transition alone) on ``device`` gives the CPU dream's observations, as
    numpy float64, from the same start and actions; its state tensors live there."""
    cpu = gym.make("GWMDream-Fetch-v0", model=str(tiny_fetch_model_path), start="bank")
    there = gym.make("GWMDream-Fetch-v0", model=str(tiny_fetch_model_path), start="bank", device=device)
    assert there.unwrapped._batch.obs.device.type == device
    a, b = _drive(cpu, 6), _drive(there, 6)
    assert all(isinstance(o, np.ndarray) and o.dtype == np.float64 for o in b)
    np.testing.assert_allclose(np.stack(b), np.stack(a), atol=1e-4)


@CUDA
@pytest.mark.cuda
def test_frames_dream_on_cuda_gives_numpy_frames(tiny_fetch_model_path: Path) -> None:
    env = gym.make_vec("GWMDream-Fetch-v0", num_envs=3, model=str(tiny_fetch_model_path), obs_mode="rgb",
                       start="bank", device="cuda")
    obs, _ = env.reset(seed=0)
    obs, reward, *_ = env.step(env.action_space.sample())
    assert obs["observation"].dtype == np.uint8 and obs["observation"].shape[0] == 3 and reward.shape == (3,)


@CUDA
@pytest.mark.cuda
def test_cuda_training_writes_a_checkpoint_that_loads_on_the_cpu(tiny_model_path: Path, tmp_path: Path) -> None:
    config = replace(tiny_config(tiny_model_path.parent), out=tmp_path / "cuda", device="cuda", precision="bf16")
    assert train(config).device.type == "cuda"
    assert gwm_gym.load(tmp_path / "cuda").device == torch.device("cpu")


def test_commands_refuse_a_device_they_cannot_use_before_any_work(tiny_model_path: Path, tmp_path: Path) -> None:
    """A bad --device stops training, evaluation and the agent at their start, with the device named; a run alone
    on the CPU needs no process group."""
    from gwm_gym.agents.train import AgentConfig, train_in_dream
    from gwm_gym.distributed import Processes
    from gwm_gym.evaluate import EvaluateConfig, evaluate

    assert Processes.from_environment("cpu") == Processes(0, 1, torch.device("cpu"))
    assert not torch.distributed.is_initialized()
    with pytest.raises(ValueError, match="got 'tpu'"):
        train(replace(tiny_config(tmp_path), device="tpu"))
    assert not (tmp_path / "data").exists()  # refused before collecting
    with pytest.raises(ValueError, match="got 'tpu'"):
        evaluate(EvaluateConfig(model=tiny_model_path, data=tiny_model_path.parent / "data", out=tmp_path / "eval",
                                device="tpu", progress=False))
    with pytest.raises(ValueError, match="got 'tpu'"):
        train_in_dream(AgentConfig(task="reach-v3", model=str(tiny_model_path), obs_mode="state", device="tpu",
                                   out=tmp_path / "agent", progress=False))
    assert not (tmp_path / "eval").exists() and not (tmp_path / "agent").exists()  # nothing written
