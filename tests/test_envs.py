"""Tests for gwm_gym.envs: registration, spaces, checkers, determinism, batching, branching, errors, pickling,
worker processes and memory."""

from __future__ import annotations

import os
import pickle
import re
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import gwm_gym
from gwm_gym.capture import CaptureConfig, MetaWorldTask
from gwm_gym.capture.metaworld import GOAL, HAND, OBS_DIM
from gwm_gym.device import rss_mb
from gwm_gym.envs.dream import STARTS, DreamVectorEnv, side_by_side
from gwm_gym.envs.dream_batch import DreamBatch
from gwm_gym.envs.moments import Moments
from gwm_gym.envs.observations import FramePipeline
from gwm_gym.envs.real import RealEnv
from gwm_gym.models.rollout import context_window

MODES = ["rgb", "splat", "latent"]
DREAM, REAL = "GWMDream-MetaWorld-v0", "GWMReal-MetaWorld-v0"


def assert_no_autograd(batch: DreamBatch) -> None:
    """No state tensor of the dreams records autograd history (which would keep every earlier graph alive)."""
    for name, value in vars(batch).items():
        for tensor in value if isinstance(value, tuple) else (value,):
            if isinstance(tensor, torch.Tensor):
                assert tensor.grad_fn is None and not tensor.requires_grad, name


@pytest.mark.parametrize("obs_mode", MODES)
@pytest.mark.slow
def test_dream_and_real_share_spaces_and_pass_the_checker(tiny_model_path: Path, obs_mode: str) -> None:
    """Dream and real twin have identical spaces and both pass Gymnasium's env checker in every mode."""
    kw = {"task": "reach-v3", "obs_mode": obs_mode, "model": str(tiny_model_path)}
    dream = gym.make("GWMDream-MetaWorld-v0", start="bank", **kw).unwrapped  # the start does not matter here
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


@pytest.mark.slow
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


def latent_rollout(model: Any, **kw: Any) -> np.ndarray:
    """The latent observation after three random steps of a bank-start dream of ``model`` (``kw`` to ``gym.make``)."""
    env = gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=model, start="bank", **kw)
    obs, _ = env.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
    env.close()
    return obs


def test_sampling_steps_set_the_dreams_sampler(tiny_model_path: Path) -> None:
    """``sampling_steps`` dreams as the model would with that many sampler steps (the shared model untouched),
    single and batched; fewer than one is refused by name."""
    model = gwm_gym.load(tiny_model_path)
    one_step = gwm_gym.load(tiny_model_path)
    one_step.config = replace(one_step.config, edm=replace(one_step.config.edm, num_steps=1))

    fast = latent_rollout(model, sampling_steps=1)
    np.testing.assert_array_equal(fast, latent_rollout(one_step))
    assert not np.array_equal(fast, latent_rollout(model)) and model.config.edm.num_steps == 3
    vector = gym.make_vec("GWMDream-MetaWorld-v0", num_envs=2, obs_mode="latent", model=model, start="bank",
                          sampling_steps=1)
    assert vector.unwrapped._batch.edm.num_steps == 1
    vector.close()
    with pytest.raises(ValueError, match="sampling_steps must be >= 1"):
        gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=model, sampling_steps=0)


def test_sampling_precision_runs_the_dit_in_bfloat16(tiny_model_path: Path) -> None:
    """``sampling_precision="bfloat16"`` dreams as the model would with ``EDMConfig.precision`` bfloat16: float32
    observations near the float32 dream's but not equal to them (the DiT's calls did run in bfloat16); an unknown
    precision is refused by name."""
    model = gwm_gym.load(tiny_model_path)
    bf16 = gwm_gym.load(tiny_model_path)
    bf16.config = replace(bf16.config, edm=replace(bf16.config.edm, precision="bfloat16"))
    low, full = latent_rollout(model, sampling_precision="bfloat16"), latent_rollout(model)
    np.testing.assert_array_equal(low, latent_rollout(bf16))
    assert low.dtype == full.dtype == np.float32 and model.config.edm.precision == "float32"
    assert not np.array_equal(low, full)
    np.testing.assert_allclose(low, full, atol=0.05 * np.abs(full).max())
    with pytest.raises(ValueError, match="sampling_precision must be one of"):
        gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=model, sampling_precision="float16")


def test_guidance_steps_set_the_dreams_state_guidance(tiny_model_path: Path, stateless_model_path: Path) -> None:
    """``guidance_steps`` dreams as the model would with that guidance (the shared model untouched), single, batched
    and in an AsyncVectorEnv worker; a model without a state transition refuses it."""
    model = gwm_gym.load(tiny_model_path)
    guided = gwm_gym.load(tiny_model_path)
    guided.config = replace(guided.config, guidance=replace(guided.config.guidance, steps=3))
    np.testing.assert_array_equal(latent_rollout(guided, guidance_steps=0), latent_rollout(model))
    three = latent_rollout(model, guidance_steps=3)
    np.testing.assert_array_equal(three, latent_rollout(guided))
    assert model.config.guidance.steps == 0 and not np.array_equal(three, latent_rollout(model))
    vector = gym.make_vec("GWMDream-MetaWorld-v0", num_envs=2, obs_mode="latent", model=model, start="bank",
                          guidance_steps=3)
    assert vector.unwrapped._batch.guidance.steps == 3
    vector.close()

    def make() -> gym.Env:
        return gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=str(tiny_model_path), start="bank",
                        guidance_steps=3)

    workers = gym.vector.AsyncVectorEnv([make])  # Gymnasium's default start method: autograd in a worker
    try:
        obs, _ = workers.reset(seed=4)
        rng = np.random.default_rng(0)
        for _ in range(3):
            obs, *_ = workers.step(rng.uniform(-1, 1, (1, 4)).astype(np.float32))
    finally:
        workers.close()
    np.testing.assert_allclose(obs[0], three, rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="guidance_steps pull the frames to the state transition's hand: this model"):
        gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=stateless_model_path, start="bank",
                 guidance_steps=2)


