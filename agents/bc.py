"""``gwm-gym bc``: behaviour cloning of the scripted expert on a frozen world-model encoder (the GWM paper's use of its
features for imitation), on the VAE's latents, or on a CNN trained from scratch; scored in the real twin on held-out
layouts beside a random policy.

Dimensions: F frames of an episode, T = F - 1 steps, L context frames, P state inputs, D action dims, H history
steps.

The story: ``demos`` episodes of the task's scripted expert (with N(0, ``noise``^2) on its actions) are collected by
:func:`gwm_gym.data.collect` under the model's capture protocol, or reused (episodes 0 .. demos - 1 of ``data``,
each seeded by (seed, task, index) alone, so a larger dataset of the same seed holds a smaller one). Every step's
frame is encoded once (:class:`Encoder`); the policy (:mod:`gwm_gym.agents.bc_policy`) is fit by mean squared error
on the demonstrated actions: the expert is deterministic, and the noise on its actions has mean zero, so a
Gaussian's variance would only model that noise. The `imitation` library (1.0.1) pins gymnasium~=0.29 and
stable-baselines3~=2.2.1 where this package runs gymnasium 1.x and SB3 2.4+, so the supervised loop is written here.
Then the policy and a uniform random policy play the same real-twin layouts, drawn from a seed stream of their own
and checked to differ from every demonstration's. The twin's observations go through the same encoder
(:class:`PolicyObservation`) and Gymnasium's ``FrameStackObservation``, whose history is start-padded with the reset
frame as the training windows are (:func:`~gwm_gym.models.rollout.context_indices`).

What each encoder sees (``results.json`` records it as ``sees``). Every head gets the same state vector beside its
encoder's features: ``state="robot"`` the hand xyz and gripper opening, ``"dit"`` the whole robot and object state
that the shipped models' DiT is conditioned on, ``"none"`` nothing; ``goal`` adds the goal xyz, which the shipped
models' frames hide (``hide_goal``), so that without it no encoder can tell where reach-v3 must go.

- ``gwm``: :class:`~gwm_gym.models.features.GWMFeatures` of the twin's moment: the L context frames (every camera's
  RGB-D, reconstructed and VAE-encoded with the episode's anchors), the past actions, and the state (current and one
  simulator step before) that the state transition and the DiT read. That state is the simulator's only where every
  head gets it; its other parts (the objects, under ``"robot"``) are the model's state head reading the current frame.
- ``vae``: the current frame's latents (every camera's RGB-D, encoded with the episode's anchors), pooled over tokens
  as the GWM features are, or flattened.
- ``cnn``: the policy camera's 64x64 RGB of the current frame (no depth, one camera), through SB3's ``NatureCNN``
  trained end to end with the head.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
import tyro
from gymnasium.wrappers import FrameStackObservation
from torch import Tensor
from tqdm.auto import tqdm

import gwm_gym
from gwm_gym.agents.bc_policy import (
    BCPolicy,
    Encoder,
    GWMEncoder,
    ImageEncoder,
    PolicyConfig,
    PolicyInputs,
    PolicyObservation,
    VAEEncoder,
    bc_loss,
    save_policy,
    state_dims,
    state_parts,
)
from gwm_gym.agents.train import run_real_episodes
from gwm_gym.atomic import write_json_atomic
from gwm_gym.capture import family_of
from gwm_gym.config_json import json_record
from gwm_gym.data import CollectConfig, Episode, ExplorationConfig, ProtocolConfig, collect, episode_seeds, open_dataset
from gwm_gym.device import resolve_device
from gwm_gym.envs import REAL_ID
from gwm_gym.envs.models import resolve_model
from gwm_gym.interrupts import StopRequest
from gwm_gym.models.features import POOLS
from gwm_gym.models.rollout import context_indices
from gwm_gym.models.world_model import GaussianWorldModel

ENCODERS = ("gwm", "vae", "cnn")
STATE_INPUTS = ("robot", "dit", "none")
VAE_POOLS = (*POOLS, "flatten")
EVAL_STREAM = 2
"""the seed stream of the held-out layouts (:func:`gwm_gym.data.episode_seeds`; datasets use 0, state episodes 1)"""
RESULTS_FILE = "results.json"
POLICY_FILE = "policy.safetensors"


@dataclass
class BCConfig:
    """Behaviour cloning of a MetaWorld task's scripted expert on one encoder, scored in the real twin."""

    task: str = "reach-v3"
    """MetaWorld task"""
    demos: int = 10
    """expert demonstrations (episodes 0 .. demos - 1 of the dataset)"""
    encoder: Literal["gwm", "vae", "cnn"] = "gwm"
    """"gwm": the world model's DiT features after the first denoising step (frozen); "vae": its VAE's latents of the
    current frame (frozen); "cnn": a CNN on the policy camera's RGB, trained from scratch with the head"""
    pool: Literal["max_mean", "mean", "max", "flatten"] = "max_mean"
    """how the gwm and vae tokens become a vector ("flatten": vae only)"""
    state: Literal["robot", "dit", "none"] = "robot"
    """the state every head gets: "robot" hand xyz and gripper, "dit" all the robot and object state the DiT reads, both
    of the frame and one simulator step before; the gwm encoder reads the rest from its frames (state head)"""
    goal: bool = True
    """give every head the goal xyz (the shipped models' frames hide the goal)"""
    policy: tyro.conf.OmitArgPrefixes[PolicyConfig] = field(default_factory=PolicyConfig)
    """head ("mlp" or "transformer"), history H and network size"""
    steps: int = 3000
    """optimiser steps"""
    batch: int = 256
    """windows per step"""
    lr: float = 1e-3
    """AdamW learning rate (cosine decay to zero)"""
    noise: float = 0.1
    """std of the Gaussian noise on the expert's demonstrated actions (0: clean)"""
    seed: int = 1
    """seed of the demonstrations' layouts (collection seed; the shipped models trained on seed 0's), of the held-out
    layouts and of the training"""
    model: str | None = None
    """world model (shipped name or checkpoint path); default the task's shipped model"""
    data: Path | None = None
    """dataset of demonstrations, collected or extended there as needed; default <out>/demos"""
    eval_episodes: int = 20
    """held-out real-twin layouts, each played by the policy and by a random policy"""
    episode_steps: int | None = None
    """steps of every demonstration and evaluation episode; default the model's protocol's (MetaWorld: 100)"""
    out: Path = Path("runs/bc")
    """where results.json and policy.safetensors go"""
    workers: int = 1
    """collection worker processes"""
    device: str = "auto"
    """auto, cpu, cuda or cuda:N"""
    threads: int = 1
    """torch threads"""
    progress: bool = True
    """show progress bars"""

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.pool not in VAE_POOLS or (self.pool == "flatten" and self.encoder != "vae"):
            raise ValueError(f"pool must be one of {POOLS}, or 'flatten' for the vae encoder; got {self.pool!r} "
                             f"with encoder {self.encoder!r}")
        if self.state not in STATE_INPUTS:
            raise ValueError(f"state must be one of {STATE_INPUTS}, got {self.state!r}")
        family = family_of(self.task)  # an unknown task is refused with every family's tasks
        if family.name != "MetaWorld":
            raise ValueError(f"bc runs MetaWorld tasks ({REAL_ID}); {self.task!r} is a {family.name} task")
        if self.model is None and self.task not in gwm_gym.shipped_tasks():
            raise ValueError(f"no shipped model covers {self.task!r} (they cover {sorted(gwm_gym.shipped_tasks())}); "
                             "pass model= a checkpoint of it")
        if self.demos < 1:
            raise ValueError(f"demos must be >= 1, got {self.demos}")
        for name in ("steps", "batch", "eval_episodes", "workers", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0 or not self.noise >= 0:
            raise ValueError(f"need lr > 0 and noise >= 0, got {self.lr} and {self.noise}")
        if self.episode_steps is not None and self.episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1 or None, got {self.episode_steps}")


def make_encoder(config: BCConfig, model: GaussianWorldModel) -> Encoder:
    """The encoder ``config`` names, on ``model``."""
    if config.encoder == "gwm":
        return GWMEncoder(model, config.task, config.pool, state_dims(model.layout, config.state, config.goal))
    return VAEEncoder(model, config.pool) if config.encoder == "vae" else ImageEncoder(model)


# --- the job


def sees(config: BCConfig, model: GaussianWorldModel) -> dict[str, Any]:
    """What every encoder and head is given, for ``results.json``."""
    layout, dit, protocol = model.layout, model.config.dit, model.config.protocol
    kept = state_dims(layout, config.state, config.goal)
    read = state_dims(layout, "dit", goal=False)  # what the state transition and the DiT read
    cameras, hand = list(protocol["cameras"]), " and the hand xyz of the state" if model.config.vae.hand_tokens else ""
    return {
        "heads": {"state": config.state, "goal": config.goal, "state_dims": kept, "parts": state_parts(layout, kept)},
        "goal_in_frames": not protocol["hide_goal"],
        "gwm": {"frames": f"{dit.context_frames} context frames: RGB-D of cameras {cameras}, VAE-encoded{hand}",
                "past_actions": dit.action_history - 1,
                "state_from_simulator": state_parts(layout, [d for d in read if d in kept]),
                "state_from_frames": state_parts(layout, [d for d in read if d not in kept])},
        "vae": {"frames": f"the current frame: RGB-D of cameras {cameras}, VAE-encoded{hand}"},
        "cnn": {"frames": f"the current frame: RGB of camera {cameras[0]!r}"},
    }


def demonstrations(config: BCConfig, model: GaussianWorldModel) -> tuple[list[Episode], Path]:
    """Episodes 0 .. demos - 1 of the task in the dataset (collected there first where missing) and its root."""
    root = config.data or config.out / "demos"
    protocol = {**model.config.protocol}
    if config.episode_steps is not None:
        protocol["max_episode_steps"] = config.episode_steps
    exploration = ExplorationConfig(expert_noise_std=config.noise, random_episode_share=0.0, segment_share=0.0)
    collect(root, CollectConfig(tasks=(config.task,), episodes=config.demos, seed=config.seed, workers=config.workers,
                                capture=ProtocolConfig(**protocol), exploration=exploration), progress=config.progress)
    dataset = open_dataset(root)
    where = {(r.task, r.index): i for i, r in enumerate(dataset.records)}
    return [dataset[where[(config.task, k)]] for k in range(config.demos)], root


def training_windows(lengths: list[int], history: int) -> Tensor:
    """``[K, H]`` rows into the steps of episodes of ``lengths`` laid end to end: each step's last H steps, oldest
    first, the episode's first step repeated before its start (as ``FrameStackObservation`` pads)."""
    starts = np.cumsum([0, *lengths[:-1]])
    return torch.cat([int(s) + context_indices(torch.arange(n), history, 1)[0] for s, n in zip(starts, lengths)])


def fit_policy(policy: BCPolicy, frames: Tensor, states: Tensor, actions: Tensor, windows: Tensor, config: BCConfig,
               stop: StopRequest | None = None, saved: Path | None = None) -> dict[str, float]:
    """Fit ``policy`` to the demonstrations by :func:`~gwm_gym.agents.bc_policy.bc_loss` on random ``windows``.

    Args:
        policy: the policy, its inputs standardised already.
        frames: ``[N, *shape]`` every step's frame input. states: ``[N, P]``. actions: ``[N, D]``.
        windows: ``[K, H]`` rows of the training windows (:func:`training_windows`).
        config: steps, batch, lr, seed, progress.
        stop: checked between steps; a stop request raises there.
        saved: what stays on disk for a rerun (named in the stop).

    Returns:
        ``mse`` of the current step's action over every window and, as the floor a policy must beat,
        ``mean_action_mse`` of the demonstrations' mean action.

    Raises:
        Interrupted: ``stop`` was requested.
    """
    device = next(policy.parameters()).device
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.steps)
    generator = torch.Generator().manual_seed(config.seed)
    policy.train()
    with nullcontext() if stop is None else stop.at_boundaries():
        for _ in tqdm(range(config.steps), desc="bc fit", disable=not config.progress):
            rows = windows[torch.randint(len(windows), (config.batch,), generator=generator)]  # [B, H]
            loss = bc_loss(policy, frames[rows].to(device), states[rows].to(device), actions[rows].to(device))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            if stop is not None and stop.requested:
                raise stop.interrupted(saved)
    policy.eval()
    with torch.no_grad():
        errors = [(policy(frames[rows].to(device), states[rows].to(device))[:, -1].cpu() - actions[rows[:, -1]])
                  .square().mean(1) for rows in windows.split(1024)]
    target = actions[windows[:, -1]]
    return {"mse": float(torch.cat(errors).mean()), "mean_action_mse": float((target - target.mean(0)).square().mean())}


