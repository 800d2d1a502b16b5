"""Benchmark: what a dream reset costs, from a fresh real layout (``start="real"``) against the checkpoint's bank.

    python bench/resets.py                                  # shipped reach-v3 model, latent observations
    python bench/resets.py --obs-mode rgb --model runs/models/reach-v3
    python bench/resets.py --obs-mode state --model runs/models/reach-v3-r    # a dream that draws no frames

A ``start="real"`` reset resets the hidden real twin (MetaWorld), captures and reconstructs its frame and encodes
it; a ``"bank"`` reset copies a stored start. Both then render the appearance memory's start frame. Each start is
timed without and with ``render_mode="rgb_array"``: a state dream of a model whose transition and reward head read
the state alone draws no frames without it, so its hidden twin captures nothing and nothing is encoded or rendered.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import gymnasium as gym
import torch
import tyro

import gwm_gym  # noqa: F401 - registers the IDs


@dataclass
class Args:
    task: str = "reach-v3"
    """task with a model"""
    model: str | None = None
    """checkpoint path or shipped name; default the task's shipped model"""
    obs_mode: str = "latent"
    """observation mode of the dream"""
    resets: int = 20
    """timed resets per start (after 2 warm-up resets, the first of which makes the hidden twin)"""
    threads: int = 2
    """torch threads"""


def median_reset_ms(env: gym.Env, resets: int) -> float:
    """Median wall time of ``env.reset(seed=k)``, milliseconds."""
    for seed in range(2):
        env.reset(seed=seed)
    times = []
    for seed in range(resets):
        start = time.perf_counter()
        env.reset(seed=100 + seed)
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    print(f"{args.task}, obs_mode={args.obs_mode}, torch threads {torch.get_num_threads()}\n")
    print("| start | render_mode | draws frames | median ms per reset |\n|---|---|---|---|")
    for start in ("real", "bank"):
        for render_mode in (None, "rgb_array"):
            env = gym.make("GWMDream-MetaWorld-v0", task=args.task, obs_mode=args.obs_mode, model=args.model,
                           start=start, render_mode=render_mode)
            drawn = env.unwrapped._batch.draw_frames
            print(f"| {start} | {render_mode} | {drawn} | {median_reset_ms(env, args.resets):.1f} |")
            env.close()


if __name__ == "__main__":
    main(tyro.cli(Args))