def test_spread_draws_report_the_frames_spread_and_leave_the_dream_as_it_is(tiny_model_path: Path) -> None:
    """With ``spread_draws`` a vector dream dreams what it dreams without them (the extra draws have noise of their
    own) and reports ``info["sample_spread"]`` (0 at a reset, positive after a step) as the model computes it from
    the state before the step; a dream that draws no frames, or a negative count, is refused by name."""
    model = gwm_gym.load(tiny_model_path)
    actions = np.random.default_rng(0).uniform(-1, 1, (3, 2, 4)).astype(np.float32)

    def rollout(**kw: Any) -> tuple[np.ndarray, list[dict]]:
        env = gym.make_vec(DREAM, num_envs=2, obs_mode="latent", model=model, start="bank", **kw)
        obs, info = env.reset(seed=3)
        seen, infos = [obs], [info]
        for action in actions:
            if kw:  # the spread the next step will report, from the dreams' state before it
                batch = env.unwrapped._batch
                before = (batch.context.clone(), batch.past_actions.clone(), batch.obs.clone(),
                          [g.get_state() for g in batch.spread_generators])
            obs, _, _, _, info = env.step(action)
            seen.append(obs), infos.append(info)
        env.close()
        if kw:
            context, past, obs_before, states = before
            history = torch.cat([past, torch.from_numpy(actions[-1])[:, None]], dim=1)
            generators = [torch.Generator().set_state(s) for s in states]
            expected = model.sample_spread(batch.context[:, -1], context, history, batch.anchors, generators,
                                           kw["spread_draws"], obs_before, batch.obs, task=batch.task_ids)
            np.testing.assert_allclose(infos[-1]["sample_spread"], expected.double().numpy(), rtol=1e-5)
        return np.stack(seen), infos

    plain, plain_infos = rollout()
    spread, infos = rollout(spread_draws=2)
    np.testing.assert_array_equal(spread, plain)
    assert "sample_spread" not in plain_infos[-1]
    np.testing.assert_array_equal(infos[0]["sample_spread"], [0.0, 0.0])
    assert all(info["sample_spread"].shape == (2,) and (info["sample_spread"] > 0).all() for info in infos[1:])
    # a pickled dream (as a worker process receives one) goes on drawing the same spread
    env = gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=model, start="bank", spread_draws=2)
    env.reset(seed=1)
    batch = env.unwrapped._batch
    copy = pickle.loads(pickle.dumps(batch))
    batch.step(torch.from_numpy(actions[0, :1])), copy.step(torch.from_numpy(actions[0, :1]))
    torch.testing.assert_close(copy.spread, batch.spread, rtol=0, atol=0)
    env.close()
    with pytest.raises(ValueError, match="spread_draws=2 needs dreams that draw frames"):
        gym.make("GWMDream-MetaWorld-v0", obs_mode="state", model=model, spread_draws=2)
    with pytest.raises(ValueError, match="spread_draws must be >= 0"):
        gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=model, spread_draws=-1)



@pytest.mark.slow
def test_compile_dreams_as_the_plain_model_and_keeps_its_weights(tiny_model_path: Path) -> None:
    """``compile=True`` compiles the shared model's DiT in place: the dream's latents match the uncompiled model's
    to float rounding, and the state_dict (keys and weights hash) is unchanged."""
    plain, model = gwm_gym.load(tiny_model_path), gwm_gym.load(tiny_model_path)
    keys, sha256 = list(model.state_dict()), model.weights_sha256

    def rollout(model: Any, **kw: Any) -> np.ndarray:
        env = gym.make("GWMDream-MetaWorld-v0", obs_mode="latent", model=model, start="bank", sampling_steps=1, **kw)
        obs, _ = env.reset(seed=2)
        rng, seen = np.random.default_rng(1), [obs]
        for _ in range(2):
            seen.append(env.step(rng.uniform(-1, 1, 4).astype(np.float32))[0])
        env.close()
        return np.stack(seen)

    compiled = rollout(model, compile=True)
    assert model.denoiser.network._compiled_call_impl is not None and plain.denoiser.network._compiled_call_impl is None
    np.testing.assert_allclose(compiled, rollout(plain), atol=1e-4)
    assert list(model.state_dict()) == keys and model.weights_sha256 == sha256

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
    """make_vec gives the native batched env; truncation autoresets within the step; bad actions raise."""
    envs = gym.make_vec("GWMDream-MetaWorld-v0", num_envs=3, obs_mode="latent", model=str(tiny_model_path),
                        start="bank")
    assert isinstance(envs.unwrapped, DreamVectorEnv) and envs.observation_space.shape[0] == 3
    obs, _ = envs.reset(seed=0)
    horizon = envs.unwrapped.model.config.protocol["max_episode_steps"]
    for _ in range(horizon):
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
    for env in (real, dream):  # at the branch the appearance memory shows the real frame itself; step away
        env.step(np.array([0.5, 0.5, 0.0, 0.0], np.float32))
    frame = dream.unwrapped.render_comparison(real)
    real_frame, dream_frame = real.render(), dream.render()
    error = np.minimum(2 * np.abs(real_frame.astype(int) - dream_frame.astype(int)), 255)
    assert error.any()  # the panel is checked against a real difference, not a trivial 0
    np.testing.assert_array_equal(frame, np.concatenate([real_frame, dream_frame, error], axis=1))
    np.testing.assert_array_equal(side_by_side(real_frame, dream_frame), frame)
    real.close()


@pytest.mark.slow
def test_envs_pickle_with_their_state(tiny_model_path: Path) -> None:
    """A stepped env survives pickling with its state: the copy steps as the original does."""
    for env_id in (DREAM, REAL):
        env = gym.make(env_id, obs_mode="latent", model=str(tiny_model_path))
        env.reset(seed=0)
        env.step(np.ones(4, np.float32))
        twin = pickle.loads(pickle.dumps(env))
        action = np.array([0.2, -0.3, 0.1, 0.0], np.float32)
        np.testing.assert_allclose(env.step(action)[0], twin.step(action)[0], atol=1e-6)
        env.close()


