"""Benchmark: resident memory of a frame-mode MBPO loop (``--obs-mode latent``) once its buffers are full.

    python bench/mbpo_memory.py                                  # shipped reach-v3 model, 1 torch thread
    python bench/mbpo_memory.py --loop.total-steps 8000 --loop.buffer-size 2000

The loop's stores are capped small so that they fill early: SAC's buffer of real transitions and the real episodes
the loop keeps for its dreams and model updates (both ``buffer_size`` real steps) and the buffer of imagined
transitions (``imagined_buffer_size``). The loop then runs on, and each evaluation row of its ``progress.csv``
records the process's resident memory (``rss_mb``). Reported: the RSS at the first row with every store full (the
baseline), and the growth per 1000 real steps after it, as the least-squares slope over those rows and as the
median of their consecutive growths; flat memory shows as both near zero. The default settings (5000 real steps)
run in about six minutes with one torch thread on a 2-core x86_64 CPU shared with other jobs; the real twin's capture
and encoding take most of it.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import tyro

from gwm_gym.agents.mbpo import MBPOConfig, run_mbpo
from gwm_gym.agents.sac_config import SACConfig
from gwm_gym.finetune import UpdateConfig


def small_loop() -> MBPOConfig:
    """A latent loop on reach-v3's shipped model whose stores fill within its first 1000 real steps."""
    return MBPOConfig(task="reach-v3", obs_mode="latent", total_steps=5000, seed_steps=200,
                      imagined_buffer_size=64, rollouts=4, rollout_horizon=2, updates_per_step=1,
                      model_update_every=20, model_update=UpdateConfig(batch=8, dynamics_batch=4),
                      sac=SACConfig(buffer_size=500, batch_size=64, features_dim=32), eval_every=200, eval_episodes=1,
                      progress=False)


@dataclass
class Args:
    loop: MBPOConfig = field(default_factory=small_loop)
    """the loop (any ``gwm-gym mbpo`` setting); ``--loop.out`` keeps its files, by default in a temporary folder
    removed after"""


def main(args: Args) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        loop = args.loop if args.loop.out is not None else replace(args.loop, out=Path(tmp) / "run")
        start = time.perf_counter()
        torch.set_num_threads(loop.threads)
        rows = run_mbpo(loop)["rows"]
        seconds = time.perf_counter() - start
    steps = np.array([r["real_steps"] for r in rows], float)
    rss = np.array([r["rss_mb"] for r in rows], float)
    full = [r["real_steps"] >= loop.sac.buffer_size and r["imagined"] >= loop.imagined_buffer_size for r in rows]
    if not any(full[:-2]):
        raise SystemExit(f"the stores fill too late for a slope: raise --loop.total-steps above {steps[-1]:.0f}")
    first = full.index(True)
    after_steps, after_rss = steps[first:], rss[first:]
    slope = 1000 * np.polyfit(after_steps, after_rss, 1)[0]
    median = 1000 * np.median(np.diff(after_rss) / np.diff(after_steps))

    print(f"{loop.task}, obs_mode {loop.obs_mode}, model {loop.model or 'shipped'}, torch threads {loop.threads}, "
          f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), {seconds:.0f} s\n")
    print(f"stores: real buffer and kept episodes {loop.sac.buffer_size} real steps, imagined buffer "
          f"{loop.imagined_buffer_size}; all full at {after_steps[0]:.0f} real steps\n")
    print("| real steps | " + " | ".join(f"{s:.0f}" for s in steps) + " |\n|---|" + "---|" * len(steps))
    print("| RSS (MiB) | " + " | ".join(f"{m:.0f}" for m in rss) + " |\n")
    print("| after the fill | RSS at fill (MiB) | real steps | growth (MiB) | slope (MiB / 1000 steps) | median "
          "(MiB / 1000 steps) |\n|---|---|---|---|---|---|")
    print(f"| {len(after_steps)} rows | {after_rss[0]:.1f} | {after_steps[-1] - after_steps[0]:.0f} | "
          f"{after_rss[-1] - after_rss[0]:+.1f} | {slope:+.2f} | {median:+.2f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
