"""Tests for gwm_gym.agents: SB3 compatibility of the envs, the vector adapter, the extractors, the agent job."""

from __future__ import annotations

import csv
import json
import resource
import signal
import sys
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch
import tyro
from conftest import signalled, tensorboard_scalars
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.preprocessing import get_obs_shape
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

import gwm_gym
from gwm_gym.agents import (
    AgentArgs,
    AgentConfig,
    DreamVecEnv,
    LatentExtractor,
    SplatExtractor,
    policy_kwargs_for,
    run_real_episodes,
)
from gwm_gym.agents.critics import (
    NormedCritic,
    NormedCriticPolicy,
    NormedPrivilegedCriticPolicy,
    PrivilegedCriticPolicy,
)
from gwm_gym.agents.extractors import OPACITY, ModesExtractor, policy_for
from gwm_gym.agents.sac_config import SACConfig, flat_record, flat_settings
from gwm_gym.agents.train import (
    AGENT_FILE,
    CURVE_FILE,
    REPLAY_FILE,
    REPORT_FILE,
    RUN_FILE,
    SESSIONS_FILE,
    VIDEO_FILE,
    _training_envs,
    run,
    train_in_dream,
)
from gwm_gym.atomic import TEMP_SUFFIX
from gwm_gym.envs import DREAM_ID, REAL_ID
from gwm_gym.envs.real import RealEnv
from gwm_gym.splats import PACKED_DIM

HORIZON = 8  # agent steps per episode of the tiny model's protocol (tests/conftest.py)


@pytest.fixture(scope="module")
def model_path(tiny_model_path: Path) -> str:
    """The shared tiny reach-v3 checkpoint (64x64, corner + corner2)."""
    return str(tiny_model_path)


def dream_vec(model_path: str, num_envs: int = 3, obs_mode: str = "latent") -> DreamVecEnv:
    return DreamVecEnv(gym.make_vec(DREAM_ID, num_envs=num_envs, obs_mode=obs_mode, model=model_path, start="bank"))


@pytest.mark.parametrize("obs_mode", ["rgb", "splat", "latent", "state", ("rgb", "state"), ("latent", "state")])
@pytest.mark.slow
def test_sb3_check_env_dream_and_real(model_path: str, obs_mode) -> None:
    """SB3's check_env passes on the dream env and its real twin, which share their spaces (Dict ones too)."""
    dream = gym.make(DREAM_ID, obs_mode=obs_mode, model=model_path, start="bank")
    real = gym.make(REAL_ID, obs_mode=obs_mode, model=model_path)
    assert dream.observation_space == real.observation_space and dream.action_space == real.action_space
    for env in (dream, real):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env)
        # Sets of splats or tokens are 2-D on purpose: the extractors pool them instead of flattening.
        assert [str(w.message) for w in caught if "unconventional shape" not in str(w.message)] == []
        env.close()


def test_adapter_matches_native_vector_env(model_path: str) -> None:
    """Through the adapter the dream gives the native env's obs and rewards, SB3 dones, and its final obs."""
    native = gym.make_vec(DREAM_ID, num_envs=3, obs_mode="latent", model=model_path, start="bank")
    adapted = dream_vec(model_path)
    adapted.seed(7)
    obs = adapted.reset()
    native_obs, _ = native.reset(seed=7)
    assert obs.shape == (3, *adapted.observation_space.shape) and np.array_equal(obs, native_obs)
    actions = np.random.default_rng(0).uniform(-1, 1, (HORIZON, 3, 4)).astype(np.float32)
    for t, action in enumerate(actions):
        obs, rewards, dones, infos = adapted.step(action)
        native_obs, native_rewards, _, truncated, native_info = native.step(action)
        np.testing.assert_array_equal(obs, native_obs)
        np.testing.assert_allclose(rewards, native_rewards, rtol=1e-6)
        assert rewards.dtype == np.float32 and dones.dtype == bool and len(infos) == 3
        assert all(info["is_success"] == info["success"] for info in infos)
        assert dones.tolist() == [t == HORIZON - 1] * 3 == truncated.tolist()
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        np.testing.assert_array_equal(info["terminal_observation"], native_info["final_obs"][i])
    adapted.close()


def test_terminal_observation_is_not_the_next_start(model_path: str) -> None:
    """The terminal observation of a truncated dream is its last frame, not the first of the episode that follows."""
    venv = dream_vec(model_path, num_envs=2)
    venv.seed(0)
    venv.reset()
    for _ in range(HORIZON):
        obs, _, _, infos = venv.step(np.zeros((2, 4), np.float32))
    assert not any(np.array_equal(info["terminal_observation"], o) for info, o in zip(infos, obs))


