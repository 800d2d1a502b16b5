"""Tests for the model-based loop (gwm_gym.agents.mbpo), its curves, model fine-tuning and the run files."""

from __future__ import annotations

import copy
import csv
import json
import resource
import signal
import sys
from dataclasses import fields, replace
from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch
import tyro
from conftest import signalled, tensorboard_scalars
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback

import gwm_gym
from gwm_gym.agents.critics import NormedCriticPolicy
from gwm_gym.agents.curves import CurvesArgs, load_curve
from gwm_gym.agents.curves import run as run_curves
from gwm_gym.agents.imagination import MixedDictReplayBuffer, MixedReplayBuffer
from gwm_gym.agents.mbpo import Loop, MBPOConfig, TimedSAC, run_mbpo
from gwm_gym.agents.mbpo_evaluation import PROGRESS_FILE, write_csv
from gwm_gym.agents.mbpo_state import AGENT_FILE, EPISODES_DIR, LATEST_FILE, LOOP_FILE, REPLAY_FILE, RUN_FILE
from gwm_gym.agents.real_episodes import RealEpisodes, episode_seed
from gwm_gym.agents.sac_config import SACConfig
from gwm_gym.cli import main
from gwm_gym.data import BehaviourRun, load_run, load_runs, save_run
from gwm_gym.data.runs import run_path
from gwm_gym.envs import DREAM_ID
from gwm_gym.envs.real import RealEnv
from gwm_gym.finetune import STATE_FILE as FINETUNE_STATE
from gwm_gym.finetune import FinetuneConfig, ModelUpdater, UpdateConfig, finetune, frame_windows, validation
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.train_state import STATE_VERSION, load_state
from gwm_gym.training.batches import StateRun

HORIZON = 8  # steps per episode of the tiny model (tests/conftest.py)


def tiny_run(model: Path, out: Path, **kw) -> MBPOConfig:
    """A loop of a few seconds: 8-step episodes, 4 rollouts of 3 steps, evaluations every 2 episodes; ``kw`` may name
    SAC settings (``batch_size``, ...) too."""
    sac = {f.name: kw.pop(f.name) for f in fields(SACConfig) if f.name in kw}
    settings = dict(task="reach-v3", model=str(model), total_steps=32, seed_steps=8, rollouts=4, rollout_horizon=3,
                    eval_every=16, eval_episodes=2, out=out, progress=False, seed_model_steps=4,
                    model_update=UpdateConfig(batch=4, horizon=2, window=4), cut_margin=1e3)
    return MBPOConfig(**{**settings, **kw}, sac=SACConfig(**{"batch_size": 16, **sac}))


def real_runs(model: Path, episodes: int, seed: int = 0) -> list[BehaviourRun]:
    """Random real state episodes of the tiny model's task."""
    env = RealEnv("reach-v3", obs_mode="state", model=str(model), capture=False)
    env.action_space.seed(seed)
    runs = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        states, actions, rewards, successes = [obs], [], [], []
        done = False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, info = env.step(action)
            states.append(obs), actions.append(action), rewards.append(reward), successes.append(info["success"])
            done = terminated or truncated
        runs.append(BehaviourRun(seed + k, np.zeros(3), np.stack(states), np.stack(actions).astype(np.float32),
                                 np.asarray(rewards, np.float32), np.asarray(successes), np.zeros(len(actions),
                                                                                                    np.int8)))
    env.close()
    return runs


def test_mixed_buffer_batches_hold_the_real_share() -> None:
    space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    actions = gym.spaces.Box(-1, 1, (2,), np.float32)
    buffer = MixedReplayBuffer(100, space, actions, device="cpu", real_ratio=0.25, imagined_size=50)
    for _ in range(20):
        buffer.add(np.ones((1, 3)), np.ones((1, 3)), np.zeros((1, 2)), np.ones(1), np.zeros(1), [{}])
    assert (buffer.sample(40).observations == 1).all()  # nothing imagined yet: all real
    for _ in range(20):
        buffer.imagined.add(-np.ones((1, 3)), -np.ones((1, 3)), np.zeros((1, 2)), -np.ones(1), np.zeros(1), [{}])
    batch = buffer.sample(40)
    assert batch.observations.shape == (40, 3) and batch.rewards.shape == (40, 1)
    assert int((batch.observations[:, 0] == 1).sum()) == 10 and int((batch.rewards == -1).sum()) == 30
    buffer.real_ratio = 1.0
    assert (buffer.sample(16).rewards == 1).all()
    buffer.real_ratio = 0.0
    assert (buffer.sample(16).rewards == -1).all()


def test_mixed_dict_buffer_batches_join_each_key() -> None:
    space = gym.spaces.Dict({"latent": gym.spaces.Box(-np.inf, np.inf, (2, 3), np.float32),
                             "proprio": gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)})
    actions = gym.spaces.Box(-1, 1, (2,), np.float32)
    buffer = MixedDictReplayBuffer(100, space, actions, device="cpu", real_ratio=0.25, imagined_size=50)
    assert isinstance(buffer.imagined, DictReplayBuffer)

    def obs(value: float) -> dict:
        return {"latent": np.full((1, 2, 3), value, np.float32), "proprio": np.full((1, 4), value)}

    for _ in range(20):
        buffer.add(obs(1), obs(1), np.zeros((1, 2)), np.ones(1), np.zeros(1), [{}])
        buffer.imagined.add(obs(-1), obs(-1), np.zeros((1, 2)), -np.ones(1), np.zeros(1), [{}])
    batch = buffer.sample(40)
    assert batch.observations["latent"].shape == (40, 2, 3) and batch.next_observations["proprio"].shape == (40, 4)
    assert int((batch.observations["proprio"][:, 0] == 1).sum()) == 10 == int((batch.rewards == 1).sum())
    torch.testing.assert_close(batch.observations["latent"][:, 0, 0].double(), batch.observations["proprio"][:, 0])


