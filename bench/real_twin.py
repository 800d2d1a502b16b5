"""Benchmark: steps/s of the real twin (``GWMReal-<family>-v0`` through ``gym.make``) against the family's own
simulator env in the same process, interleaved round by round, medians of rounds.

    python bench/real_twin.py                                     # reach-v3 and FetchReach-v4, state observations
    python bench/real_twin.py --tasks push-v3 --obs-modes state rgb latent

Per round each env takes ``steps`` random actions (resetting at episode ends). "own env" is the family's simulator
env itself (MetaWorld's ``SawyerXYZEnv``, gymnasium-robotics' Fetch env) stepped once per action; "own env x
repeat" steps it ``action_repeat`` times per action, the simulated time of one twin step, so that ratio compares
equal work. Run it with ``PYTHONPATH=<an older checkout>`` to time that checkout's twin with the same script.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import tyro

import gwm_gym
from gwm_gym.capture import CaptureConfig, family_of
from gwm_gym.envs import env_ids


@dataclass
class Args:
    tasks: tuple[str, ...] = ("reach-v3", "FetchReach-v4")
    """tasks (each with a shipped or given model)"""
    obs_modes: tuple[str, ...] = ("state",)
    """observation modes of the twin"""
    steps: int = 200
    """steps per env per round"""
    rounds: int = 5
    """interleaved rounds (median reported)"""
    threads: int = 1
    """torch threads"""


def own_env(task: str, protocol: dict) -> tuple[object, int, int]:
    """The family's simulator env of ``task`` as the model's capture ``protocol`` sets it up, reset; its action
    repeat and its episode length in simulator steps."""
    camera_task = family_of(task).make(CaptureConfig(task=task, **protocol))
    camera_task.reset(seed=0)
    config = camera_task.config
    return camera_task._raw, config.action_repeat, config.max_episode_steps * config.action_repeat


class OwnEnv:
    """The family's simulator env stepped ``repeat`` times per action, reset before its episode would end."""

    def __init__(self, raw: object, repeat: int, horizon: int) -> None:
        self.raw, self.repeat, self.horizon, self.t = raw, repeat, horizon, 0

    def step(self, action: np.ndarray) -> None:
        if self.t + self.repeat > self.horizon:
            self.raw.reset()
            self.t = 0
        for _ in range(self.repeat):
            self.raw.step(action)
        self.t += self.repeat


class Twin:
    """The real twin, reset at its episode ends."""

    def __init__(self, env: gym.Env) -> None:
        self.env = env
        env.reset(seed=0)

    def step(self, action: np.ndarray) -> None:
        _, _, terminated, truncated, _ = self.env.step(action)
        if terminated or truncated:
            self.env.reset()


def rate(env: OwnEnv | Twin, rng: np.random.Generator, steps: int) -> float:
    """Steps/s of ``steps`` random actions."""
    start = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, 4).astype(np.float32))
    return steps / (time.perf_counter() - start)


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    print(f"gwm_gym from {gwm_gym.__file__}, {args.steps} steps a round, {args.rounds} rounds, medians\n")
    print("| task | obs_mode | own env steps/s | twin steps/s | twin / own env | twin / own env x repeat |\n"
          "|---|---|---|---|---|---|")
    for task in args.tasks:
        protocol = gwm_gym.load(task).config.protocol
        (raw, repeat, horizon), (raw2, _, _) = own_env(task, protocol), own_env(task, protocol)
        envs = {"own": OwnEnv(raw, 1, horizon), "repeat": OwnEnv(raw2, repeat, horizon)}
        for mode in args.obs_modes:
            envs["twin"] = Twin(gym.make(env_ids(task)[1], task=task, obs_mode=mode))
            rng = np.random.default_rng(0)
            rates: dict[str, list[float]] = {name: [] for name in envs}
            for _ in range(args.rounds):
                for name, env in envs.items():
                    rates[name].append(rate(env, rng, args.steps))
            own, per_repeat, real = (statistics.median(rates[k]) for k in ("own", "repeat", "twin"))
            print(f"| {task} | {mode} | {own:.0f} | {real:.1f} | {real / own:.3f} | {real / per_repeat:.3f} |")
            envs["twin"].env.close()
        raw.close()
        raw2.close()


if __name__ == "__main__":
    main(tyro.cli(Args))