def test_adapter_same_seed_same_rollout(model_path: str) -> None:
    """The same seed and actions give the same dream through the adapter; another seed gives another."""

    def rollout(seed: int) -> tuple[np.ndarray, np.ndarray]:
        venv = dream_vec(model_path, num_envs=2)
        venv.seed(seed)
        observations, rewards = [venv.reset()], []
        for _ in range(3):
            obs, reward, _, _ = venv.step(np.full((2, 4), 0.5, np.float32))
            observations.append(obs)
            rewards.append(reward)
        return np.stack(observations), np.stack(rewards)

    first, again, other = rollout(3), rollout(3), rollout(4)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], other[0])


def test_adapter_render_and_attributes_of_the_batched_dream(model_path: str) -> None:
    """render() tiles the B dream frames; attributes of the one batched env read per index and set for all only."""
    venv = DreamVecEnv(gym.make_vec(DREAM_ID, num_envs=2, obs_mode="latent", render_mode="rgb_array",
                                    model=model_path))
    venv.reset()
    frames = venv.get_images()
    assert len(frames) == 2 and frames[0].shape == (64, 64, 3) and frames[0].dtype == np.uint8
    assert sorted(venv.render().shape) == [3, 64, 128]  # SB3 tiles the two frames into one image
    assert venv.get_attr("obs_mode", indices=[1]) == ["latent"] and venv.render_mode == "rgb_array"
    with pytest.raises(ValueError, match="subset"):
        venv.set_attr("obs_mode", "rgb", indices=0)
    venv.close()


def test_adapter_matches_dummy_vec_env_on_sync_envs() -> None:
    """Over SyncVectorEnv(SAME_STEP), the adapter reproduces SB3's DummyVecEnv: terminations, truncations, infos."""

    def make() -> gym.Env:
        return gym.make("CartPole-v1", max_episode_steps=12)

    adapted = DreamVecEnv(SyncVectorEnv([make, make], autoreset_mode=AutoresetMode.SAME_STEP))
    reference = DummyVecEnv([make, make])
    adapted.seed(5)
    reference.seed(5)
    np.testing.assert_array_equal(adapted.reset(), reference.reset())
    terminated_seen = truncated_seen = False
    for action in np.random.default_rng(1).integers(0, 2, (60, 2)):
        obs, rewards, dones, infos = adapted.step(action)
        ref_obs, ref_rewards, ref_dones, ref_infos = reference.step(action)
        np.testing.assert_array_equal(obs, ref_obs)
        np.testing.assert_array_equal(rewards, ref_rewards)
        np.testing.assert_array_equal(dones, ref_dones)
        for info, ref in zip(infos, ref_infos):
            assert info.keys() == ref.keys()
            if "terminal_observation" in ref:
                np.testing.assert_array_equal(info["terminal_observation"], ref["terminal_observation"])
                assert info["TimeLimit.truncated"] == ref["TimeLimit.truncated"]
                terminated_seen |= not ref["TimeLimit.truncated"]
                truncated_seen |= ref["TimeLimit.truncated"]
    assert terminated_seen and truncated_seen
    assert adapted.get_attr("spec", indices=1)[0].id == "CartPole-v1"
    assert adapted.env_is_wrapped(gym.wrappers.TimeLimit) == [True, True]
    adapted.close()


def test_adapter_on_the_dream_reports_the_last_step_and_the_restart(model_path: str) -> None:
    """On the native dream, as on Sync/Async envs, a finished env's info is its last step's (its state, its
    success) and the restarted episode's first state goes to reset_infos, as a reset's info does."""
    venv = dream_vec(model_path, num_envs=2, obs_mode="state")
    venv.seed(3)
    obs = venv.reset()
    np.testing.assert_array_equal([info["state"] for info in venv.reset_infos], obs)
    for _ in range(HORIZON):
        obs, _, dones, infos = venv.step(np.full((2, 4), 0.5, np.float32))
    assert dones.all()
    for i, info in enumerate(infos):
        assert {"terminal_observation", "success", "is_success", "state"} <= info.keys()
        np.testing.assert_array_equal(info["state"], info["terminal_observation"])
        np.testing.assert_array_equal(venv.reset_infos[i]["state"], obs[i])  # the new episode's start
        assert "success" not in venv.reset_infos[i]
    venv.close()