def test_run_files_round_trip_and_name_what_is_wrong(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    run = BehaviourRun(7, rng.normal(size=6), rng.normal(size=(5, 39)), rng.uniform(-1, 1, (4, 4)).astype(np.float32),
                       rng.normal(size=4).astype(np.float32), np.array([0, 0, 1, 1], bool), np.full(4, 3, np.int8))
    save_run(tmp_path, "reach-v3", 3, run)
    save_run(tmp_path, "reach-v3", 1, replace(run, seed=8))
    loaded = load_runs(tmp_path, "reach-v3")
    assert [i for i, _ in loaded] == [1, 3] and loaded[1][1].seed == 7
    for name in ("obs", "action", "reward", "success", "behaviour", "layout"):
        np.testing.assert_array_equal(getattr(loaded[1][1], name), getattr(run, name))
    with pytest.raises(ValueError, match="obs must have shape"):
        replace(run, obs=run.obs[:-1])
    with pytest.raises(FileNotFoundError, match="no runs of push-v3"):
        load_runs(tmp_path, "push-v3")
    path = run_path(tmp_path, "reach-v3", 3)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="000003.npz"):
        load_run(path)


def test_model_updates_lower_the_loss_on_new_real_data(tiny_model_path: Path) -> None:
    model = gwm_gym.load(tiny_model_path)
    runs = [StateRun.of(r) for r in real_runs(tiny_model_path, 6, seed=100)]
    before = validation(model, runs)
    updater = ModelUpdater(model, UpdateConfig(lr=3e-3, batch=16, horizon=2, window=4), seed=0)
    updater.add(runs)
    losses = [updater.step() for _ in range(60)]
    after = validation(model, runs)
    assert after["val_hand_cm_h1"] < 0.8 * before["val_hand_cm_h1"]
    assert after["val_reward_mae"] < 0.8 * before["val_reward_mae"]
    assert np.mean([d["transition"] for d in losses[-10:]]) < np.mean([d["transition"] for d in losses[:10]])
    # the clamp range now holds every real state
    halves = torch.cat([r.obs[:, :36] for r in runs])
    assert (model.transition.low <= halves.amin(0)).all() and (model.transition.high >= halves.amax(0)).all()
    with pytest.raises(ValueError, match="no episodes"):
        ModelUpdater(model, UpdateConfig()).step()


def test_imagined_transitions_carry_the_dreams_predictions(tiny_model_path: Path, tmp_path: Path) -> None:
    config = tiny_run(tiny_model_path, tmp_path / "run")
    model = gwm_gym.load(tiny_model_path)
    loop = Loop(config, model, None)
    for run in real_runs(tiny_model_path, 3):
        loop.add_episode(run)
    assert sorted(p.name for p in (tmp_path / "run" / EPISODES_DIR / "reach-v3").iterdir()) == [
        "000000.npz", "000001.npz", "000002.npz"]
    real = RealEnv("reach-v3", obs_mode="state", model=model, capture=False)
    agent = TimedSAC("MlpPolicy", real, replay_buffer_class=MixedReplayBuffer, device="cpu", seed=0)
    imagination = loop.imagination
    imagination.dream = gym.make_vec(DREAM_ID, num_envs=config.rollouts, task="reach-v3", obs_mode="state",
                                     model=model, start="bank")
    rng_state = imagination.rng.bit_generator.state
    imagination.imagine(agent)
    buffer = agent.replay_buffer.imagined
    R, H = config.rollouts, config.rollout_horizon
    assert buffer.size() == R * H == imagination.imagined and imagination.cuts == 0
    # replay: the same moments and the buffer's actions through a fresh dream give the buffer's rewards and states
    imagination.rng.bit_generator.state = rng_state
    seeds = [int(s) for s in imagination.rng.integers(2**31, size=R)]
    moments = imagination.moments(R)
    assert moments.obs.shape == (R, 39) and moments.past_actions.shape == (R, 1, 4)
    dream = gym.make_vec(DREAM_ID, num_envs=R, task="reach-v3", obs_mode="state", model=model, start="bank")
    obs, _ = dream.reset(seed=seeds, options={"from_moments": moments})
    for h in range(H):
        rows = slice(h * R, (h + 1) * R)  # step h of every rollout, in env order
        np.testing.assert_allclose(buffer.observations[rows, 0], obs, atol=1e-6)
        obs, reward, _, _, info = dream.step(buffer.actions[rows, 0])
        np.testing.assert_allclose(buffer.next_observations[rows, 0], obs, atol=1e-6)
        np.testing.assert_allclose(buffer.rewards[rows, 0], reward + config.success_bonus * info["success"],
                                   rtol=1e-5, atol=1e-5)
        assert not buffer.dones[rows].any()
    for env in (dream, imagination.dream, real):
        env.close()


