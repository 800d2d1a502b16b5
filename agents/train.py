"""``gwm-gym agent``: train an SB3 agent in the batched dream, then score it and a random policy in the real twin.

Dimensions: B dream envs.

The story: load the world model once; B dreams advance in one batched model call per step behind
:class:`~gwm_gym.agents.vec_env.DreamVecEnv`; SAC or PPO learns from the dream's predicted rewards; the
agent then plays ``eval_episodes`` episodes of the real MetaWorld task through the same observation
pipeline, and a uniform random policy plays the same layouts (same seeds) as the floor. ``<out>`` receives
``report.json``, the agent (``agent.zip``, loadable with ``SAC.load`` / ``PPO.load``) and a GIF of the
agent's first real episode.
"""

from __future__ import annotations

import importlib.util
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch
import tyro
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import VecMonitor

from gwm_gym.agents.extractors import policy_kwargs_for
from gwm_gym.agents.vec_env import DreamVecEnv
from gwm_gym.envs import DREAM_ID, REAL_ID
from gwm_gym.envs.compare import write_video
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import OBS_MODES

ALGOS = ("sac", "ppo")
REPORT_FILE = "report.json"
AGENT_FILE = "agent.zip"
VIDEO_FILE = "real_episode.gif"


@dataclass
class AgentConfig:
    """An agent trained in a task's dream and evaluated in its real twin."""

    task: str = "reach-v3"
    """MetaWorld task"""
    model: str | None = None
    """world-model checkpoint path or shipped name; default the task's shipped model"""
    algo: str = "sac"
    """SB3 algorithm: "sac" or "ppo\""""
    obs_mode: str = "latent"
    """observation: "rgb" (NatureCNN), "splat" or "latent" (pooled set extractors)"""
    num_envs: int = 16
    """dream envs stepped as one batch"""
    total_timesteps: int = 50_000
    """dream transitions to train on (all envs together)"""
    eval_episodes: int = 10
    """real-twin episodes for the agent and, on the same seeds, for the random policy"""
    seed: int = 0
    """seed of the agent, the dreams and the evaluation layouts"""
    out: Path | None = None
    """output directory; default runs/agents/<task>-<algo>-<obs_mode>"""
    device: str = "cpu"
    """torch device of the agent"""
    threads: int = 1
    """torch CPU threads"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    batch_size: int = 256
    """minibatch size"""
    gamma: float = 0.99
    """discount factor"""
    features_dim: int = 128
    """width of the features extractor's output"""
    n_steps: int = 64
    """PPO: steps per env between updates (a rollout is n_steps x num_envs transitions)"""
    buffer_size: int = 100_000
    """SAC: replay buffer transitions"""
    learning_starts: int = 1_000
    """SAC: transitions collected before the first update"""
    gradient_steps: int = 1
    """SAC: gradient steps per batched dream step (-1: one per transition)"""
    progress: bool = True
    """show SB3's progress bar (needs rich and tqdm; off when rich is missing)"""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {self.obs_mode!r}")
        counts = {"num_envs": self.num_envs, "total_timesteps": self.total_timesteps, "threads": self.threads,
                  "eval_episodes": self.eval_episodes, "batch_size": self.batch_size, "n_steps": self.n_steps,
                  "features_dim": self.features_dim, "buffer_size": self.buffer_size}  # fmt: skip
        small = {k: v for k, v in counts.items() if v < 1}
        if small:
            raise ValueError(f"these must be >= 1: {small}")
        if self.learning_starts < 0 or self.gradient_steps == 0 or self.gradient_steps < -1:
            raise ValueError(
                f"learning_starts must be >= 0 and gradient_steps >= 1 or -1, got {self.learning_starts}, "
                f"{self.gradient_steps}"
            )
        if not self.learning_rate > 0 or not 0 < self.gamma <= 1:
            raise ValueError(f"need learning_rate > 0 and 0 < gamma <= 1, got {self.learning_rate}, {self.gamma}")

    @property
    def run_dir(self) -> Path:
        """``out``, or runs/agents/<task>-<algo>-<obs_mode> when it is unset.

        Resolved here, not in ``__post_init__``: the CLI builds the config from a default instance, whose
        resolved directory would ignore the ``--task``, ``--algo`` and ``--obs-mode`` given after it.
        """
        return Path(self.out) if self.out is not None else Path("runs/agents") / f"{self.task}-{self.algo}-{self.obs_mode}"


@dataclass
class AgentArgs:
    """Train an SB3 agent in the dream, then evaluate it against a random policy in the real twin."""

    config: tyro.conf.OmitArgPrefixes[AgentConfig] = field(default_factory=AgentConfig)
    """task, world model, algorithm, budget and evaluation"""
    verbose: int = 1
    """SB3 log level: 0 quiet, 1 training statistics (time/fps: dream transitions per second)"""