def test_adapter_on_real_twin_reports_the_last_step(model_path: str) -> None:
    """On a finished real episode the info is the last step's (final_info), the next reset's goes to reset_infos."""
    same_step = {"autoreset_mode": AutoresetMode.SAME_STEP}
    venv = DreamVecEnv(gym.make_vec(REAL_ID, num_envs=2, vectorization_mode="sync", vector_kwargs=same_step,
                                    obs_mode="latent", model=model_path))
    venv.seed(0)
    venv.reset()
    start_states = [info["state"] for info in venv.reset_infos]
    for _ in range(HORIZON):
        obs, _, dones, infos = venv.step(np.full((2, 4), 0.5, np.float32))
    assert dones.all()
    for i, info in enumerate(infos):
        assert {"terminal_observation", "TimeLimit.truncated", "success", "is_success", "state"} <= info.keys()
        assert "final_info" not in info and "final_obs" not in info
        assert info["terminal_observation"].shape == obs[i].shape
        assert not np.array_equal(info["state"], venv.reset_infos[i]["state"])  # the hand moved
        assert not np.array_equal(venv.reset_infos[i]["state"], start_states[i])  # a fresh layout
    assert venv.get_attr("obs_mode") == ["latent", "latent"]
    venv.close()


def test_adapter_rejects_next_step_autoreset() -> None:
    """A vector env with NEXT_STEP autoreset is refused with a message naming SAME_STEP."""
    with pytest.raises(ValueError, match="SAME_STEP"):
        DreamVecEnv(gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync"))


SPACES = {
    "rgb": gym.spaces.Box(0, 255, (3, 64, 64), np.uint8),  # SB3 hands images to the CNN channel-first
    "splat": gym.spaces.Box(-np.inf, np.inf, (128, PACKED_DIM), np.float32),
    "latent": gym.spaces.Box(-np.inf, np.inf, (16, 4), np.float32),
}


@pytest.mark.parametrize("obs_mode", list(SPACES))
def test_extractor_forward_shapes(obs_mode: str) -> None:
    """Each obs mode's extractor maps a batch of observations to [B, features_dim]."""
    kwargs = policy_kwargs_for(obs_mode, features_dim=32)
    space = SPACES[obs_mode]
    extractor = kwargs["features_extractor_class"](space, **kwargs["features_extractor_kwargs"])
    obs = torch.rand(5, *get_obs_shape(space))
    assert extractor(obs).shape == (5, 32) and extractor.features_dim == 32


@pytest.mark.parametrize("cls, space", [(SplatExtractor, SPACES["splat"]), (LatentExtractor, SPACES["latent"])])
def test_set_extractors_ignore_element_order(cls: type, space: gym.spaces.Box) -> None:
    """Splat and latent features do not depend on the order of the splats or tokens."""
    torch.manual_seed(0)
    extractor = cls(space, features_dim=16)
    obs = torch.randn(3, *space.shape)
    if cls is SplatExtractor:
        obs[..., OPACITY] = torch.rand(3, space.shape[0])
    shuffled = obs[:, torch.randperm(space.shape[0])]
    torch.testing.assert_close(extractor(shuffled), extractor(obs))


def test_splat_extractor_ignores_transparent_padding() -> None:
    """Padding a frame with splats of opacity below 1/255 leaves its features unchanged."""
    torch.manual_seed(0)
    splats = torch.randn(2, 40, PACKED_DIM)
    splats[..., OPACITY] = torch.rand(2, 40) * 0.9 + 0.1
    padding = torch.randn(2, 24, PACKED_DIM) * 5
    padding[..., OPACITY] = torch.rand(2, 24) * 0.003
    padded = torch.cat([splats, padding], dim=1)
    small = SplatExtractor(gym.spaces.Box(-np.inf, np.inf, (40, PACKED_DIM), np.float32), features_dim=16)
    large = SplatExtractor(gym.spaces.Box(-np.inf, np.inf, (64, PACKED_DIM), np.float32), features_dim=16)
    large.load_state_dict(small.state_dict())
    torch.testing.assert_close(large(padded), small(splats))
    assert torch.isfinite(large(torch.zeros(1, 64, PACKED_DIM))).all()  # a fully transparent frame


def test_the_sampler_settings_reach_the_training_dreams(model_path: str) -> None:
    config = AgentConfig(model=model_path, obs_mode=("latent", "proprio"), start="bank", num_envs=2,
                         sampling_steps=1, sampling_precision="bfloat16")
    envs = _training_envs(config, gwm_gym.load(model_path))
    assert (envs.unwrapped._batch.edm.num_steps, envs.unwrapped._batch.edm.precision) == (1, "bfloat16")
    assert set(envs.single_observation_space.spaces) == {"latent", "proprio"}
    envs.close()


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: policy_kwargs_for("depth"), "obs_mode must be one of"),
        (lambda: policy_kwargs_for(("rgb", "depth")), "obs_mode must be one of"),
        (lambda: AgentConfig(obs_mode=("rgb", "rgb")), "repeats a mode"),
        (lambda: AgentConfig(start="layout"), "start must be one of"),
        (lambda: SplatExtractor(gym.spaces.Box(0, 1, (8, 3))), "14 features"),
        (lambda: AgentConfig(algo="dqn"), "algo must be one of"),
        (lambda: AgentConfig(obs_mode="pixels"), "obs_mode must be one of"),
        (lambda: AgentConfig(num_envs=0), "num_envs"),
        (lambda: AgentConfig(gradient_steps=0), "gradient_steps"),
        (lambda: AgentConfig(sac=SACConfig(gamma=1.5)), "gamma"),
        (lambda: AgentConfig(sac=SACConfig(batch_size=0)), "batch_size"),
        (lambda: AgentConfig(checkpoint_every=0), "checkpoint_every"),
        (lambda: AgentConfig(world="moon"), r"world must be one of \('dream', 'real'\), got 'moon'"),
        (lambda: AgentConfig(algo="ppo", obs_mode="latent", demos=2), r"demos need algo 'sac' .*, got 'ppo'"),
        (lambda: AgentConfig(obs_mode="state", demos=-1), "need demos >= 0"),
        (lambda: AgentConfig(algo="ppo", sac=SACConfig(critic_norm=True)),
         r"critic_norm and privileged_critic need algo 'sac' .*, got 'ppo'"),
        (lambda: AgentConfig(obs_mode=("latent", "proprio"), sac=SACConfig(privileged_critic=True)),
         r"privileged_critic needs obs_mode with 'state' .*got \('latent', 'proprio'\)"),
        (lambda: AgentConfig(task="FetchReach-v4", obs_mode=("latent", "state"), sac=SACConfig(privileged_critic=True)),
         r"privileged_critic is for tasks that are not goal-conditioned, got 'FetchReach-v4'"),
        (lambda: AgentConfig(world="real", sampling_steps=1), r"set the dream's; world 'real' has none"),
    ],
)
def test_invalid_settings_are_named(make, message: str) -> None:
    """Unknown modes or algorithms and out-of-range settings raise a ValueError that names them."""
    with pytest.raises(ValueError, match=message):
        make()