@pytest.mark.slow
def test_a_tiny_run_fills_both_buffers_writes_its_curve_and_resumes_as_the_same_run(
        tiny_model_path: Path, tmp_path: Path) -> None:
    whole = run_mbpo(tiny_run(tiny_model_path, tmp_path / "whole", tensorboard_log=str(tmp_path / "tensorboard")))
    assert [r["real_steps"] for r in whole["rows"]] == [0, 16, 32]
    scalars = tensorboard_scalars(tmp_path / "tensorboard" / "SAC_0")  # SB3 logs every 4 episodes of 8 steps
    assert scalars["rollout/ep_len_mean"] == [(32, HORIZON)] and "train/actor_loss" in scalars
    assert whole["rows"][-1]["imagined"] == 3 * 4 * 3  # 3 episodes ended after the seed steps, 4 x 3 each
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux; the loop ran in this process
    assert all(100 < r["rss_mb"] <= peak_mb for r in whole["rows"])

    class Interrupt(BaseCallback):
        def _on_step(self) -> bool:
            if self.model.num_timesteps == 20:
                raise KeyboardInterrupt
            return True

    config = tiny_run(tiny_model_path, tmp_path / "cut")
    with pytest.raises(KeyboardInterrupt):
        run_mbpo(config, callback=Interrupt())
    assert json.loads((tmp_path / "cut" / LATEST_FILE).read_text())["real_steps"] == 16
    resumed = run_mbpo(config)
    varying = ("rss_mb", "wall_s", "real_s", "agent_s", "imagination_s", "model_s", "eval_s")  # process to process
    rows = [{k: v for k, v in r.items() if k not in varying} for r in resumed["rows"]]
    np.testing.assert_equal(rows[:2], [{k: v for k, v in r.items() if k not in varying} for r in whole["rows"][:2]])
    assert [r["real_steps"] for r in rows] == [0, 16, 32] and rows[-1]["imagined"] == 36
    checkpoint = tmp_path / "cut" / json.loads((tmp_path / "cut" / LATEST_FILE).read_text())["checkpoint"]
    agent = TimedSAC.load(checkpoint / AGENT_FILE, device="cpu")
    agent.load_replay_buffer(checkpoint / REPLAY_FILE)
    buffer = agent.replay_buffer
    assert isinstance(buffer, MixedReplayBuffer) and buffer.size() == 32 and buffer.imagined.size() == 36
    assert buffer.observations.shape[1:] == (1, 39) and buffer.imagined.observations.shape[1:] == (1, 39)
    assert len(load_runs(tmp_path / "cut" / EPISODES_DIR, "reach-v3")) == 4
    assert len(list((tmp_path / "cut").glob("checkpoint-*"))) == 1
    # the model was updated and saved with the checkpoint
    saved = gwm_gym.load(checkpoint / "model")
    assert saved.weights_sha256 != gwm_gym.load(tiny_model_path).weights_sha256
    # a run with other settings in the same out is refused, by name
    with pytest.raises(ValueError, match="rollouts"):
        run_mbpo(replace(config, rollouts=5))
    # extending: a larger total continues from the last checkpoint
    longer = run_mbpo(replace(config, total_steps=48))
    assert [r["real_steps"] for r in longer["rows"]] == [0, 16, 32, 48]
    assert longer["rows"][-1]["imagined"] == 5 * 4 * 3  # as a run of 48 from the start: the episode ending at 32 too
    # a run.json written before some settings existed (top level and nested) resumes with them at their defaults
    saved = json.loads((tmp_path / "cut" / RUN_FILE).read_text())
    assert saved["batch_size"] == 16 and "sac" not in saved  # SAC's settings at the top level, as runs always had them
    del saved["ensemble"], saved["model_update"]["dynamics_batch"]
    (tmp_path / "cut" / RUN_FILE).write_text(json.dumps(saved))
    assert len(run_mbpo(replace(config, total_steps=48))["rows"]) == 4
    with pytest.raises(ValueError, match="model_update.lr"):
        run_mbpo(replace(config, total_steps=48, model_update=replace(config.model_update, lr=1e-3)))
    # the curves of both runs, one method, as the loop wrote them (the statistics: tests/test_curves.py)
    table = run_curves(CurvesArgs(runs=(tmp_path / "whole", tmp_path / "cut"), out=tmp_path / "curves.png"))
    assert table["mbpo-pretrained"]["seeds"] == [0, 0] and table["mbpo-pretrained"]["last_step"] == [32, 48]
    assert table["mbpo-pretrained"]["final"]["step"] == 32  # the last step both runs evaluated
    assert iio.imread(tmp_path / "curves.png").ndim == 3
    assert load_curve(tmp_path / "cut").rows[-1]["real_steps"] == 48
    # at a common budget: the evaluations after it are dropped
    whole_and_cut = run_curves(CurvesArgs(runs=(tmp_path / "whole", tmp_path / "cut"), out=tmp_path / "early.png",
                                          until=16))
    assert whole_and_cut["mbpo-pretrained"]["last_step"] == [16, 16]
    assert (tmp_path / "early.csv").read_text().count("\n") == 3  # the header and steps 0 and 16
    assert (tmp_path / "cut" / PROGRESS_FILE).read_text().count("\n") == 5
    assert all(r["rss_mb"] > 100 for r in load_curve(tmp_path / "cut").rows)


@pytest.mark.slow
def test_a_checkpoint_whose_pickles_name_the_buffer_in_the_mbpo_module_resumes(tiny_model_path: Path, tmp_path: Path,
                                                                               monkeypatch) -> None:
    """The agent and replay buffer of checkpoints written before MixedReplayBuffer moved out of
    ``gwm_gym.agents.mbpo`` name it there; such a run resumes to the end."""
    config = tiny_run(tiny_model_path, tmp_path / "run", total_steps=16)
    with monkeypatch.context() as patch:
        patch.setattr(MixedReplayBuffer, "__module__", "gwm_gym.agents.mbpo")  # how pickle names the class
        run_mbpo(config)
    checkpoint = tmp_path / "run" / json.loads((tmp_path / "run" / LATEST_FILE).read_text())["checkpoint"]
    assert b"gwm_gym.agents.mbpo" in (checkpoint / REPLAY_FILE).read_bytes()
    resumed = run_mbpo(replace(config, total_steps=32))
    assert [r["real_steps"] for r in resumed["rows"]] == [0, 16, 32]
    assert resumed["rows"][2]["imagined"] > resumed["rows"][1]["imagined"]  # the resumed run dreams on


def test_a_progress_row_from_before_a_column_reads_nan_there(tmp_path: Path) -> None:
    """A row written before a column existed (a resumed older run's) gets NaN in it, as the curves read floats."""
    write_csv(tmp_path / PROGRESS_FILE, [{"real_steps": 0, "success_rate": 0.5}])
    row = next(csv.DictReader((tmp_path / PROGRESS_FILE).open()))
    assert row["real_steps"] == "0" and np.isnan(float(row["rss_mb"])) and np.isnan(float(row["wall_s"]))