WORKERS_SCRIPT = """
import sys

import gymnasium as gym
import numpy as np
import torch

import gwm_gym  # registers the IDs (and the fork hook)


def make(env_id, model, task="reach-v3"):
    return gym.make(f"gwm_gym:{env_id}", task=task, obs_mode="latent", model=model)


if __name__ == "__main__":
    model, context = sys.argv[1], None if sys.argv[2] == "default" else sys.argv[2]
    torch.set_num_threads(2)  # the parent runs torch's thread pool before the workers start
    torch.nn.init.zeros_(torch.empty(1000, 1000))
    for env_id in ("GWMDream-MetaWorld-v0", "GWMReal-MetaWorld-v0"):
        envs = gym.vector.AsyncVectorEnv([lambda: make(env_id, model)] * 2, context=context)
        envs.reset(seed=0)
        obs, reward, *_ = envs.step(np.zeros((2, 4), np.float32))
        envs.close()
        print(env_id, obs.shape, reward.shape, flush=True)
    if context is None:  # a worker whose env cannot be made ends the vector env with an error
        try:
            gym.vector.AsyncVectorEnv([lambda: make(env_id, model), lambda: make(env_id, model, "reach-v9")])
        except (ValueError, OSError, EOFError) as exc:
            print("worker error:", type(exc).__name__, flush=True)
"""


@pytest.mark.parametrize("context", ["default", "spawn"])
@pytest.mark.slow
def test_both_ids_run_in_async_vector_env_workers_after_torch_used_threads(
    tiny_model_path: Path, tmp_path: Path, context: str
) -> None:
    """AsyncVectorEnv workers of both IDs start and step with the default start method (fork on Linux) and
    with spawn, after the parent ran torch's thread pool with 2 threads (fork used to hang the workers in their
    first parallel op); a worker that cannot make its env fails with an error instead of hanging."""
    script = tmp_path / "workers.py"
    script.write_text(WORKERS_SCRIPT)
    command = [sys.executable, str(script), str(tiny_model_path), context]
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )  # its own process group: a hang is killed with its workers
    try:
        stdout, stderr = process.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        stdout, stderr = process.communicate()
        pytest.fail(f"AsyncVectorEnv workers ({context}) hung: {stdout} {stderr}")
    assert process.returncode == 0, stderr
    for env_id in (DREAM, REAL):
        assert f"{env_id} (2, 16, 4) (2,)" in stdout
    if context == "default":
        assert "worker error:" in stdout and "unknown task 'reach-v9'" in stderr


def test_repeated_branching_keeps_no_autograd_state_and_bounded_memory(tiny_model_path: Path) -> None:
    """Branching a vector dream from the real twin again and again neither records autograd history in the
    dream state nor grows the process's memory (each reset used to keep its render graph alive)."""
    real = gym.make(REAL, obs_mode="latent", model=str(tiny_model_path))
    real.reset(seed=0)
    real.step(np.full(4, 0.5, np.float32))
    envs = DreamVectorEnv(4, obs_mode="latent", model=str(tiny_model_path))
    for _ in range(3):  # warm-up: allocator pools and lazy buffers
        envs.reset(seed=0, options={"from_real": real})
    before = rss_mb()
    for _ in range(15):
        envs.reset(options={"from_real": real})
    assert_no_autograd(envs._batch)
    assert rss_mb() - before < 16
    real.close()


def test_long_dream_run_with_autoresets_keeps_bounded_memory(tiny_model_path: Path) -> None:
    """64 batched steps of 4 dreams (8 autoresets of each) record no autograd history and keep memory bounded
    (10,000 steps would take minutes on CPU; the leak grew by tens of MB in these 64)."""
    envs = DreamVectorEnv(4, obs_mode="latent", model=str(tiny_model_path), start="bank")
    envs.reset(seed=0)
    actions = np.full((4, 4), 0.3, np.float32)
    for _ in range(16):
        envs.step(actions)
    before = rss_mb()
    for _ in range(64):
        envs.step(actions)
    assert_no_autograd(envs._batch)
    assert rss_mb() - before < 16


@pytest.mark.slow
def test_vector_env_seeds_each_env_as_a_single_env(tiny_model_path: Path) -> None:
    """Env i of a batch reset with seed s_i dreams what a single env reset with s_i dreams (observations and
    rewards, through an autoreset); ``seed=s`` means seeds s + i; another seed of one env changes only it."""
    seeds, model = [1, 2, 99], str(tiny_model_path)
    envs = gym.make_vec(DREAM, num_envs=3, obs_mode="rgb", model=model)
    horizon = envs.unwrapped.model.config.protocol["max_episode_steps"]
    actions = np.random.default_rng(0).uniform(-1, 1, (horizon + 3, 3, 4)).astype(np.float32)
    obs, _ = envs.reset(seed=seeds)
    batch_obs, batch_rewards = [obs], []
    for action in actions:
        obs, reward, _, truncated, _ = envs.step(action)
        batch_obs.append(obs)
        batch_rewards.append(reward)
    assert truncated.sum() == 0 and len(batch_rewards) > horizon  # the last steps are after an autoreset
    for i, seed in enumerate(seeds):
        env = gym.make(DREAM, obs_mode="rgb", model=model)
        obs, _ = env.reset(seed=seed)
        for t, action in enumerate(actions):
            np.testing.assert_array_equal(obs, batch_obs[t][i])
            obs, reward, _, truncated, _ = env.step(action[i])
            assert reward == pytest.approx(batch_rewards[t][i], abs=1e-5)
            if truncated:
                obs, _ = env.reset()
        np.testing.assert_array_equal(obs, batch_obs[-1][i])
    first, _ = envs.reset(seed=1)
    np.testing.assert_array_equal(first, envs.reset(seed=[1, 2, 3])[0])
    a = envs.step(actions[0])[1]
    envs.reset(seed=[1, 2, 4])
    b = envs.step(actions[0])[1]
    np.testing.assert_array_equal(a[:2], b[:2])
    assert a[2] != b[2]  # the rewards of the env whose seed changed


def test_vector_env_refuses_bad_seeds_render_modes_and_steps_before_reset(tiny_model_path: Path) -> None:
    """A seed list of the wrong length, a render mode other than rgb_array, and a step before reset raise."""
    envs = DreamVectorEnv(2, obs_mode="latent", model=str(tiny_model_path))
    with pytest.raises(RuntimeError, match=r"call reset\(\) first"):
        envs.step(np.zeros((2, 4), np.float32))
    with pytest.raises(ValueError, match="seed holds 3 seeds; it must hold num_envs=2"):
        envs.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="seeds must be ints or None, got 'a'"):
        envs.reset(seed=[1, "a"])
    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array', got 'human'"):
        gym.make_vec(DREAM, num_envs=2, render_mode="human", model=str(tiny_model_path))


