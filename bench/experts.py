"""Benchmark: how often each family's scripted expert (the data collection's behaviour policy, noise-free) solves
its task in the real env, and how often a uniform random policy does on the same layouts.

    python bench/experts.py                                          # FetchReach, FetchPush, FetchPickAndPlace
    python bench/experts.py --tasks reach-v3 button-press-topdown-v3 --seeds 0 20

Success is counted as each family's agents are scored (:func:`gwm_gym.agents.train.run_real_episodes`): at any
step for MetaWorld, at the episode's last step for a goal-conditioned family (Fetch). No frames are captured.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import tyro

from gwm_gym.agents.train import run_real_episodes
from gwm_gym.capture import family_of
from gwm_gym.envs import env_ids


@dataclass
class Args:
    tasks: tuple[str, ...] = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4")
    """tasks of any family with a scripted expert"""
    seeds: tuple[int, int] = (0, 30)
    """the layouts' seeds: first, and how many"""


def score(task: str, seeds: list[int]) -> tuple[dict, dict, float]:
    """The expert's and a random policy's results on ``seeds`` (see ``run_real_episodes``), and the seconds taken."""
    expert = family_of(task).expert(task)
    env = gym.make(env_ids(task)[1], task=task, obs_mode="state", capture=False)
    start = time.perf_counter()
    try:
        solved = run_real_episodes(env, lambda obs: np.clip(expert(env.unwrapped.last_state), -1, 1), seeds)
        env.action_space.seed(seeds[0])
        chance = run_real_episodes(env, lambda obs: env.action_space.sample(), seeds)
    finally:
        env.close()
    return solved, chance, time.perf_counter() - start


def main(args: Args) -> None:
    first, count = args.seeds
    seeds = list(range(first, first + count))
    print("| task | expert success | random success | expert return | random return | seconds |")
    print("|---|---|---|---|---|---|")
    for task in args.tasks:
        solved, chance, seconds = score(task, seeds)
        print(f"| {task} | {sum(solved['successes'])}/{count} | {sum(chance['successes'])}/{count} | "
              f"{solved['mean_return']:.1f} | {chance['mean_return']:.1f} | {seconds:.1f} |")
    print(f"\nseeds {first}-{first + count - 1}")


if __name__ == "__main__":
    main(tyro.cli(Args))