@pytest.mark.slow
def test_latent_dream_demonstrations_act_on_the_dreams_state(model_path: str) -> None:
    """In a latent dream the expert acts on the dream's ``info["state"]``: its noiseless actions are those it takes
    in the state dream of the same seeds (the state transition reads no latents), stored through SB3's storage as
    whole episodes; an env whose info has no state is refused by name."""
    from gwm_gym.agents.demos import add_demonstrations

    model = gwm_gym.load(model_path)
    buffers = {}
    for mode in ("latent", "state"):
        config = AgentConfig(model=model_path, obs_mode=mode, num_envs=2)
        env = VecMonitor(DreamVecEnv(_training_envs(config, model)))  # as the agent job wraps it
        agent = SAC(policy_for(mode), env, learning_starts=0, batch_size=8, seed=0,
                    policy_kwargs=policy_kwargs_for(mode, features_dim=8))
        added = add_demonstrations(agent, config.task, mode, episodes=2, noise_std=0.0, seed=0)
        steps = int(model.config.protocol["max_episode_steps"])
        assert added == 2 * steps and agent.replay_buffer.pos == steps and agent.num_timesteps == 0
        buffers[mode] = agent.replay_buffer
        env.close()
    np.testing.assert_allclose(buffers["latent"].actions[:steps], buffers["state"].actions[:steps], atol=1e-5)
    assert np.abs(buffers["state"].actions[:steps]).max() > 0.1  # the expert moves the arm
    assert buffers["latent"].dones[steps - 1].all() and not buffers["latent"].dones[: steps - 1].any()

    class NoState(gym.Wrapper):
        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            return obs, {k: v for k, v in info.items() if k != "state"}

    real = DummyVecEnv([lambda: NoState(gym.make(REAL_ID, task="reach-v3", obs_mode="latent", model=model))])
    agent = SAC(policy_for("latent"), real, learning_starts=0, batch_size=8,
                policy_kwargs=policy_kwargs_for("latent", 8))
    with pytest.raises(ValueError, match=r"act on the env's info\['state'\], which this env does not give"):
        add_demonstrations(agent, "reach-v3", "latent", episodes=1, noise_std=0.0, seed=0)
    real.close()


def test_cli_args_fill_the_config_and_its_default_out() -> None:
    """Parsed agent options fill the config, and the default output directory follows task, algo and obs mode."""
    args = tyro.cli(AgentArgs, args=["--algo", "ppo", "--obs-mode", "rgb", "--num-envs", "4", "--verbose", "0"])
    assert args.config.algo == "ppo" and args.config.num_envs == 4 and args.verbose == 0
    assert args.config.run_dir == Path("runs/agents/reach-v3-ppo-rgb")
    args = tyro.cli(AgentArgs, args=["--obs-mode", "rgb", "state", "--start", "bank"])
    assert args.config.obs_mode == ("rgb", "state") and args.config.start == "bank"
    assert args.config.run_dir == Path("runs/agents/reach-v3-sac-rgb+state")
    assert AgentConfig(out=Path("elsewhere")).run_dir == Path("elsewhere")
    args = tyro.cli(AgentArgs, args=["--obs-mode", "state", "--world", "real"])
    assert args.config.world == "real" and args.config.run_dir == Path("runs/agents/reach-v3-sac-state-real")