def play(env: gym.Env, act: Callable[[Any], np.ndarray], seeds: list[int], desc: str, progress: bool) -> dict[str, Any]:
    """:func:`~gwm_gym.agents.train.run_real_episodes` one seed at a time, under a progress bar."""
    runs = [run_real_episodes(env, act, [seed]) for seed in tqdm(seeds, desc=desc, disable=not progress)]
    returns, successes = [r["returns"][0] for r in runs], [r["successes"][0] for r in runs]
    return {"success_rate": float(np.mean(successes)), "mean_return": float(np.mean(returns)), "returns": returns,
            "successes": successes}


def held_out_seeds(config: BCConfig, env: gym.Env, demos: list[Episode]) -> list[int]:
    """The twin's reset seeds of the evaluation, from :data:`EVAL_STREAM`; their layouts checked against the demos'.

    Raises:
        RuntimeError: a layout equals a demonstration's.
    """
    seeds = [episode_seeds(config.seed, config.task, k, EVAL_STREAM)[0] for k in range(config.eval_episodes)]
    seen = np.stack([d.layout for d in demos])
    for seed in seeds:
        env.reset(seed=seed)
        if np.isclose(seen, env.unwrapped.real.layout).all(axis=1).any():
            raise RuntimeError(f"evaluation seed {seed} gives a demonstration's layout")
    return seeds