@pytest.mark.parametrize("env_id", [DREAM, REAL, "vector"])
def test_unknown_reset_options_raise(tiny_model_path: Path, env_id: str) -> None:
    """A reset option an env does not take raises a ValueError naming it (the real twin takes none)."""
    if env_id == "vector":
        env = DreamVectorEnv(2, obs_mode="latent", model=str(tiny_model_path))
    else:
        env = gym.make(env_id, obs_mode="latent", model=str(tiny_model_path), disable_env_checker=True)
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['form_real'\]"):
        env.reset(seed=0, options={"form_real": None})
    if env_id == REAL:
        with pytest.raises(ValueError, match=r"\['from_real'\]; this env takes none"):
            env.reset(seed=0, options={"from_real": None})
    env.close()


def test_from_real_refuses_other_checkpoints_and_objects_that_are_not_real_twins(tiny_model_path: Path) -> None:
    """from_real must be a reset real twin of the dream's very weights: another checkpoint of the task (another
    VAE), an un-reset twin, a string, a dream env or a bare MetaWorld task raise a ValueError that says so."""
    dream = gym.make(DREAM, obs_mode="latent", model=str(tiny_model_path))
    other = gwm_gym.load(tiny_model_path)
    with torch.no_grad():
        next(other.vae.parameters()).add_(1e-3)
    stranger = gym.make(REAL, obs_mode="latent", model=other)
    stranger.reset(seed=0)
    with pytest.raises(ValueError, match="another reach-v3 checkpoint than the dream"):
        dream.reset(seed=0, options={"from_real": stranger})
    fresh = gym.make(REAL, obs_mode="latent", model=str(tiny_model_path))
    with pytest.raises(ValueError, match="from_real has not been reset"):
        dream.reset(seed=0, options={"from_real": fresh})
    task = MetaWorldTask(CaptureConfig(task="reach-v3"))
    for thing, name in [("real", "str"), (dream, "OrderEnforcing"), (task, "MetaWorldTask"), ([fresh], "list")]:
        with pytest.raises(ValueError, match=f"from_real must be a GWMReal-MetaWorld-v0 env, got {name}"):
            dream.reset(seed=0, options={"from_real": thing})
    for env in (stranger, fresh, task):
        env.close()


def test_vector_env_branches_from_one_real_twin_or_one_per_env(tiny_model_path: Path) -> None:
    """from_real on the vector env: one twin starts every env at its frame, a list starts env i at twin i's,
    and a list of another length than num_envs raises."""
    reals, latest = [], []
    for seed, steps in [(0, 1), (3, 2)]:
        real = gym.make(REAL, obs_mode="latent", model=str(tiny_model_path))
        obs, _ = real.reset(seed=seed)
        for _ in range(steps):
            obs, *_ = real.step(np.array([0.4, -0.2, 0.1, 0.0], np.float32))
        reals.append(real)
        latest.append(obs)
    envs = gym.make_vec(DREAM, num_envs=2, obs_mode="latent", model=str(tiny_model_path))
    obs, _ = envs.reset(seed=0, options={"from_real": reals[1]})
    np.testing.assert_allclose(obs, np.stack([latest[1]] * 2), atol=1e-5)
    obs, _ = envs.reset(seed=0, options={"from_real": reals})
    np.testing.assert_allclose(obs, np.stack(latest), atol=1e-5)
    with pytest.raises(ValueError, match=r"from_real holds 1 envs; pass one, or one per reset env \(2\)"):
        envs.reset(seed=0, options={"from_real": reals[:1]})
    for real in reals:
        real.close()