@pytest.mark.slow
def test_agent_job_report_follows_from_the_config(model_path: str, tmp_path: Path, capsys) -> None:
    """A tiny PPO run reports exactly its budget, seeds and dream episodes, its memory at each save, and real
    per-episode results that the saved agent and the random policy reproduce when rerun on the same seeds."""
    config = AgentConfig(model=model_path, algo="ppo", obs_mode="latent", start="bank", num_envs=4,
                         total_timesteps=128, seed=3,
                         eval_episodes=2, n_steps=16, sac=SACConfig(batch_size=32), checkpoint_every=64, out=tmp_path,
                         progress=False,
                         tensorboard_log=str(tmp_path / "tensorboard"))
    report = run(AgentArgs(config=config, verbose=0))
    scalars = tensorboard_scalars(tmp_path / "tensorboard" / "PPO_0")  # SB3's scalars, logged after each rollout
    assert [step for step, _ in scalars["time/fps"]] == [64, 128] and "train/value_loss" in scalars
    assert json.loads((tmp_path / REPORT_FILE).read_text()) == json.loads(json.dumps(report, default=str))
    train = report["train"]
    assert (train["timesteps"], train["resumed_from"]) == (128, 0)  # two rollouts of 16 steps x 4 envs
    assert train["episodes"] == 128 // HORIZON and np.isfinite(train["mean_return"])
    assert report["eval_seeds"] == [3, 4] and report["out"] == str(tmp_path)
    assert report["config"] == flat_settings(config) and "sac" not in report["config"]
    assert report["files"] == {"run": RUN_FILE, "agent": AGENT_FILE, "video": VIDEO_FILE, "sessions": SESSIONS_FILE,
                               "curve": CURVE_FILE}
    sessions = json.loads((tmp_path / SESSIONS_FILE).read_text())
    assert sessions == train["sessions"] and [{k: s[k] for k in ("from", "to", "seconds")} for s in sessions] == [
        {"from": 0, "to": 128, "seconds": train["seconds"]}]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux; it trained in this process
    assert [c["steps"] for c in sessions[0]["checkpoints"]] == [64, 128]  # every 64 steps, and the last
    assert all(100 < c["rss_mb"] <= peak_mb for c in sessions[0]["checkpoints"])
    with open(tmp_path / CURVE_FILE, newline="") as f:  # the checkpoints as the dream curve, SB3's own means
        curve = list(csv.DictReader(f))
    assert [int(r["steps"]) for r in curve] == [64, 128] and 0 <= float(curve[-1]["dream_success"]) <= 1
    assert float(curve[-1]["dream_return"]) == pytest.approx(train["mean_return"], abs=1e-3)  # all 16 episodes
    # the run's settings with the SAC ones at the top level, as the records of runs before SACConfig hold them
    record = json.loads(json.dumps({k: v for k, v in asdict(config).items() if k != "sac"} | asdict(config.sac),
                                   default=str))
    assert json.loads((tmp_path / RUN_FILE).read_text()) == record == flat_record(config)
    agent = PPO.load(tmp_path / AGENT_FILE, device="cpu")
    assert agent.num_timesteps == 128
    real = gym.make(REAL_ID, obs_mode="latent", model=model_path)
    assert report["agent"] == run_real_episodes(real, lambda obs: agent.predict(obs, deterministic=True)[0], [3, 4])
    real.action_space.seed(3)
    assert report["random"] == run_real_episodes(real, lambda obs: real.action_space.sample(), [3, 4])
    real.close()
    assert iio.imread(tmp_path / VIDEO_FILE).shape == (HORIZON + 1, 64, 64, 3)
    assert f"trained 128 dream steps; this run {train['seconds']} s" in capsys.readouterr().out


class Interrupt(BaseCallback):
    """Raises KeyboardInterrupt, as Ctrl-C would, once ``after`` dream steps are taken; keeps the vector env."""

    def __init__(self, after: int) -> None:
        super().__init__()
        self.after = after
        self.vector_env = None

    def _on_training_start(self) -> None:
        self.vector_env = self.training_env.unwrapped.venv  # the Gymnasium vector env behind the SB3 adapter

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.after:
            raise KeyboardInterrupt
        return True