def train_in_dream(config: AgentConfig, verbose: int = 0) -> dict[str, Any]:
    """Train in the dream, evaluate in the real twin, write ``<out>/report.json``; returns the report.

    Args:
        config: the run.
        verbose: SB3 log level.

    Returns:
        The report: ``train`` (timesteps, seconds, ``steps_per_s``, the dream's mean episode return),
        ``agent`` and ``random`` (real-twin ``success_rate``, ``mean_return``, per-episode ``returns`` and
        ``successes``), ``eval_seeds``, ``out``, the written ``files`` and the config.
    """
    torch.set_num_threads(config.threads)
    out = config.run_dir
    out.mkdir(parents=True, exist_ok=True)
    world_model = resolve_model(config.task, config.model)

    # Train in the dream: B dreams, one batched world-model call per step.
    dream = VecMonitor(DreamVecEnv(gym.make_vec(DREAM_ID, num_envs=config.num_envs, task=config.task,
                                                obs_mode=config.obs_mode, model=world_model)))  # fmt: skip
    policy = "CnnPolicy" if config.obs_mode == "rgb" else "MlpPolicy"
    common = dict(learning_rate=config.learning_rate, batch_size=config.batch_size, gamma=config.gamma,
                  policy_kwargs=policy_kwargs_for(config.obs_mode, config.features_dim), seed=config.seed,
                  device=config.device, verbose=verbose)  # fmt: skip
    if config.algo == "sac":
        agent = SAC(policy, dream, buffer_size=config.buffer_size, learning_starts=config.learning_starts,
                    gradient_steps=config.gradient_steps, **common)  # fmt: skip
    else:
        agent = PPO(policy, dream, n_steps=config.n_steps, **common)
    start = time.perf_counter()
    agent.learn(config.total_timesteps, progress_bar=config.progress and _progress_bar_available())
    train_s = time.perf_counter() - start
    dream_returns = [float(e["r"]) for e in agent.ep_info_buffer]
    dream.close()
    agent.save(out / AGENT_FILE)

    # Evaluate in the real twin: the agent, then a random policy on the same layouts.
    real = gym.make(REAL_ID, task=config.task, obs_mode=config.obs_mode, model=world_model, render_mode="rgb_array")
    seeds = [config.seed + k for k in range(config.eval_episodes)]
    frames: list[np.ndarray] = []
    agent_result = run_real_episodes(real, lambda obs: agent.predict(obs, deterministic=True)[0], seeds, frames)
    real.action_space.seed(config.seed)
    random_result = run_real_episodes(real, lambda obs: real.action_space.sample(), seeds)
    fps = int(real.metadata["render_fps"])
    real.close()
    write_video(np.stack(frames), out / VIDEO_FILE, fps=fps, scale=1)

    report = {
        "task": config.task,
        "algo": config.algo,
        "obs_mode": config.obs_mode,
        "train": {
            "timesteps": int(agent.num_timesteps),
            "seconds": round(train_s, 2),
            "steps_per_s": round(agent.num_timesteps / train_s, 1),
            "dream_mean_return": float(np.mean(dream_returns)) if dream_returns else None,
            "dream_episodes": len(dream_returns),
        },
        "agent": agent_result,
        "random": random_result,
        "eval_seeds": seeds,
        "out": str(out),
        "files": {"agent": AGENT_FILE, "video": VIDEO_FILE},
        "config": asdict(config),
    }
    (out / REPORT_FILE).write_text(json.dumps(report, indent=1, default=str))
    return report


def run_real_episodes(
    env: gym.Env, act: Callable[[np.ndarray], np.ndarray], seeds: list[int], frames: list[np.ndarray] | None = None
) -> dict[str, Any]:
    """Play one episode per seed with ``act(obs) -> action``.

    Args:
        env: the real twin (any env whose info carries ``success``).
        act: the policy.
        seeds: the reset seed of each episode.
        frames: if given, receives ``env.render()`` of the first episode, from the reset on.

    Returns:
        ``success_rate`` (share of episodes with ``info["success"]`` at any step, as MetaWorld counts),
        ``mean_return`` (undiscounted real reward), and the per-episode ``returns`` and ``successes``.
    """
    returns, successes = [], []
    for k, seed in enumerate(seeds):
        obs, _ = env.reset(seed=seed)
        record = frames is not None and k == 0
        if record:
            frames.append(env.render())
        total, success, done = 0.0, False, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            total += float(reward)
            success = success or bool(info["success"])
            done = terminated or truncated
            if record:
                frames.append(env.render())
        returns.append(total)
        successes.append(success)
    return {"success_rate": float(np.mean(successes)), "mean_return": float(np.mean(returns)),
            "returns": returns, "successes": successes}  # fmt: skip


def run(args: AgentArgs) -> dict[str, Any]:
    """The ``agent`` subcommand: train, evaluate, print the summary; returns the report."""
    report = train_in_dream(args.config, verbose=args.verbose)
    train, agent, rand = report["train"], report["agent"], report["random"]
    print(f"trained {train['timesteps']} dream steps in {train['seconds']} s ({train['steps_per_s']} steps/s)")
    print(f"real twin, {len(report['eval_seeds'])} episodes: agent success {agent['success_rate']:.2f}, "
          f"return {agent['mean_return']:.1f}; random success {rand['success_rate']:.2f}, "
          f"return {rand['mean_return']:.1f}")  # fmt: skip
    print(f"wrote {Path(report['out']) / REPORT_FILE}")
    return report


def _progress_bar_available() -> bool:
    return all(importlib.util.find_spec(name) is not None for name in ("rich", "tqdm"))