@pytest.mark.slow
def test_a_signal_checkpoints_the_loop_at_the_next_episode_end_and_the_rerun_resumes_there(
        tiny_model_path: Path, tmp_path: Path) -> None:
    """SIGINT during `gwm-gym mbpo` checkpoints the loop at the next end of a real episode (without an evaluation), as
    the uninterrupted run holds it there, names the checkpoint and exits 130; the rerun resumes from it."""
    out = tmp_path / "cut"
    config = tiny_run(tiny_model_path, out, total_steps=4800, eval_every=48)
    argv = ["--task", "reach-v3", "--model", str(tiny_model_path), "--total-steps", "4800", "--seed-steps", "8",
            "--rollouts", "4", "--rollout-horizon", "3", "--batch-size", "16", "--eval-every", "48",
            "--eval-episodes", "2", "--out", str(out), "--no-progress", "--seed-model-steps", "4",
            "--model-update.batch", "4", "--model-update.horizon", "2", "--model-update.window", "4", "--cut-margin",
            "1000"]
    assert tyro.cli(MBPOConfig, args=argv) == config

    def two_episodes(text: str) -> bool:  # past the seed steps and an episode of the agent's
        return len(list((out / EPISODES_DIR / "reach-v3").glob("*.npz"))) >= 2

    code, output = signalled([sys.executable, "-m", "gwm_gym", "mbpo", *argv], two_episodes, signal.SIGINT,
                             tmp_path / "log")
    assert code == 130, output
    steps = json.loads((out / LATEST_FILE).read_text())["real_steps"]
    checkpoint = out / f"checkpoint-{steps:09d}"
    assert f"gwm-gym: stopped by SIGINT: saved {checkpoint}; rerun the same command to resume" in output
    assert 16 <= steps < 48 and steps % HORIZON == 0 and len(load_runs(out / EPISODES_DIR, "reach-v3")) == steps // 8
    loop = load_state(checkpoint / LOOP_FILE)
    assert [r["real_steps"] for r in loop["rows"]] == [0] and loop["format_version"] == STATE_VERSION

    class Reference(BaseCallback):
        """Keeps the agent and the world model of the uninterrupted run as they are at ``steps``, then stops it."""

        def _on_rollout_start(self) -> None:
            if self.model.num_timesteps == steps:
                self.policy = copy.deepcopy(self.model.policy.state_dict())
                self.buffer = self.model.replay_buffer.size(), self.model.replay_buffer.imagined.size()
                self.world_model = self.model.get_env().envs[0].unwrapped.model.weights_sha256  # updated in place
                raise KeyboardInterrupt

        def _on_step(self) -> bool:
            return True

    reference = Reference()
    with pytest.raises(KeyboardInterrupt):
        run_mbpo(replace(config, out=tmp_path / "whole"), callback=reference)
    agent = TimedSAC.load(checkpoint / AGENT_FILE, device="cpu")
    agent.load_replay_buffer(checkpoint / REPLAY_FILE)
    for key, value in reference.policy.items():
        assert torch.equal(agent.policy.state_dict()[key], value), key
    assert (agent.replay_buffer.size(), agent.replay_buffer.imagined.size()) == reference.buffer
    assert gwm_gym.load(checkpoint / "model").weights_sha256 == reference.world_model

    resumed = run_mbpo(replace(config, total_steps=48))
    assert [r["real_steps"] for r in resumed["rows"]] == [0, 48]


@pytest.mark.slow
def test_a_signal_saves_finetuning_at_the_next_step_and_the_rerun_ends_as_an_uninterrupted_run(
        tiny_model_path: Path, tmp_path: Path) -> None:
    """SIGTERM during `gwm-gym finetune` saves its state at the next step, names it and exits 143; the rerun ends
    with the weights and history (losses since the last entry included) of an uninterrupted run."""
    for k, run in enumerate(real_runs(tiny_model_path, 6, seed=200)):
        save_run(tmp_path / "data", "reach-v3", k, run)
    settings = dict(model=str(tiny_model_path), data=tmp_path / "data", checkpoint_every=20, val_fraction=0.34,
                    progress=False, update=UpdateConfig(batch=4, horizon=2, window=4))
    out = tmp_path / "cut"
    argv = ["--model", str(tiny_model_path), "--data", str(tmp_path / "data"), "--checkpoint-every", "20",
            "--val-fraction", "0.34", "--no-progress", "--update.batch", "4", "--update.horizon", "2",
            "--update.window", "4", "--steps", "100000", "--out", str(out)]
    assert tyro.cli(FinetuneConfig, args=argv) == FinetuneConfig(**settings, steps=100_000, out=out)
    code, output = signalled([sys.executable, "-m", "gwm_gym", "finetune", *argv],
                             lambda text: (out / FINETUNE_STATE).is_file(), signal.SIGTERM, tmp_path / "log")
    assert code == 143, output
    assert f"gwm-gym: stopped by SIGTERM: saved {out / FINETUNE_STATE}; rerun the same command" in output
    state = load_state(out / FINETUNE_STATE)
    steps = state["step"]
    assert steps >= 20 and state["format_version"] == STATE_VERSION

    whole = finetune(FinetuneConfig(**settings, steps=steps + 25, out=tmp_path / "whole"))
    resumed = finetune(FinetuneConfig(**settings, steps=steps + 25, out=out))
    assert resumed["history"] == whole["history"]
    assert gwm_gym.load(out).weights_sha256 == gwm_gym.load(tmp_path / "whole").weights_sha256


def captured_runs(model: GaussianWorldModel, episodes: int, obs_mode: str = "latent") -> list[BehaviourRun]:
    """Random real episodes of the tiny model's task as the loop records them (frames included)."""
    runs: list[BehaviourRun] = []
    env = RealEpisodes(RealEnv("reach-v3", obs_mode=obs_mode, model=model), seed=5, bonus=10.0, on_episode=runs.append)
    env.action_space.seed(0)
    for _ in range(episodes):
        env.reset()
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    env.close()
    return runs