@pytest.mark.slow
def test_interrupted_sac_run_keeps_its_checkpoint_and_resumes(model_path: str, tmp_path: Path, capsys) -> None:
    """An interrupted SAC run leaves its last checkpoint (loadable agent and buffer) and closed envs; a rerun
    continues from it and says so, and a rerun with other settings is refused."""
    config = AgentConfig(model=model_path, algo="sac", start="bank", num_envs=2, total_timesteps=16, checkpoint_every=4,
                         learning_starts=4, sac=SACConfig(batch_size=8, buffer_size=64, features_dim=16),
                         eval_episodes=1, out=tmp_path, progress=False)
    interrupt = Interrupt(after=10)
    with pytest.raises(KeyboardInterrupt):
        train_in_dream(config, callback=interrupt)
    assert interrupt.vector_env.closed
    agent = SAC.load(tmp_path / AGENT_FILE, device="cpu")
    agent.load_replay_buffer(tmp_path / REPLAY_FILE)
    assert agent.num_timesteps == 8 and agent.replay_buffer.size() == 8 // 2  # checkpoints at 4 and 8 of 2 envs
    assert not list(tmp_path.glob(f"*{TEMP_SUFFIX}")) and not (tmp_path / REPORT_FILE).exists()
    interrupted = json.loads((tmp_path / SESSIONS_FILE).read_text())  # its training, up to the last checkpoint
    assert [(c["from"], c["to"]) for c in interrupted] == [(0, 8)] and interrupted[0]["seconds"] > 0
    assert [c["steps"] for c in interrupted[0]["checkpoints"]] == [4, 8]  # its memory at each save, kept

    with pytest.raises(ValueError, match=r"other settings.*learning_rate: 0.0003 vs 0.001"):
        train_in_dream(replace(config, sac=replace(config.sac, learning_rate=1e-3)))
    report = train_in_dream(replace(config, checkpoint_every=100), verbose=1)  # may change: it learns the same
    assert f"resuming {tmp_path / AGENT_FILE} at 8 of 16 dream steps" in capsys.readouterr().out
    assert (report["train"]["resumed_from"], report["train"]["timesteps"]) == (8, 16)
    resumed = SAC.load(tmp_path / AGENT_FILE, device="cpu")
    resumed.load_replay_buffer(tmp_path / REPLAY_FILE)
    assert resumed.num_timesteps == 16 and resumed.replay_buffer.size() == 16 // 2  # the saved buffer, continued

    extended = train_in_dream(replace(config, total_timesteps=24))  # a larger budget continues the finished run
    assert (extended["train"]["resumed_from"], extended["train"]["timesteps"]) == (16, 24)
    assert [(c["from"], c["to"]) for c in extended["train"]["sessions"]] == [(0, 8), (8, 16), (16, 24)]
    assert extended["train"]["sessions"][:2] == interrupted + report["train"]["sessions"][1:]
    assert extended["train"]["sessions"][2]["seconds"] == extended["train"]["seconds"]
    with open(tmp_path / CURVE_FILE, newline="") as f:  # every session's checkpoints, in order, once
        curve = list(csv.DictReader(f))
    assert [int(r["steps"]) for r in curve] == [4, 8, 16, 20, 24]
    assert all(0 <= float(r["dream_success"]) <= 1 for r in curve if r["dream_success"])
    evaluated = train_in_dream(replace(config, total_timesteps=24, eval_episodes=2))  # nothing left to train
    assert evaluated["train"]["sessions"] == extended["train"]["sessions"] and len(evaluated["agent"]["returns"]) == 2
    assert json.loads((tmp_path / RUN_FILE).read_text())["total_timesteps"] == 24
    with pytest.raises(ValueError, match=r"has trained 24 steps, more than total_timesteps=16"):
        train_in_dream(config)
    assert SAC.load(tmp_path / AGENT_FILE, device="cpu").num_timesteps == 24  # the refused rerun lost nothing