def bc(config: BCConfig, stop: StopRequest | None = None) -> dict[str, Any]:
    """Collect (or reuse) the demonstrations, encode them, fit the policy, and score it and a random policy in the real
    twin on held-out layouts; writes ``<out>/policy.safetensors`` and ``<out>/results.json``.

    Returns:
        The report written to ``results.json``: ``policy`` and ``random`` (real-twin ``success_rate``,
        ``mean_return``, per-episode ``returns`` and ``successes``), ``train`` (``mse``, ``mean_action_mse``, windows,
        steps), ``demos`` (episodes, steps, their success rate, the dataset root), ``features`` (one step's input
        shape, encoding ms per frame), ``sees``, ``eval_seeds``, ``seconds`` per part (collect, encode, train, eval,
        random, total), ``files`` and ``config``.

    Raises:
        ValueError: the model or dataset does not fit (a dataset of other settings names them).
        Interrupted: ``stop`` was requested during training (the demonstrations stay for a rerun).
    """
    started, seconds = time.perf_counter(), {}
    device = resolve_device(config.device)
    model = resolve_model(config.task, config.model, str(device))
    dims = state_dims(model.layout, config.state, config.goal)
    encoder = make_encoder(config, model)

    clock = time.perf_counter()
    demos, root = demonstrations(config, model)
    seconds["collect"] = time.perf_counter() - clock

    clock = time.perf_counter()
    encoded = [encoder.episode(d) for d in tqdm(demos, desc=f"encode ({config.encoder})", disable=not config.progress)]
    frames = torch.cat(encoded)  # [N, *shape]
    seconds["encode"] = time.perf_counter() - clock
    states = torch.from_numpy(np.concatenate([d.obs[: d.num_steps, dims] for d in demos])).float()  # [N, P]
    actions = torch.from_numpy(np.concatenate([d.action for d in demos]))  # [N, D]
    windows = training_windows([d.num_steps for d in demos], config.policy.history)

    clock = time.perf_counter()
    with torch.random.fork_rng():
        torch.manual_seed(config.seed)
        inputs = PolicyInputs(tuple(encoder.shape), len(dims), actions.shape[1])
        policy = BCPolicy(config.policy, inputs).fit_inputs(frames, states).to(device)
    train = fit_policy(policy, frames, states, actions, windows, config, stop, root)
    seconds["train"] = time.perf_counter() - clock
    config.out.mkdir(parents=True, exist_ok=True)
    save_policy(policy, config.out / POLICY_FILE, {"bc": json_record(config), "state_dims": dims})

    limit = {"max_episode_steps": config.episode_steps} if config.episode_steps is not None else {}
    twin = gym.make(REAL_ID, task=config.task, model=model, obs_mode="state", capture=False, **limit)
    seeds = held_out_seeds(config, twin, demos)
    env = FrameStackObservation(PolicyObservation(
        gym.make(REAL_ID, task=config.task, model=model, obs_mode=encoder.obs_mode, **limit), encoder, dims),
        config.policy.history)

    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        batch = [torch.from_numpy(obs[k])[None].to(device) for k in ("frame", "state")]
        return policy.act(*batch)[0].cpu().numpy()

    clock = time.perf_counter()
    result = play(env, act, seeds, "bc policy", config.progress)
    seconds["eval"] = time.perf_counter() - clock
    clock = time.perf_counter()
    twin.action_space.seed(config.seed)
    random_result = play(twin, lambda obs: twin.action_space.sample(), seeds, "random policy", config.progress)
    seconds["random"] = time.perf_counter() - clock
    env.close()
    twin.close()
    seconds["total"] = time.perf_counter() - started

    report = {
        "task": config.task, "encoder": config.encoder, "head": config.policy.head,
        "policy": result, "random": random_result,
        "train": {**train, "windows": len(windows), "steps": config.steps},
        "demos": {"episodes": len(demos), "steps": len(actions), "data": str(root),
                  "success_rate": float(np.mean([d.success.any() for d in demos]))},
        "features": {"shape": list(encoder.shape), "ms_per_frame": 1000 * seconds["encode"] / len(actions)},
        "sees": sees(config, model), "eval_seeds": seeds, "seconds": {k: round(v, 2) for k, v in seconds.items()},
        "files": {"policy": POLICY_FILE}, "config": json_record(config),
    }
    write_json_atomic(config.out / RESULTS_FILE, report, indent=1)
    return report