@pytest.mark.slow
def test_captured_episodes_record_the_real_frames_and_dreams_branch_from_them(tiny_model_path: Path,
                                                                               tmp_path: Path) -> None:
    model = gwm_gym.load(tiny_model_path)
    cfg = model.config.dit
    runs = captured_runs(model, 2)
    run = runs[1]
    width, height = model.image_size
    assert run.captured and run.latents.shape == (HORIZON + 1, cfg.num_tokens, cfg.token_dim)
    assert run.rgb.shape == (HORIZON + 1, height, width, 3) and run.anchors.shape == (cfg.num_tokens, 3)
    # the frames are the real twin's own observations of that layout under those actions
    twin = RealEnv("reach-v3", obs_mode="latent", model=model)
    obs, _ = twin.reset(seed=episode_seed(5, 1))
    np.testing.assert_allclose(obs, run.latents[0], atol=1e-5)
    for t in range(3):
        obs, *_ = twin.step(run.action[t])
    np.testing.assert_allclose(obs, run.latents[3], atol=1e-5)
    np.testing.assert_array_equal(twin.last_frame.rgb[0], run.rgb[3])
    twin.close()
    # they survive the run file
    save_run(tmp_path, "reach-v3", 0, run)
    loaded = load_run(run_path(tmp_path, "reach-v3", 0))
    for name in ("latents", "anchors", "rgb"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(run, name))
    with pytest.raises(ValueError, match="need all of"):
        replace(run, rgb=None)
    # a latent loop's moments carry each moment's context; its imagined rollouts start from them
    config = tiny_run(tiny_model_path, tmp_path / "run", obs_mode="latent")
    loop = Loop(config, model, None)
    for r in runs:
        loop.add_episode(r)
    imagination, rng = loop.imagination, loop.imagination.rng
    state = rng.bit_generator.state
    rng.integers(2**31, size=config.rollouts)  # imagine() draws the dreams' seeds first
    episode, t = loop.store.draw(rng, config.rollouts)
    rng.bit_generator.state = state
    real = RealEnv("reach-v3", obs_mode="latent", model=model)
    agent = TimedSAC("MlpPolicy", real, policy_kwargs={"net_arch": [8]}, replay_buffer_class=MixedReplayBuffer,
                     device="cpu", seed=0)
    imagination.dream = gym.make_vec(DREAM_ID, num_envs=config.rollouts, task="reach-v3", obs_mode="latent",
                                     model=model, start="bank")
    imagination.imagine(agent)
    buffer = agent.replay_buffer.imagined
    assert buffer.size() == config.rollouts * config.rollout_horizon
    starts = np.stack([runs[e].latents[k] for e, k in zip(episode, t)])
    np.testing.assert_allclose(buffer.observations[: config.rollouts, 0], starts, atol=1e-6)
    assert not np.allclose(buffer.next_observations[: config.rollouts, 0], starts, atol=1e-4)  # the DiT moved them
    assert imagination.cuts == 0 and loop.store.latent_peak == pytest.approx(max(np.abs(r.latents).max() for r in runs))
    # a dream frame's latent peak, as the dream reports it; rollouts whose peak leaves the real range are cut
    obs, info = imagination.dream.reset(seed=0, options={"from_moments": imagination.moments(config.rollouts)})
    np.testing.assert_allclose(info["latent_peak"], np.abs(obs).max(axis=(1, 2)), rtol=1e-6)
    loop.store.latent_peak = 1e-6
    imagination.imagine(agent)
    assert imagination.cuts == config.rollouts and buffer.size() == config.rollouts * config.rollout_horizon
    for env in (real, imagination.dream):
        env.close()


@pytest.mark.parametrize("buffer_size", [2 * HORIZON + 3, 1])
@pytest.mark.slow
def test_the_loop_keeps_the_newest_episodes_that_fit_in_the_real_buffer(buffer_size: int, tiny_model_path: Path,
                                                                        tmp_path: Path) -> None:
    """With room for two 8-step episodes (or less than one) the loop keeps the newest two (or one), and its model
    updates train on those alone, while every episode goes to disk; a resumed loop keeps the same ones."""
    model = gwm_gym.load(tiny_model_path)
    runs = captured_runs(model, 5)
    config = tiny_run(tiny_model_path, tmp_path / "run", obs_mode="latent", buffer_size=buffer_size)
    kept = runs[-2:] if buffer_size > 2 * HORIZON else runs[-1:]
    loop = Loop(config, model, None)
    for run in runs:
        loop.add_episode(run)
    assert len(load_runs(tmp_path / "run" / EPISODES_DIR, "reach-v3")) == 5
    assert loop.store.latent_peak == pytest.approx(max(np.abs(r.latents).max() for r in runs))  # of every episode
    resumed = Loop(config, model, None)
    resumed.load_episodes(5)
    for each in (loop, resumed):
        assert each.store.episodes == 5 and [r.seed for r in each.store.runs] == [r.seed for r in kept]
        np.testing.assert_array_equal(np.stack(each.store.histories)[:, 0, -1], np.stack([r.action[0] for r in kept]))
        updater = each.updates.updater
        assert len(updater.batches.runs) == len(updater.sources) == len(updater.windows) == len(kept)
        np.testing.assert_array_equal(updater.batches.runs[0].obs.numpy(), kept[0].obs.astype(np.float32))
        np.testing.assert_array_equal(updater.windows[-1][0].numpy(), frame_windows(model, kept[-1])[0].numpy())
        assert np.isfinite(updater.step()["dynamics"])