@pytest.mark.slow
def test_a_signal_saves_the_agent_at_the_next_rollout_and_the_rerun_resumes_there(model_path: str,
                                                                                  tmp_path: Path) -> None:
    """SIGINT during `gwm-gym agent` saves the agent and its buffer at the next rollout, as an uninterrupted run of as
    many steps holds them, names the agent file and exits 130; the rerun resumes there."""
    settings = dict(model=model_path, algo="sac", start="bank", num_envs=2, checkpoint_every=4, learning_starts=4,
                    sac=SACConfig(batch_size=8, buffer_size=64, features_dim=16), eval_episodes=1, progress=False)
    out = tmp_path / "cut"
    argv = ["--model", model_path, "--start", "bank", "--num-envs", "2", "--checkpoint-every", "4", "--learning-starts",
            "4", "--batch-size", "8", "--buffer-size", "64", "--features-dim", "16", "--eval-episodes", "1",
            "--no-progress", "--total-timesteps", "100000", "--out", str(out), "--verbose", "0"]
    assert tyro.cli(AgentArgs, args=argv).config == AgentConfig(**settings, total_timesteps=100_000, out=out)
    code, output = signalled([sys.executable, "-m", "gwm_gym", "agent", *argv],
                             lambda text: (out / SESSIONS_FILE).is_file(), signal.SIGINT, tmp_path / "log")
    assert code == 130, output
    assert f"gwm-gym: stopped by SIGINT: saved {out / AGENT_FILE}; rerun the same command to resume" in output
    cut = SAC.load(out / AGENT_FILE, device="cpu")
    cut.load_replay_buffer(out / REPLAY_FILE)
    steps = cut.num_timesteps
    assert steps >= 4 and steps % 2 == 0 and not (out / REPORT_FILE).exists()
    assert json.loads((out / SESSIONS_FILE).read_text())[-1]["to"] == steps

    train_in_dream(AgentConfig(**settings, total_timesteps=steps, out=tmp_path / "whole"))
    whole = SAC.load(tmp_path / "whole" / AGENT_FILE, device="cpu")
    whole.load_replay_buffer(tmp_path / "whole" / REPLAY_FILE)
    for key, value in whole.policy.state_dict().items():
        assert torch.equal(cut.policy.state_dict()[key], value), key
    assert np.array_equal(cut.replay_buffer.observations, whole.replay_buffer.observations)
    report = train_in_dream(AgentConfig(**settings, total_timesteps=steps + 4, out=out))
    assert (report["train"]["resumed_from"], report["train"]["timesteps"]) == (steps, steps + 4)


@pytest.mark.slow
def test_latent_sac_with_normed_critics_trains_and_resumes(model_path: str, tmp_path: Path) -> None:
    """critic_norm on a latent dream: the saved agent's critics (and their targets) put a LayerNorm after each
    hidden layer behind the latent set extractor, they have trained, and a rerun with a larger budget resumes them."""
    config = AgentConfig(model=model_path, obs_mode="latent", start="bank", num_envs=2, total_timesteps=12,
                         checkpoint_every=4, learning_starts=4, eval_episodes=1, out=tmp_path, progress=False,
                         sac=SACConfig(batch_size=8, buffer_size=64, features_dim=16, critic_norm=True))
    train_in_dream(config)
    agent = SAC.load(tmp_path / AGENT_FILE, device="cpu")
    assert isinstance(agent.policy, NormedCriticPolicy)
    assert isinstance(agent.critic.features_extractor, LatentExtractor)
    for critic in (agent.critic, agent.critic_target):
        for q_net in critic.q_networks:
            assert [type(m) for m in q_net] == [torch.nn.Linear, torch.nn.LayerNorm, torch.nn.ReLU] * 2 + [
                torch.nn.Linear]
    assert not torch.equal(agent.critic.qf0[0].weight, agent.critic_target.qf0[0].weight)
    extended = train_in_dream(replace(config, total_timesteps=16))
    assert (extended["train"]["resumed_from"], extended["train"]["timesteps"]) == (12, 16)
    assert isinstance(SAC.load(tmp_path / AGENT_FILE, device="cpu").policy, NormedCriticPolicy)


def test_a_privileged_critic_reads_the_state_and_its_actor_does_not() -> None:
    """The actor's extractor is built over the keys but ``state``: its actions do not move when the state does, the
    critics' values do; with critic_norm the critics are also normed."""
    space = gym.spaces.Dict({"latent": gym.spaces.Box(-np.inf, np.inf, (6, 4), np.float32),
                             "proprio": gym.spaces.Box(-np.inf, np.inf, (4,), np.float64),
                             "state": gym.spaces.Box(-np.inf, np.inf, (39,), np.float64)})
    actions = gym.spaces.Box(-1, 1, (4,), np.float32)
    torch.manual_seed(0)
    kwargs = {"features_extractor_class": ModesExtractor, "features_extractor_kwargs": {"features_dim": 8}}
    for policy_class in (PrivilegedCriticPolicy, NormedPrivilegedCriticPolicy):
        policy = policy_class(space, actions, lambda _: 1e-3, **kwargs)
        assert set(policy.actor.features_extractor.extractors) == {"latent", "proprio"}
        assert set(policy.critic.features_extractor.extractors) == {"latent", "proprio", "state"}
        assert isinstance(policy.critic, NormedCritic) == (policy_class is NormedPrivilegedCriticPolicy)
        obs = {k: torch.as_tensor(v.sample()[None]).float().repeat(3, *([1] * len(v.shape))) for k, v in
               space.spaces.items()}
        moved = {**obs, "state": obs["state"] + torch.randn_like(obs["state"])}
        torch.testing.assert_close(policy.actor(moved, deterministic=True), policy.actor(obs, deterministic=True))
        act = policy.actor(obs, deterministic=True)
        assert not torch.allclose(policy.critic(moved, act)[0], policy.critic(obs, act)[0])