def test_dream_steps_are_the_models_rollout_and_reward(tiny_model_path: Path) -> None:
    """A dream branched from the real twin predicts what model.rollout and model.reward give by hand for the
    real episode's context window (context_window at its last frame) under the same generator state; its state
    observation starts at the twin's real one and follows the state transition under the action history (real
    actions before the branch, goal carried), and the reward head sees it."""
    real = gym.make(REAL, obs_mode="latent", model=str(tiny_model_path))
    dream = gym.make(DREAM, obs_mode="latent", model=str(tiny_model_path))
    rng = np.random.default_rng(1)
    past_actions = rng.uniform(-1, 1, (3, 4)).astype(np.float32)
    obs, _ = real.reset(seed=2)
    latents = [obs]
    for action in past_actions:
        obs, real_reward, *_ = real.step(action)
        latents.append(obs)
    dream.reset(seed=5, options={"from_real": real})
    model, cfg = dream.unwrapped.model, dream.unwrapped.model.config.dit
    generator = torch.Generator()
    generator.set_state(dream.unwrapped._batch.generators[0].get_state())
    actions = rng.uniform(-1, 1, (4, 4)).astype(np.float32)
    steps = [dream.step(action) for action in actions]

    context, past = context_window(
        torch.from_numpy(np.stack(latents)), torch.from_numpy(past_actions), 3, cfg.context_frames, cfg.action_history
    )
    anchors, future = real.unwrapped.anchors, torch.from_numpy(actions)[None]
    A = cfg.action_history
    taken = torch.from_numpy(np.concatenate([past_actions, actions]))  # a_0 .. a_6; the dream starts at frame 3
    histories = torch.stack([taken[3 + k - A + 1 : 3 + k + 1] for k in range(len(actions))])[None]  # [1, 4, A, D]
    with torch.no_grad():
        start = torch.from_numpy(real.unwrapped.last_state).float()[None]  # [1, 39]
        predicted, states = model.rollout(context[None], future, past[None], anchors, generator, obs=start)
        np.testing.assert_allclose(states.numpy(), model.transition.rollout(start, histories).numpy(), atol=1e-6)
        dream_rewards = torch.tensor([s[1] for s in steps], dtype=torch.float32)
        previous = torch.cat([torch.tensor([real_reward], dtype=torch.float32), dream_rewards[:-1]])[None]
        out = model.reward(torch.cat([context[None, -1:], predicted], dim=1), future, previous, anchors,
                           observation=torch.cat([start[:, None], states], dim=1))
    np.testing.assert_allclose(np.stack([s[4]["state"] for s in steps]), states[0].numpy(), atol=1e-5)
    assert all((s[4]["state"][GOAL] == real.unwrapped.last_state[GOAL]).all() for s in steps)
    np.testing.assert_allclose(np.stack([s[0] for s in steps]), predicted[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(dream_rewards.numpy(), out.reward[0].numpy(), rtol=1e-5, atol=1e-5)
    assert [s[4]["success"] for s in steps] == (out.success_logit[0] > 0).tolist()
    real.close()


@pytest.mark.slow
def test_state_dream_that_nobody_renders_draws_no_frames_and_steps_the_same(tiny_model_path: Path) -> None:
    """A state dream of a model whose transition and reward head read no frame skips drawing frames unless it
    renders: its observations, rewards, successes and truncations are exactly those of the same dream drawing them;
    its frames are refused, naming how to get them; a latent dream draws them."""
    plain = gym.make(DREAM, obs_mode="state", model=str(tiny_model_path))
    shown = gym.make(DREAM, obs_mode="state", model=str(tiny_model_path), render_mode="rgb_array")
    assert not plain.unwrapped._batch.draw_frames and shown.unwrapped._batch.draw_frames
    np.testing.assert_array_equal(plain.reset(seed=3)[0], shown.reset(seed=3)[0])
    rng = np.random.default_rng(0)
    for _ in range(9):  # past the 8-step episode: the truncation too
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        (a, ra, ta, ua, ia), (b, rb, tb, ub, ib) = plain.step(action), shown.step(action)
        np.testing.assert_array_equal(a, b)
        assert (ra, ta, ua, ia["success"]) == (rb, tb, ub, ib["success"])
        if ua:
            break
    assert ua, "the episode did not end"
    with pytest.raises(RuntimeError, match="draw no frames .* render_mode='rgb_array'"):
        plain.unwrapped._batch.frames()
    latent = gym.make(DREAM, obs_mode="latent", model=str(tiny_model_path))
    assert latent.unwrapped._batch.draw_frames
    for env in (plain, shown, latent):
        env.close()


@pytest.mark.parametrize("obs_mode", ["state", ("rgb", "state"), ["latent", "state"]])
@pytest.mark.slow
def test_state_and_dict_observations_share_spaces_and_pass_the_checker(tiny_model_path: Path, obs_mode) -> None:
    """``state`` is Box(39,) float64 in dream and real twin alike, a tuple of modes a Dict with one key per mode;
    both envs pass Gymnasium's checker, and the state observation is the twin's MetaWorld one at a branch."""
    kw = {"task": "reach-v3", "obs_mode": obs_mode, "model": str(tiny_model_path)}
    dream = gym.make(DREAM, start="bank", **kw).unwrapped
    real = gym.make(REAL, **kw).unwrapped
    state_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)
    if obs_mode == "state":
        assert dream.observation_space == state_space
    else:
        assert isinstance(dream.observation_space, gym.spaces.Dict)
        assert sorted(dream.observation_space.spaces) == sorted(obs_mode)
        assert dream.observation_space["state"] == state_space
    assert dream.observation_space == real.observation_space
    check_env(dream, skip_render_check=True)
    check_env(real, skip_render_check=True)
    real_obs, info = real.reset(seed=3)
    obs, dream_info = dream.reset(seed=0, options={"from_real": real})
    state = obs if obs_mode == "state" else obs["state"]
    np.testing.assert_array_equal(state, info["state"])
    np.testing.assert_array_equal(dream_info["state"], info["state"])
    np.testing.assert_array_equal(real_obs if obs_mode == "state" else real_obs["state"], info["state"])
    real.close()


def test_vector_dict_observations_batch_and_final_obs_holds_dicts(tiny_model_path: Path) -> None:
    """The vector env's Dict observations are dicts of batched arrays in batch_space of the single space;
    ``info["state"]`` holds every env's state, and at an autoreset, as in Gymnasium's SAME_STEP vector envs,
    ``info["final_obs"]`` per-env dicts, ``info["final_info"]`` the last step's state and success, and the top
    level the reset's state (no success)."""
    envs = DreamVectorEnv(2, obs_mode=("latent", "state"), model=str(tiny_model_path), start="bank")
    assert envs.observation_space == gym.vector.utils.batch_space(envs.single_observation_space, 2)
    obs, info = envs.reset(seed=0)
    assert obs in envs.observation_space and obs["state"].shape == (2, OBS_DIM)
    np.testing.assert_array_equal(info["state"], obs["state"])
    goal = obs["state"][:, GOAL].copy()
    for _ in range(envs._batch.horizon):
        obs, _, _, truncated, info = envs.step(np.zeros((2, 4), np.float32))
        np.testing.assert_array_equal(info["state"], obs["state"])  # at the autoreset too: the new start's
        if not truncated.any():
            np.testing.assert_array_equal(info["state"][:, GOAL], goal)
            assert "final_info" not in info and info["_success"].all()
    assert truncated.all() and isinstance(info["final_obs"][0], dict)
    assert info["final_obs"][1] in envs.single_observation_space
    final = info["final_info"]
    assert info["_final_info"].all() and final["_state"].all() and final["_success"].all()
    np.testing.assert_array_equal(info["final_obs"][1]["state"], final["state"][1])  # the last step's state
    np.testing.assert_array_equal(final["state"][:, GOAL], goal)
    assert final["success"].shape == (2,) and not info["_success"].any()
    assert obs in envs.observation_space


def test_dream_state_follows_the_transition_and_keeps_the_real_goal(tiny_model_path: Path) -> None:
    """In a state dream of a model with a state transition, each step's state (observation and ``info["state"]``)
    is the transition of the last one under the action history (zero actions before the start); the goal stays
    exactly the real layout's, and the hand moves."""
    env = gym.make(DREAM, obs_mode="state", model=str(tiny_model_path))
    obs, info = env.reset(seed=1)
    real_goal = env.unwrapped._starts.env.last_state[GOAL].copy()
    np.testing.assert_array_equal(obs[GOAL], real_goal)
    model, cfg = env.unwrapped.model, env.unwrapped.model.config.dit
    assert model.transition is not None
    taken = [np.zeros(cfg.action_dim, np.float32)] * (cfg.action_history - 1)
    start, rng = obs.copy(), np.random.default_rng(0)
    for _ in range(4):
        taken.append(rng.uniform(-1, 1, cfg.action_dim).astype(np.float32))
        nxt, _, _, _, info = env.step(taken[-1])
        history = torch.from_numpy(np.stack(taken[-cfg.action_history :]))[None]
        with torch.no_grad():
            expected = model.transition(torch.from_numpy(obs)[None], history)[0].numpy()
        np.testing.assert_allclose(nxt, expected, atol=1e-6)
        np.testing.assert_array_equal(info["state"], nxt)
        np.testing.assert_array_equal(nxt[GOAL], real_goal)
        obs = nxt
    assert np.linalg.norm(obs[HAND] - start[HAND]) > 1e-3  # metres
    env.close()


def test_start_real_draws_layouts_from_the_seed(tiny_model_path: Path) -> None:
    """start="real" (the default) branches each reset from a fresh real layout: the same seed gives the same
    goal, other seeds other goals, and the dream's state (goal included) is the hidden twin's real one."""
    env = gym.make(DREAM, obs_mode="state", model=str(tiny_model_path))
    assert env.unwrapped.start == "real"
    goals = []
    for seed in (0, 0, 1, 2):
        obs, info = env.reset(seed=seed)
        twin = env.unwrapped._starts.env
        np.testing.assert_array_equal(obs, twin.last_state)
        np.testing.assert_array_equal(info["state"], twin.last_state)
        goals.append(obs[GOAL])
    np.testing.assert_array_equal(goals[0], goals[1])
    assert not np.allclose(goals[0], goals[2]) and not np.allclose(goals[2], goals[3])
    bank = gym.make(DREAM, obs_mode="state", model=str(tiny_model_path), start="bank")
    assert any(np.array_equal(bank.reset(seed=0)[0], o) for o in bank.unwrapped.model.bank_obs.double().numpy())
    env.close()
    assert env.unwrapped._starts.env is None  # close() closes the hidden twin
    with pytest.raises(ValueError, match=r"start must be one of \('real', 'bank'\), got 'bnak'"):
        gym.make(DREAM, model=str(tiny_model_path), start="bnak")


def test_vector_start_real_matches_single_envs(tiny_model_path: Path) -> None:
    """With start="real" env i of a vector env reset with seed s_i starts on the layout a single env reset with
    s_i starts on (one hidden twin serving the envs in turn)."""
    envs = gym.make_vec(DREAM, num_envs=2, obs_mode="state", model=str(tiny_model_path))
    obs, _ = envs.reset(seed=[5, 6])
    for i, seed in enumerate((5, 6)):
        np.testing.assert_array_equal(obs[i], gym.make(DREAM, obs_mode="state", model=str(tiny_model_path))
                                      .reset(seed=seed)[0])
    assert not np.allclose(obs[0][GOAL], obs[1][GOAL])
    envs.close()


def test_vector_env_resets_chosen_envs_only(tiny_model_path: Path) -> None:
    """``options={"envs": [...]}`` resets only those envs (from real twins or as ``start`` says); the others go on
    with their dreams; bad indices and a subset before the first reset raise."""
    model = str(tiny_model_path)
    envs = DreamVectorEnv(3, obs_mode=("latent", "state"), model=model, start="bank")
    with pytest.raises(ValueError, match="the first reset starts every env"):
        envs.reset(seed=0, options={"envs": [1]})
    envs.reset(seed=0)
    action = np.full((3, 4), 0.3, np.float32)
    before, *_ = envs.step(action)
    real = gym.make(REAL, obs_mode=("latent", "state"), model=model)
    real_obs, _ = real.reset(seed=4)
    obs, info = envs.reset(options={"envs": [1], "from_real": real})
    np.testing.assert_allclose(obs["latent"][1], real_obs["latent"], atol=1e-5)
    np.testing.assert_array_equal(obs["state"][1], real_obs["state"])
    for key in obs:
        np.testing.assert_array_equal(obs[key][[0, 2]], before[key][[0, 2]])
    assert envs._batch.steps.tolist() == [1, 0, 1]
    kept = obs
    obs, _ = envs.reset(seed=[None, None, 7], options={"envs": [2]})  # from the bank; only env 2's seed is used
    for key in obs:
        np.testing.assert_array_equal(obs[key][:2], kept[key][:2])
    assert any(np.array_equal(obs["state"][2], o) for o in envs.model.bank_obs.double().numpy())
    for bad in ([3], [0, 0], [], "1"):
        with pytest.raises(ValueError, match=r"envs must be distinct env indices in \[0, 3\)"):
            envs.reset(options={"envs": bad})
    with pytest.raises(ValueError, match=r"from_real holds 2 envs; pass one, or one per reset env \(1\)"):
        envs.reset(options={"envs": [0], "from_real": [real, real]})
    real.close()


def test_state_is_refused_for_a_model_without_state_head(stateless_model_path: Path) -> None:
    """A model without a state head (trained with no state stage, as checkpoints before state heads were) refuses
    ``state`` naming its model, and still runs its other modes from both starts (the real twin gives MetaWorld's
    own state)."""
    path = stateless_model_path
    with pytest.raises(ValueError, match=re.escape(f"the model '{path}' has no state head (trained before state "
                                                   "heads existed, or with --state-stage.steps 0)")):
        gym.make(DREAM, task="reach-v3", model=str(path), obs_mode=("latent", "state"))
    for start in STARTS:
        env = gym.make(DREAM, task="reach-v3", model=str(path), obs_mode="latent", start=start)
        obs, info = env.reset(seed=0)
        assert "state" not in info and obs.shape == env.observation_space.shape
        env.close()
    real = gym.make(REAL, task="reach-v3", model=str(path), obs_mode="state")
    assert real.reset(seed=0)[0].shape == (OBS_DIM,)
    real.close()


def count_renders(twin: gym.Env) -> list[int]:
    """A list that grows by one for every camera the twin's renderer draws from now on."""
    renderer, calls = twin.unwrapped.real._renderer, []
    draw = renderer.render

    def render(data: Any, cam_ids: list[int], segmentation: bool = False) -> Any:
        calls.extend(cam_ids)
        return draw(data, cam_ids, segmentation)

    renderer.render = render
    return calls


@pytest.mark.slow
def test_real_twin_renders_only_what_is_asked_and_branches_as_from_every_steps_captures(
        tiny_model_path: Path) -> None:
    """A state twin renders nothing while it steps; asked for a branch it captures its context frames and its first
    (the anchors') once each, and gives bit for bit the context latents, anchors, start frame, past actions and
    dream that the captures taken at every step give (at the reset, within the context and past it). An rgb twin
    renders the policy camera alone per step, its observation and render the policy view of the step's capture."""
    path = str(tiny_model_path)
    twin = gym.make(REAL, obs_mode="state", model=path)
    inner = twin.unwrapped
    cfg = inner.model.config.dit
    T, A = cfg.context_frames, cfg.action_history
    pipeline = FramePipeline(inner.model)
    calls = count_renders(twin)
    actions = np.random.default_rng(2).uniform(-1, 1, (T + 3, 4)).astype(np.float32)
    twin.reset(seed=4)
    captures = [inner.real.capture()]  # what a twin that captured at every step saw
    branched_at, captured = [], set()
    for t in range(len(actions) + 1):
        if t in (0, 1, T + 3):
            rendered = len(calls)
            moments = Moments.of_twins([inner])
            needed = {0, *range(max(0, t - T + 1), t + 1)} - captured  # frames of an earlier branch are kept
            assert len(calls) - rendered == len(needed) * len(inner.real.config.cameras)
            Moments.of_twins([inner])
            assert len(calls) - rendered == len(needed) * len(inner.real.config.cameras)  # each frame once
            captured |= needed
            foregrounds = [pipeline.foreground(frame) for frame in captures]
            anchors = pipeline.anchors(foregrounds[0])
            index, past = context_window(torch.arange(t + 1), torch.from_numpy(actions[:t]).reshape(t, 4), t, T, A)
            context = pipeline.latents([foregrounds[i] for i in index.tolist()], anchors)
            torch.testing.assert_close(moments.context[0], context, rtol=0, atol=0)
            torch.testing.assert_close(moments.anchors, anchors, rtol=0, atol=0)
            torch.testing.assert_close(moments.past_actions[0], past, rtol=0, atol=0)
            np.testing.assert_array_equal(moments.rgb[0].numpy(), captures[-1].rgb[0])
            np.testing.assert_array_equal(inner.last_frame.depth, captures[-1].depth)
            eager = Moments(past_actions=past[None], previous_reward=moments.previous_reward, obs=moments.obs,
                            context=context[None], anchors=anchors, rgb=captures[-1].rgb[:1])
            dreams = [DreamVectorEnv(1, obs_mode=("latent", "state"), model=path, start="bank") for _ in "ab"]
            for dream in dreams:
                dream.reset(seed=0)
            starts = dreams[0].reset(seed=7, options={"from_real": twin}), dreams[1].reset(
                seed=7, options={"from_moments": eager})
            steps = [dream.step(np.full((1, 4), 0.3, np.float32)) for dream in dreams]
            for (a, _), (b, _) in [starts, [s[:1] + (None,) for s in steps]]:
                for key in a:
                    np.testing.assert_array_equal(a[key], b[key])
            for dream in dreams:
                dream.close()
            branched_at.append(t)
        if t < len(actions):
            rendered = len(calls)
            twin.step(actions[t])
            assert len(calls) == rendered  # a state step renders nothing
            captures.append(inner.real.capture())
    assert branched_at == [0, 1, T + 3]
    twin.close()

    rgb = gym.make(REAL, obs_mode="rgb", render_mode="rgb_array", model=path)
    calls = count_renders(rgb)
    obs, _ = rgb.reset(seed=4)
    for action in actions[:3]:
        frame = rgb.unwrapped.real.capture()
        np.testing.assert_array_equal(obs, frame.rgb[0])
        np.testing.assert_array_equal(rgb.render(), frame.rgb[0])
        del calls[:]
        obs, *_ = rgb.step(action)
        assert calls == [rgb.unwrapped.real._cam_ids[0]]  # the policy camera, once
    rgb.close()


def test_real_env_without_capture_steps_exactly_as_a_capturing_one(tiny_model_path: Path) -> None:
    """``capture=False`` gives the very observations, rewards, flags and infos of a capturing real twin for the same
    seeds and actions, through the end of an episode and the next reset, without rendering a frame."""
    bare = gym.make(REAL, obs_mode="state", capture=False, model=str(tiny_model_path))
    full = gym.make(REAL, obs_mode="state", model=str(tiny_model_path))
    horizon = full.unwrapped.model.config.protocol["max_episode_steps"]
    actions = np.random.default_rng(3).uniform(-1, 1, (horizon + 3, 4)).astype(np.float32)
    results = []
    for env in (bare, full):
        rollout = [env.reset(seed=5)]
        for t, action in enumerate(actions):
            if t == horizon:  # the episode has ended
                rollout.append(env.reset(seed=6))
            rollout.append(env.step(action))
        results.append(rollout)
    assert results[0][horizon][3] and not results[0][horizon - 1][3]  # truncated at the horizon
    for got, want in zip(*results):
        assert len(got) == len(want)
        for a, b in zip(got, want):
            if isinstance(b, dict):
                assert a.keys() == b.keys()
                for key in b:
                    np.testing.assert_array_equal(a[key], b[key], err_msg=key)
            else:
                np.testing.assert_array_equal(a, b)
    assert bare.unwrapped.last_frame is None and bare.unwrapped.anchors is None
    assert full.unwrapped.last_frame is not None
    bare.close()
    full.close()


@pytest.mark.parametrize(
    "kw", [{"obs_mode": "rgb"}, {"obs_mode": ("latent", "state")}, {"obs_mode": "state", "render_mode": "rgb_array"}]
)
def test_real_env_without_capture_refuses_frame_observations_and_rendering(tiny_model_path: Path, kw: dict) -> None:
    """``capture=False`` with an observation or render mode that needs the frames raises a ValueError."""
    with pytest.raises(ValueError, match="capture=False needs obs_modes of .* and no render_mode"):
        RealEnv(model=str(tiny_model_path), capture=False, **kw)


def test_real_env_without_capture_branches_only_dreams_that_draw_no_frames(tiny_model_path: Path) -> None:
    """A real twin without capture holds no frames: its context latents raise a RuntimeError and dreams that draw
    frames (single or vector) refuse it as ``from_real`` with a ValueError. A state dream that draws none branches
    from it exactly as from a capturing twin of the same layout and actions, and its hidden twin captures nothing."""
    path = str(tiny_model_path)
    bare = gym.make(REAL, obs_mode="state", capture=False, model=path)
    full = gym.make(REAL, obs_mode="state", model=path)
    for twin in (bare, full):
        twin.reset(seed=0)
        for action in (np.full(4, 0.5, np.float32), np.full(4, -0.3, np.float32)):
            twin.step(action)
    with pytest.raises(RuntimeError, match="capture=False: it holds no frames to branch from"):
        bare.unwrapped.context_latents()
    torch.testing.assert_close(bare.unwrapped.past_actions(), full.unwrapped.past_actions())
    drawing = [gym.make(DREAM, obs_mode="state", model=path, render_mode="rgb_array"),
               DreamVectorEnv(2, obs_mode="latent", model=path)]
    for env in drawing:
        with pytest.raises(ValueError, match="from_real was made with capture=False"):
            env.reset(seed=0, options={"from_real": bare})
    dreams = [gym.make(DREAM, obs_mode="state", model=path) for _ in range(2)]
    starts = [dream.reset(seed=1, options={"from_real": twin}) for dream, twin in zip(dreams, (bare, full))]
    np.testing.assert_array_equal(starts[0][0], starts[1][0])
    np.testing.assert_array_equal(starts[0][0], bare.unwrapped.last_state)
    action = np.array([0.2, -0.1, 0.4, 0.0], np.float32)
    (a, ra, *_), (b, rb, *_) = (dream.step(action) for dream in dreams)
    np.testing.assert_array_equal(a, b)
    assert ra == rb
    vector = DreamVectorEnv(2, obs_mode="state", model=path)
    vector.reset(seed=0)
    hidden = vector._starts.env
    assert not hidden.capture and hidden.last_frame is None  # the fresh layouts came from the bare simulator
    vector.reset(seed=0, options={"from_real": bare, "envs": [1]})
    np.testing.assert_array_equal(vector._batch.state(np.array([1]))[0], bare.unwrapped.last_state)
    for env in (bare, full, *drawing, *dreams, vector):
        env.close()


@pytest.mark.slow
def test_vector_env_branches_from_recorded_moments(tiny_model_path: Path) -> None:
    """``from_moments`` starts the chosen envs from recorded real moments: a twin's moment recorded earlier gives
    what ``from_real`` gave (latents and state, a drawing dream), and a state dream that draws no frames starts
    from bare states, past actions and rewards (as an agent's replay buffer holds them), then steps exactly as
    the same dream branched from the live twin at that moment."""
    path = str(tiny_model_path)
    real = gym.make(REAL, obs_mode=("latent", "state"), model=path)
    real.reset(seed=4)
    real.step(np.full(4, 0.4, np.float32))
    recorded = Moments.of_twins([real.unwrapped])
    drawing = [DreamVectorEnv(2, obs_mode=("latent", "state"), model=path, start="bank") for _ in range(2)]
    for env in drawing:
        env.reset(seed=0)
    (a, _), (b, _) = drawing[0].reset(options={"envs": [1], "from_real": real}), drawing[1].reset(
        options={"envs": [1], "from_moments": recorded})
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])

    bare = gym.make(REAL, obs_mode="state", capture=False, model=path)
    obs, _ = bare.reset(seed=9)
    rng = np.random.default_rng(1)
    states, actions, rewards = [obs], [], []
    for _ in range(3):
        actions.append(rng.uniform(-1, 1, 4).astype(np.float32))
        obs, reward, *_ = bare.step(actions[-1])
        states.append(obs)
        rewards.append(reward)
    A = bare.unwrapped.model.config.dit.action_history
    moments = Moments(past_actions=np.stack(actions[-(A - 1):])[None], previous_reward=np.array(rewards[-1:]),
                      obs=states[-1][None])
    live, replayed = (DreamVectorEnv(2, obs_mode="state", model=path, start="bank") for _ in range(2))
    for env in (live, replayed):
        env.reset(seed=3)
    kept = replayed.step(np.zeros((2, 4), np.float32))[0]
    live.reset(seed=[None, 5], options={"envs": [1], "from_real": bare})
    start, _ = replayed.reset(seed=[None, 5], options={"envs": [1], "from_moments": moments})
    np.testing.assert_array_equal(start[1], states[-1])
    np.testing.assert_array_equal(start[0], kept[0])  # env 0 dreams on
    action = rng.uniform(-1, 1, (2, 4)).astype(np.float32)
    (o1, r1, *_), (o2, r2, *_) = live.step(action), replayed.step(action)
    np.testing.assert_array_equal(o1[1], o2[1])
    assert r1[1] == r2[1]
    for env in (real, bare, *drawing, live, replayed):
        env.close()