@pytest.mark.slow
def test_rollouts_are_cut_where_the_dits_draws_spread_beyond_those_from_real_moments(tiny_model_path: Path,
                                                                                     tmp_path: Path) -> None:
    """A latent loop with ``spread_draws``: its limit is ``cut_spread`` times the spread's 95th percentile one step
    from real moments (finite and positive; inf without draws); with no room (0) every rollout is cut at its first
    step, with ample room none is."""
    model = gwm_gym.load(tiny_model_path)
    runs = captured_runs(model, 2)
    real = RealEnv("reach-v3", obs_mode="latent", model=model)
    for draws, cut, cuts in ((0, 0.0, 0), (2, 1e9, 0), (2, 0.0, 4)):
        config = tiny_run(tiny_model_path, tmp_path / f"run{draws}-{cut}", obs_mode="latent", spread_draws=draws,
                          cut_spread=cut)
        loop = Loop(config, model, None)
        for r in runs:
            loop.add_episode(r)
        agent = TimedSAC("MlpPolicy", real, policy_kwargs={"net_arch": [8]},
                         replay_buffer_class=MixedReplayBuffer, device="cpu", seed=0)
        imagination = loop.imagination
        imagination.dream = gym.make_vec(DREAM_ID, num_envs=config.rollouts, task="reach-v3", obs_mode="latent",
                                         model=model, start="bank", spread_draws=draws)
        limit = imagination.spread_limit()
        if not draws:
            assert limit == float("inf")
        else:
            assert limit == 0.0 if not cut else 0 < limit < float("inf")
        imagination.imagine(agent)
        assert imagination.cuts == cuts
        assert agent.replay_buffer.imagined.size() == (config.rollouts - cuts) * config.rollout_horizon
        imagination.dream.close()
    real.close()


@pytest.mark.slow
def test_dit_updates_lower_its_error_on_captured_real_frames(tiny_model_path: Path, tmp_path: Path) -> None:
    model = gwm_gym.load(tiny_model_path)
    runs = captured_runs(model, 4)
    states = [StateRun.of(r) for r in runs]
    updater = ModelUpdater(model, UpdateConfig(lr=3e-3, batch=8, horizon=2, window=4, dynamics_batch=16), seed=0)
    updater.add(states)
    updater.add_frames(runs)
    assert [len(w[0]) for w in updater.windows] == [HORIZON] * 4  # one window per real step, the start padded
    before, dit = validation(model, states, runs), copy.deepcopy(model.denoiser.state_dict())
    losses = [updater.step()["dynamics"] for _ in range(60)]
    after = validation(model, states, runs)
    assert after["val_dit_mse"] < 0.8 * before["val_dit_mse"] and np.mean(losses[-10:]) < np.mean(losses[:10])
    assert after["copy_last_mse"] == pytest.approx(before["copy_last_mse"])
    with pytest.raises(ValueError, match="holds no frames"):
        updater.add_frames(real_runs(tiny_model_path, 1))
    # without dynamics_batch the DiT stays as it is, and the state runs alone are trained on
    frozen = ModelUpdater(model, UpdateConfig(batch=8, horizon=2, window=4, dynamics_batch=0), seed=0)
    frozen.add(states)
    frozen.add_frames(runs)
    dit = copy.deepcopy(model.denoiser.state_dict())
    assert set(frozen.step()) == {"transition", "reward"}
    assert all(torch.equal(v, model.denoiser.state_dict()[k]) for k, v in dit.items())
    # offline, from the run files: gwm-gym finetune trains the DiT on the captured ones too
    for k, run in enumerate(runs):
        save_run(tmp_path / "episodes", "reach-v3", k, run)
    result = finetune(FinetuneConfig(model=str(tiny_model_path), data=tmp_path / "episodes", out=tmp_path / "tuned",
                                     steps=40, val_fraction=0.5, checkpoint_every=40, progress=False,
                                     update=UpdateConfig(lr=3e-3, batch=8, horizon=2, window=4)))
    assert result["split"]["val"] and result["after"]["val_dit_mse"] < 0.95 * result["before"]["val_dit_mse"]


@pytest.mark.parametrize("obs_mode", ["latent", "rgb"])
@pytest.mark.slow
def test_a_frame_run_trains_on_captured_real_and_dreamed_frames(obs_mode: str, tiny_model_path: Path,
                                                                tmp_path: Path) -> None:
    report = run_mbpo(tiny_run(tiny_model_path, tmp_path / obs_mode, obs_mode=obs_mode, features_dim=8))
    assert [r["real_steps"] for r in report["rows"]] == [0, 16, 32] and report["rows"][-1]["imagined"] == 36
    assert np.isnan(report["rows"][0]["dynamics_loss"]) and report["rows"][-1]["dynamics_loss"] > 0  # the DiT learns
    checkpoint = tmp_path / obs_mode / json.loads((tmp_path / obs_mode / LATEST_FILE).read_text())["checkpoint"]
    agent = TimedSAC.load(checkpoint / AGENT_FILE, device="cpu")
    agent.load_replay_buffer(checkpoint / REPLAY_FILE)
    model = gwm_gym.load(tiny_model_path)
    width, height = model.image_size
    shape = {"latent": (1, model.config.dit.num_tokens, model.config.dit.token_dim), "rgb": (1, 3, height, width)}
    real, imagined = agent.replay_buffer, agent.replay_buffer.imagined  # images channel first, as SB3 stores them
    assert real.observations.shape[1:] == shape[obs_mode] == imagined.observations.shape[1:]
    if obs_mode == "rgb":
        assert imagined.observations.dtype == np.uint8 and imagined.observations[:36].std() > 0
    episodes = [r for _, r in load_runs(tmp_path / obs_mode / EPISODES_DIR, "reach-v3")]
    assert all(r.captured for r in episodes)
    peak = load_state(checkpoint / LOOP_FILE)["latent_peak"]  # a resumed loop's, whichever episodes it keeps
    assert peak == pytest.approx(max(np.abs(r.latents).max() for r in episodes))