@pytest.mark.slow
def test_a_latent_sac_with_a_privileged_critic_trains_in_the_dream_and_acts_in_the_real_twin(
        model_path: str, tmp_path: Path) -> None:
    config = AgentConfig(model=model_path, obs_mode=("latent", "proprio", "state"), start="bank", num_envs=2,
                         total_timesteps=12, checkpoint_every=4, learning_starts=4, eval_episodes=1, out=tmp_path,
                         progress=False, sac=SACConfig(batch_size=8, buffer_size=64, features_dim=16, critic_norm=True,
                                                       privileged_critic=True))
    report = train_in_dream(config)
    agent = SAC.load(tmp_path / AGENT_FILE, device="cpu")
    assert isinstance(agent.policy, NormedPrivilegedCriticPolicy) and len(report["agent"]["returns"]) == 1
    assert "state" not in agent.actor.features_extractor.extractors
    assert report["config"]["privileged_critic"] is True


def test_agent_without_its_run_settings_is_not_resumed(tmp_path: Path) -> None:
    """An out holding an agent.zip but no run.json is refused rather than overwritten or resumed unchecked."""
    (tmp_path / AGENT_FILE).write_bytes(b"an agent of unknown settings")
    with pytest.raises(ValueError, match=f"holds {AGENT_FILE} but no {RUN_FILE}"):
        train_in_dream(AgentConfig(out=tmp_path))


def test_modes_extractor_concatenates_each_modes_features() -> None:
    """A Dict of modes gets each mode's extractor (state flattened) and their features side by side."""
    space = gym.spaces.Dict({"latent": SPACES["latent"], "state": gym.spaces.Box(-np.inf, np.inf, (39,), np.float64)})
    assert policy_for(("latent", "state")) == "MultiInputPolicy" and policy_for("state") == "MlpPolicy"
    assert policy_kwargs_for("state") == {}
    kwargs = policy_kwargs_for(("latent", "state"), features_dim=32)
    extractor = kwargs["features_extractor_class"](space, **kwargs["features_extractor_kwargs"])
    obs = {"latent": torch.rand(5, 16, 4), "state": torch.rand(5, 39)}
    features = extractor(obs)
    assert features.shape == (5, 32 + 39) and extractor.features_dim == 32 + 39
    torch.testing.assert_close(features[:, 32:], obs["state"])


@pytest.mark.parametrize("obs_mode", [("rgb", "state"), ("latent", "state"), "state"])
def test_sac_learns_a_few_steps_on_dict_and_state_dreams(model_path: str, obs_mode) -> None:
    """SB3 SAC (MultiInputPolicy on a Dict dream, MlpPolicy on state) trains through the adapter and acts."""
    venv = dream_vec(model_path, num_envs=2, obs_mode=obs_mode)
    agent = SAC(policy_for(obs_mode), venv, policy_kwargs=policy_kwargs_for(obs_mode, features_dim=16),
                learning_starts=4, batch_size=8, buffer_size=64, seed=0, device="cpu")
    agent.learn(HORIZON + 4)  # through an autoreset, whose terminal observations are dicts
    assert agent.num_timesteps == HORIZON + 4 and agent.replay_buffer.size() > 0
    obs = venv.reset()
    actions, _ = agent.predict(obs, deterministic=True)
    assert actions.shape == (2, 4) and np.all(np.abs(actions) <= 1)
    venv.close()


def test_agent_trains_in_the_real_twin_itself(model_path: str, tmp_path: Path) -> None:
    """``world="real"`` trains on real twins (the bare simulator behind a state observation) instead of dreams:
    the training envs are capture-free real envs, every real episode ends at the horizon, and the report says
    "real"."""
    config = AgentConfig(model=model_path, algo="ppo", obs_mode="state", world="real", num_envs=4,
                         total_timesteps=256, n_steps=32, sac=SACConfig(batch_size=64), eval_episodes=1,
                         checkpoint_every=128,
                         out=tmp_path, progress=False)
    seen = Interrupt(after=10**9)  # never interrupts; keeps the vector env it trained on
    report = train_in_dream(config, callback=seen)
    envs = [env.unwrapped for env in seen.vector_env.envs]
    assert len(envs) == 4 and all(isinstance(env, RealEnv) and not env.capture for env in envs)
    assert seen.vector_env.closed
    assert report["world"] == "real" and json.loads((tmp_path / REPORT_FILE).read_text())["world"] == "real"
    assert report["train"]["timesteps"] == 256 and report["train"]["episodes"] == 256 // HORIZON
    assert np.isfinite(report["train"]["mean_return"]) and len(report["agent"]["returns"]) == 1
    assert PPO.load(tmp_path / AGENT_FILE, device="cpu").num_timesteps == 256
