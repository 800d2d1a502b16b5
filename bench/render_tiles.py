"""Benchmark: the rasterizer's tile size and depth chunk on a dream's own frames, forward and forward+backward.

    python bench/render_tiles.py --model runs/models/bptd-hand3k-target10k --task button-press-topdown-v3
    python bench/render_tiles.py --settings 8,32 4,8 4,16                  # tile_size,depth_chunk pairs

Both settings only schedule the same maths (which Gaussians each tile composites, and how many per step), so the
frames agree to float rounding; the first setting is the baseline that each other's largest difference (linear
colour, and 8-bit levels) is reported against. Timed in interleaved rounds, medians: the policy camera's frames of
``num_envs`` dreams after a few random steps (forward, as the rgb dreams draw them), and both capture views of
``train_scenes`` of them with gradients (forward+backward, as the VAE's render loss draws them).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import tyro

from gwm_gym.render import rasterize
from gwm_gym.splats import Gaussians


@dataclass
class Args:
    model: str = "reach-v3"
    task: str = "reach-v3"
    settings: tuple[str, ...] = ("8,32", "8,16", "8,8", "4,16", "4,8", "4,4")
    """tile_size,depth_chunk pairs; the first is the baseline"""
    num_envs: int = 32
    train_scenes: int = 8
    steps: int = 5
    """random dream steps before the frames are taken"""
    rounds: int = 5
    threads: int = 1


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    env = gym.make_vec("GWMDream-MetaWorld-v0", num_envs=args.num_envs, task=args.task, model=args.model,
                       obs_mode="rgb", start="bank", sampling_steps=1)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(args.steps):
        env.step(rng.uniform(-1, 1, (args.num_envs, *env.single_action_space.shape)).astype(np.float32))
    batch = env.unwrapped._batch
    model = batch.model
    with torch.no_grad():
        scene = batch._decode(slice(None))
    views = model.background.reshape(len(model.config.tasks), -1, *model.background.shape[1:])[0]  # [V, H, W, 3]
    stored = model.config.scenes.render
    configs = {s: dataclasses.replace(stored, tile_size=int(s.split(",")[0]), depth_chunk=int(s.split(",")[1]))
               for s in args.settings}
    B, T = args.num_envs, args.train_scenes

    def forward(config) -> torch.Tensor:
        with torch.no_grad():
            return rasterize(scene, model.camera[[0]], views[[0]].expand(B, -1, -1, -1, -1), config).rgb

    def forward_backward(config) -> None:
        parts = [getattr(scene, f)[:T].clone().requires_grad_(True) for f in ("means", "scales", "quats", "opacities",
                                                                            "colors")]
        out = rasterize(Gaussians(*parts), model.camera, views.expand(T, -1, -1, -1, -1), config)
        (out.rgb.square().mean() + out.alpha.mean()).backward()

    baseline = forward(configs[args.settings[0]])
    times = {s: ([], []) for s in args.settings}
    differences = {}
    for r in range(args.rounds):
        for s, config in configs.items():
            start = time.perf_counter()
            rgb = forward(config)
            times[s][0].append(time.perf_counter() - start)
            start = time.perf_counter()
            forward_backward(config)
            times[s][1].append(time.perf_counter() - start)
            if r == 0:
                levels = ((rgb * 255).round() - (baseline * 255).round()).abs().max().item()
                differences[s] = ((rgb - baseline).abs().max().item(), levels)
    env.close()
    first = {k: statistics.median(v) for k, v in zip(("fwd", "bwd"), times[args.settings[0]])}
    print(f"{args.task}, model {args.model} ({scene.means.shape[1]} Gaussians a frame, {model.image_size} pixels), "
          f"torch threads {args.threads}, medians of {args.rounds} interleaved rounds; stored setting "
          f"{stored.tile_size},{stored.depth_chunk}\n")
    print(f"| tile_size,depth_chunk | {B} frames fwd ms | against first | {T} x {len(views)} views fwd+bwd ms | "
          "against first | largest difference (linear) | (8-bit levels) |\n|---|---|---|---|---|---|---|")
    for s in args.settings:
        fwd, bwd = statistics.median(times[s][0]), statistics.median(times[s][1])
        print(f"| {s} | {1000 * fwd:.0f} | {first['fwd'] / fwd:.2f}x | {1000 * bwd:.0f} | {first['bwd'] / bwd:.2f}x "
              f"| {differences[s][0]:.2g} | {differences[s][1]:.0f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
