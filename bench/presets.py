"""Benchmark: each size preset's parameter count, training seconds per step of the VAE and of the DiT at a small
batch, and the peak resident memory of a process that takes them.

    python bench/presets.py                          # cpu-small and paper, batch 2, 2 threads
    python bench/presets.py --batch 4 --threads 1
    python bench/presets.py --device cuda --batch 32     # on a GPU: peak memory is torch's on the device

Each preset runs in a fresh process (spawned), so its peak memory is its own; the model is untrained (weights do
not change the cost), the scene 2048 random Gaussians seen by two 64x64 cameras, the rest as ``gwm-gym train``
builds it for reach-v3. Ratios are against the first preset.
"""

from __future__ import annotations

import multiprocessing as mp
import resource
from dataclasses import dataclass

import torch
import tyro
from timing import median_seconds
from world_model import training_steps

from gwm_gym.camera import Camera
from gwm_gym.data import ProtocolConfig
from gwm_gym.device import resolve_device
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.training.config import PRESETS, TrainConfig, world_model_config


@dataclass
class Args:
    presets: tuple[str, ...] = tuple(PRESETS)
    """presets to measure"""
    batch: int = 2
    """samples per training step"""
    repeats: int = 3
    """timed steps (median reported)"""
    threads: int = 2
    """torch threads"""
    device: str = "cpu"
    """where the model trains (cpu, cuda, cuda:N, auto)"""


def measure(preset: str, args: Args) -> dict[str, float]:
    torch.set_num_threads(args.threads)
    cfg = world_model_config(TrainConfig(preset=preset), ProtocolConfig().resolved("reach-v3"))
    camera = Camera.cat([Camera.look_at([-1.1, -0.4, 0.6], [0, 0.6, 0.1], 45, 64, 64),
                         Camera.look_at([1.3, -0.2, 1.1], [0, 0.6, 0.1], 45, 64, 64)])
    model = GaussianWorldModel(cfg, camera, torch.rand(2, 64, 64, 3), bank_size=1).to(resolve_device(args.device))
    vae_step, dit_step = training_steps(model, args.batch, args.batch, torch.Generator().manual_seed(0))
    times = {"vae_s": median_seconds(vae_step, 1, args.repeats), "dit_s": median_seconds(dit_step, 1, args.repeats)}
    cuda = model.device.type == "cuda"
    peak = torch.cuda.max_memory_allocated(model.device) / 2**20 if cuda else (
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return {"vae_params": sum(p.numel() for p in model.vae.parameters()),
            "dit_params": sum(p.numel() for p in model.denoiser.parameters()),
            "params": sum(p.numel() for p in model.parameters()), **times, "peak_mib": peak}


def main(args: Args) -> None:
    context = mp.get_context("spawn")
    rows = {}
    for preset in args.presets:
        with context.Pool(1) as pool:
            rows[preset] = pool.apply(measure, (preset, args))
    first = rows[args.presets[0]]
    print(f"torch {torch.__version__}, {args.threads} threads, batch {args.batch}, device {args.device}\n")
    print("| preset | parameters (VAE, DiT) | VAE s/step | DiT s/step | peak memory (MiB) |\n|---|---|---|---|---|")
    for preset, r in rows.items():
        sizes = f"{r['params'] / 1e6:.1f} M ({r['vae_params'] / 1e6:.1f} M, {r['dit_params'] / 1e6:.1f} M)"
        print(f"| {preset} | {sizes} | {r['vae_s']:.2f} ({r['vae_s'] / first['vae_s']:.0f}x) | {r['dit_s']:.2f} "
              f"({r['dit_s'] / first['dit_s']:.0f}x) | {r['peak_mib']:.0f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