def test_moments_that_do_not_fit_are_refused(tiny_model_path: Path) -> None:
    """Moments that miss a field the dreams read, hold another count or shape, NaN, a non-uint8 frame, or come
    beside ``from_real`` or as another type raise a ValueError naming the problem."""
    path = str(tiny_model_path)
    state = DreamVectorEnv(2, obs_mode="state", model=path, start="bank")
    drawing = DreamVectorEnv(2, obs_mode="latent", model=path, start="bank")
    for env in (state, drawing):
        env.reset(seed=0)
    good = dict(past_actions=np.zeros((2, 1, 4), np.float32), previous_reward=np.zeros(2), obs=np.zeros((2, OBS_DIM)))
    cases = [
        (state, {k: v for k, v in good.items() if k != "obs"}, r"moments need obs \[2, 39\]: the model has a state"),
        (state, {**good, "past_actions": np.zeros((1, 1, 4))}, r"past_actions has shape \[1, 1, 4\]; need \[2, 1, 4\]"),
        (state, {**good, "obs": np.full((2, OBS_DIM), np.nan)}, "obs holds NaN or inf"),
        (drawing, good, r"moments need context \[2, .*\]: these dreams draw frames"),
    ]
    for env, fields, message in cases:
        with pytest.raises(ValueError, match=message):
            env.reset(options={"from_moments": Moments(**fields)})
    real = gym.make(REAL, obs_mode="latent", model=path)
    real.reset(seed=0)
    frames = Moments.of_twins([real.unwrapped] * 2)
    with pytest.raises(ValueError, match="rgb must be uint8"):
        drawing.reset(options={"from_moments": Moments(**{**frames.__dict__, "rgb": frames.rgb.float()})})
    with pytest.raises(ValueError, match="from_real or from_moments, not both"):
        drawing.reset(options={"from_moments": frames, "from_real": real})
    with pytest.raises(ValueError, match="from_moments must be a gwm_gym.envs.moments.Moments, got dict"):
        state.reset(options={"from_moments": good})
    drawing.reset(options={"from_moments": frames})  # the same moments, whole, are taken
    for env in (state, drawing, real):
        env.close()