@pytest.mark.slow
def test_a_run_on_frames_and_proprio_keeps_dict_observations_in_both_buffers(tiny_model_path: Path,
                                                                             tmp_path: Path) -> None:
    """The frames (rgb, the latent tokens and their anchors) and the robot's own hand and gripper, never the objects
    or the goal: both buffers hold each key (images channel first), the dreams draw with one bfloat16 DiT call, and
    a longer run resumes the same one."""
    modes = ("rgb", "latent", "anchors", "proprio")
    config = tiny_run(tiny_model_path, tmp_path / "run", obs_mode=modes, features_dim=8, sampling_steps=1,
                      sampling_precision="bfloat16", total_steps=16)
    report = run_mbpo(config)
    assert report["config"]["obs_mode"] == list(modes) and report["rows"][-1]["imagined"] == 12
    report = run_mbpo(replace(config, total_steps=32))
    assert [r["real_steps"] for r in report["rows"]] == [0, 16, 32] and report["rows"][-1]["imagined"] == 36
    checkpoint = tmp_path / "run" / json.loads((tmp_path / "run" / LATEST_FILE).read_text())["checkpoint"]
    agent = TimedSAC.load(checkpoint / AGENT_FILE, device="cpu")
    agent.load_replay_buffer(checkpoint / REPLAY_FILE)
    model = gwm_gym.load(tiny_model_path)
    width, height = model.image_size
    M, C = model.config.vae.num_tokens, model.config.vae.latent_dim
    shapes = {"rgb": (1, 3, height, width), "latent": (1, M, C), "anchors": (1, M, 3), "proprio": (1, 4)}
    real, imagined = agent.replay_buffer, agent.replay_buffer.imagined
    assert isinstance(real, MixedDictReplayBuffer) and imagined.size() == 36
    for key, shape in shapes.items():
        assert real.observations[key].shape[1:] == shape == imagined.observations[key].shape[1:]
    assert imagined.observations["rgb"].dtype == np.uint8 and imagined.observations["rgb"][:36].std() > 0
    assert np.abs(np.diff(imagined.observations["proprio"][:36, 0], axis=0)).max() > 0  # the dreamed hand moves
    batch = real.sample(8)
    assert set(batch.observations) == set(modes) and batch.observations["latent"].shape == (8, M, C)


@pytest.mark.slow
def test_model_free_baseline_and_seed_data_start(tiny_model_path: Path, tmp_path: Path, capsys) -> None:
    # the baseline through the command line, with the settings of tiny_run
    main(["mbpo", "--task", "reach-v3", "--model", str(tiny_model_path), "--no-imagination", "--total-steps", "32",
          "--seed-steps", "8", "--batch-size", "16", "--eval-every", "16", "--eval-episodes", "2", "--out",
          str(tmp_path / "sac"), "--no-progress"])
    assert capsys.readouterr().out.startswith("sac: 32 real steps, success")
    sac = json.loads((tmp_path / "sac" / "report.json").read_text())
    assert sac["method"] == "sac" and all(r["imagined"] == 0 for r in sac["rows"])
    assert np.isnan(sac["rows"][-1]["transition_loss"]) and sac["rows"][-1]["model_s"] == 0
    scratch = run_mbpo(tiny_run(tiny_model_path, tmp_path / "seed", init="seed-data"))
    assert scratch["method"] == "mbpo-seed-data" and scratch["rows"][-1]["imagined"] == 36
    checkpoint = json.loads((tmp_path / "seed" / LATEST_FILE).read_text())["checkpoint"]
    trained, pretrained = gwm_gym.load(tmp_path / "seed" / checkpoint / "model"), gwm_gym.load(tiny_model_path)
    # trained afresh: the transition's statistics are those of the run's own seed episodes
    seed_obs = np.concatenate([r.obs for _, r in load_runs(tmp_path / "seed" / EPISODES_DIR, "reach-v3")[:1]])
    assert not torch.equal(trained.transition.mean, pretrained.transition.mean)
    np.testing.assert_allclose(trained.transition.mean[:3].numpy(), seed_obs[:-1, :3].mean(0), atol=1e-4)


@pytest.mark.slow
def test_normed_critics_train_and_resume(tiny_model_path: Path, tmp_path: Path) -> None:
    """critic_norm: both Q networks of the critic and its target put a LayerNorm after each hidden layer (the
    linear layers as SB3's own critic's), their weights move off the target's, and a run stopped at its first
    checkpoint resumes on the saved critics to the end."""
    config = tiny_run(tiny_model_path, tmp_path / "run", critic_norm=True, total_steps=16)
    run_mbpo(config)
    first = tmp_path / "run" / json.loads((tmp_path / "run" / LATEST_FILE).read_text())["checkpoint"]
    agent = TimedSAC.load(first / AGENT_FILE, device="cpu")
    env = RealEnv("reach-v3", obs_mode="state", model=str(tiny_model_path), capture=False)
    plain = TimedSAC("MlpPolicy", env, device="cpu")  # SB3's own critic
    env.close()
    assert isinstance(agent.policy, NormedCriticPolicy)
    for critic in (agent.critic, agent.critic_target):
        for q_net, plain_net in zip(critic.q_networks, plain.critic.q_networks, strict=True):
            kinds = [type(m) for m in q_net]
            assert kinds == [torch.nn.Linear, torch.nn.LayerNorm, torch.nn.ReLU] * 2 + [torch.nn.Linear]
            assert ([m.weight.shape for m in q_net if isinstance(m, torch.nn.Linear)]
                    == [m.weight.shape for m in plain_net if isinstance(m, torch.nn.Linear)])
    assert not torch.equal(agent.critic.qf0[0].weight, agent.critic_target.qf0[0].weight)  # trained 8 steps
    resumed = run_mbpo(replace(config, total_steps=32))
    assert [r["real_steps"] for r in resumed["rows"]] == [0, 16, 32]
    last = tmp_path / "run" / json.loads((tmp_path / "run" / LATEST_FILE).read_text())["checkpoint"]
    assert isinstance(TimedSAC.load(last / AGENT_FILE, device="cpu").policy, NormedCriticPolicy)


