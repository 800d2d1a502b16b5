"""Benchmark: process memory of the batched dream under repeated branching from a real twin and long runs.

    python bench/memory.py                                  # shipped reach-v3 model, 16 envs
    python bench/memory.py --num-envs 4 --branches 100 --steps 2000

Both loops are what model-based RL and planning do thousands of times; the resident set size (RSS) is read
after a warm-up (the baseline, in the same process) and at the end, and the growth is reported per branch and
per 1000 batched steps. Flat memory shows as a growth near zero, whatever the model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import tyro

import gwm_gym  # noqa: F401 - registers the IDs
from gwm_gym.device import rss_mb


@dataclass
class Args:
    task: str = "reach-v3"
    """task with a model"""
    model: str | None = None
    """checkpoint path or shipped name; default the task's shipped model"""
    num_envs: int = 16
    """dream batch size"""
    branches: int = 30
    """vector resets from the real twin (every env branched each time)"""
    steps: int = 500
    """batched dream steps with same-step autoresets (the protocol's 100-step episodes)"""
    warmup: int = 3
    """untimed branches / steps before the baseline is read"""
    threads: int = 2
    """torch threads"""


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    kw = {"task": args.task, "obs_mode": "latent", "model": args.model}
    real = gym.make("GWMReal-MetaWorld-v0", **kw)
    envs = gym.make_vec("GWMDream-MetaWorld-v0", num_envs=args.num_envs, **{**kw, "model": real.unwrapped.model})
    real.reset(seed=0)
    rng = np.random.default_rng(0)

    def actions() -> np.ndarray:
        return rng.uniform(-1, 1, envs.action_space.shape).astype(np.float32)

    for _ in range(args.warmup):
        envs.reset(seed=0, options={"from_real": real})
    base, start = rss_mb(), time.perf_counter()
    for k in range(args.branches):
        real.step(actions()[0])
        envs.reset(seed=k, options={"from_real": real})
        envs.step(actions())
    branch_mb, branch_s = rss_mb() - base, time.perf_counter() - start

    envs.reset(seed=0)
    for _ in range(args.warmup):
        envs.step(actions())
    base, start = rss_mb(), time.perf_counter()
    for _ in range(args.steps):
        envs.step(actions())
    steps_mb, steps_s = rss_mb() - base, time.perf_counter() - start
    envs.close()
    real.close()

    threads = torch.get_num_threads()
    print(f"{args.task}, {args.num_envs} dream envs, torch threads {threads}, RSS now {rss_mb():.0f} MiB\n")
    print("| loop | count | seconds | RSS growth (MiB) | per unit (MiB) |\n|---|---|---|---|---|")
    print(f"| branch from real | {args.branches} | {branch_s:.1f} | {branch_mb:.1f} | "
          f"{branch_mb / max(args.branches, 1):.3f} per branch |")
    print(f"| batched steps | {args.steps} | {steps_s:.1f} | {steps_mb:.1f} | "
          f"{1000 * steps_mb / max(args.steps, 1):.2f} per 1000 steps |")


if __name__ == "__main__":
    main(tyro.cli(Args))
