"""Benchmark: dataset collection frames/s with 1 and 2 workers, and reconstruction scenes/s.

    python bench/capture.py                      # defaults: reach-v3, 4 episodes x 50 steps per run
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import torch
import tyro

from gwm_gym.capture import CaptureConfig, MetaWorldTask
from gwm_gym.data import CollectConfig, ProtocolConfig, collect
from gwm_gym.reconstruct import PixelAlignedReconstructor, ReconstructConfig


@dataclass
class Args:
    task: str = "reach-v3"
    """task to collect and reconstruct"""
    episodes: int = 4
    """episodes per collection run"""
    steps: int = 50
    """agent steps per episode"""
    workers: tuple[int, ...] = (1, 2)
    """worker counts to compare"""
    scenes: int = 30
    """frames reconstructed per timing"""
    repeats: int = 5
    """timed repeats of the reconstruction (median reported)"""


def main(args: Args) -> None:
    torch.set_num_threads(1)
    print(f"## collection ({args.task}, {args.episodes} episodes x {args.steps + 1} frames, 2 views 64x64)\n")
    print("| workers | frames/s | ratio to 1 worker |\n|---|---|---|")
    base = None
    for workers in args.workers:
        config = CollectConfig(
            tasks=(args.task,), episodes=args.episodes, workers=workers,
            capture=ProtocolConfig(max_episode_steps=args.steps),
        )
        with tempfile.TemporaryDirectory() as root:
            start = time.perf_counter()
            collect(root, config, progress=False)
            fps = args.episodes * (args.steps + 1) / (time.perf_counter() - start)  # includes worker start-up
        base = base or fps
        print(f"| {workers} | {fps:.1f} | {fps / base:.2f} |")

    env = MetaWorldTask(CaptureConfig(task=args.task))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(args.scenes):
        env.step(rng.uniform(-1, 1, 4))
        frames.append(env.capture())
    env.close()
    print(f"\n## reconstruction ({args.scenes} frames, 2 views, one thread, median of {args.repeats})\n")
    print("| reconstructor | scenes/s |\n|---|---|")
    for name, config in [("pixel-aligned, all foreground", ReconstructConfig()),
                         ("pixel-aligned + FPS to 2048", ReconstructConfig(num_gaussians=2048)),
                         ("pixel-aligned + FPS to 1024", ReconstructConfig(num_gaussians=1024))]:
        recon = PixelAlignedReconstructor(config.for_task(args.task))
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            for f in frames:
                recon(f.rgb, f.depth, f.camera)
            times.append(time.perf_counter() - start)
        print(f"| {name} | {args.scenes / statistics.median(times):.1f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