@pytest.mark.slow
def test_an_ensemble_transition_cuts_rollouts_where_its_members_disagree(tiny_model_path: Path,
                                                                         tmp_path: Path) -> None:
    """Seed-data runs with a 3-member transition: with no room for disagreement every rollout is cut at its first
    step (its members never agree exactly), with ample room none is; the checkpoint's model keeps the members."""
    free = run_mbpo(tiny_run(tiny_model_path, tmp_path / "free", init="seed-data", ensemble=3, cut_disagreement=1e9))
    assert free["rows"][-1]["imagined"] == 36 and free["rows"][-1]["cut_rollouts"] == 0
    strict = run_mbpo(tiny_run(tiny_model_path, tmp_path / "strict", init="seed-data", ensemble=3,
                               cut_disagreement=0.0))
    assert strict["rows"][-1]["imagined"] == 0 and strict["rows"][-1]["cut_rollouts"] == 3 * 4
    checkpoint = json.loads((tmp_path / "strict" / LATEST_FILE).read_text())["checkpoint"]
    model = gwm_gym.load(tmp_path / "strict" / checkpoint / "model")
    assert model.config.transition.ensemble == 3 and len(model.transition.others) == 2
    dream = gym.make_vec(DREAM_ID, num_envs=2, task="reach-v3", obs_mode="state", model=model, start="bank")
    _, info = dream.reset(seed=0)
    np.testing.assert_array_equal(info["disagreement"], [0.0, 0.0])
    _, _, _, _, info = dream.step(np.zeros((2, 4), np.float32))
    assert info["disagreement"].shape == (2,) and (info["disagreement"] > 0).all() and info["_disagreement"].all()
    dream.close()


@pytest.mark.parametrize("settings, message", [
    ({"obs_mode": ("rgb", "pixels")}, "obs_mode must be one of"),
    ({"sampling_steps": 0}, "sampling_steps must be >= 1"),
    ({"sampling_precision": "float16"}, "sampling_precision must be one of"),
    ({"imagination": False, "sampling_steps": 1}, "the model-free baseline"),
    ({"privileged_critic": True}, "privileged_critic needs obs_mode with 'state'"),
    ({"ensemble": 3}, "needs init 'seed-data'"),
    ({"total_steps": 30}, "multiple of eval_every"),
    ({"init": "scratch"}, "init must be one of"),
    ({"real_ratio": 1.5}, "real_ratio"),
    ({"rollouts": 0}, "rollouts"),
    ({"cut_spread": -1.0}, "cut_spread"),
    ({"spread_draws": 2}, "needs a frame obs_mode"),
])
def test_invalid_settings_are_named(settings: dict, message: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=message):
        tiny_run(tmp_path, tmp_path / "x", **settings)


def test_runs_that_cannot_work_are_refused(tiny_model_path: Path, stateless_model_path: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="exceeds the model's episode"):
        run_mbpo(tiny_run(tiny_model_path, tmp_path / "a", rollout_horizon=HORIZON + 1))
    with pytest.raises(ValueError, match="multiple of the episode length"):
        run_mbpo(tiny_run(tiny_model_path, tmp_path / "b", eval_every=12, total_steps=24))
    with pytest.raises(ValueError, match="no state transition"):
        run_mbpo(tiny_run(stateless_model_path, tmp_path / "c"))


@pytest.mark.slow
def test_finetune_resumes_to_the_weights_of_an_uninterrupted_run(tiny_model_path: Path, tmp_path: Path,
                                                                  capsys) -> None:
    for k, run in enumerate(real_runs(tiny_model_path, 6, seed=200)):
        save_run(tmp_path / "data", "reach-v3", k, run)
    settings = dict(model=str(tiny_model_path), data=tmp_path / "data", steps=6, checkpoint_every=3,
                    val_fraction=0.34, progress=False, update=UpdateConfig(batch=4, horizon=2, window=4))
    whole = finetune(FinetuneConfig(**settings, out=tmp_path / "whole"))
    assert whole["split"]["train"] and whole["split"]["val"]
    assert [h["step"] for h in whole["history"]] == [3, 6]
    half = finetune(FinetuneConfig(**{**settings, "steps": 3}, out=tmp_path / "half"))
    assert [h["step"] for h in half["history"]] == [3]
    # a state written before a setting existed (update.dynamics_batch) resumes with it at its default
    state = torch.load(tmp_path / "half" / FINETUNE_STATE, weights_only=False)
    del state["config"]["update"]["dynamics_batch"]
    torch.save(state, tmp_path / "half" / FINETUNE_STATE)
    rest = finetune(FinetuneConfig(**settings, out=tmp_path / "half"))  # resumes at step 3
    assert [h["step"] for h in rest["history"]] == [3, 6] and rest["before"] == whole["before"]
    a, b = gwm_gym.load(tmp_path / "whole"), gwm_gym.load(tmp_path / "half")
    assert a.weights_sha256 == b.weights_sha256 != gwm_gym.load(tiny_model_path).weights_sha256
    with pytest.raises(ValueError, match="update"):
        finetune(FinetuneConfig(**{**settings, "update": UpdateConfig(lr=1e-3)}, out=tmp_path / "half"))
    # the command line, on the collection-format dataset the tiny model was trained on
    main(["finetune", "--model", str(tiny_model_path), "--data", str(tiny_model_path.parent / "data"), "--steps", "2",
          "--val-fraction", "0.34", "--seed", "1", "--update.batch", "2", "--update.horizon", "2", "--update.window",
          "4", "--out",
          str(tmp_path / "cli"), "--no-progress"])
    assert "wrote the model to" in capsys.readouterr().out
    assert gwm_gym.load(tmp_path / "cli").config == gwm_gym.load(tiny_model_path).config
