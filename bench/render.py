"""Benchmark of the splat rasterizer: scenes/s of the tiled path and of the all-pairs reference on a tabletop scene.

Run: ``python bench/render.py`` (defaults: 1 thread, 1 scene x 1 camera, 64x64 and 128x128, N = 2048 and 8192).
Prints a markdown table of medians over ``--repeats`` timed runs after ``--warmup`` untimed ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import tyro
from timing import median_seconds

from gwm_gym.camera import Camera
from gwm_gym.render import RenderConfig, rasterize, rasterize_reference
from gwm_gym.splats import Gaussians


@dataclass
class Args:
    sizes: tuple[int, ...] = (64, 128)
    """square image sizes to time, pixels"""
    num_splats: tuple[int, ...] = (2048, 8192)
    """Gaussians per scene"""
    scenes: int = 1
    """scenes rendered per call (B)"""
    cameras: int = 1
    """cameras per scene (C), on a ring around the table"""
    repeats: int = 10
    """timed calls of the tiled path; the median is reported"""
    warmup: int = 2
    """untimed calls before timing"""
    reference_repeats: int = 3
    """timed calls of the all-pairs reference (it is slow), after one untimed call"""
    reference_max_pairs: int = 40_000_000
    """skip the reference above this many B*C*H*W*N pixel-splat pairs (fwd+bwd float32 holds ~65 bytes a pair)"""
    threads: int = 1
    """torch intra-op threads"""
    dtype: Literal["float32", "float64"] = "float32"
    """dtype of the Gaussians"""
    seed: int = 0
    """seed of the random scene"""


def tabletop_scene(B: int, N: int, dtype: torch.dtype, gen: torch.Generator) -> Gaussians:
    """B scenes of N small, nearly opaque splats in a 1 m box (a crowded tabletop)."""
    quats = torch.randn(B, N, 4, generator=gen)
    return Gaussians(
        means=torch.rand(B, N, 3, generator=gen) - 0.5,  # [-0.5, 0.5]^3 m
        scales=torch.empty(B, N, 3).uniform_(0.005, 0.015, generator=gen),  # 5-15 mm
        quats=quats / quats.norm(dim=-1, keepdim=True),
        opacities=torch.empty(B, N).uniform_(0.85, 0.95, generator=gen),
        colors=torch.rand(B, N, 3, generator=gen),
    ).to(dtype=dtype)


def table_cameras(C: int, size: int) -> Camera:
    """C cameras 1.5 m from the box centre, 37 degrees above the table, spread around it."""
    cams = []
    for c in range(C):
        angle = 2 * math.pi * c / C
        eye = [1.2 * math.cos(angle), 1.2 * math.sin(angle), 0.9]
        cams.append(Camera.look_at(eye=eye, target=[0.0, 0.0, 0.0], fovy_deg=45, width=size, height=size))
    return Camera(torch.cat([c.K for c in cams]), torch.cat([c.world_to_cam for c in cams]), size, size)


if __name__ == "__main__":
    args = tyro.cli(Args)
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    config = RenderConfig(backend="torch")
    B, C = args.scenes, args.cameras
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {args.dtype}, B={B} x C={C}, "
          f"tiled: median of {args.repeats} after {args.warmup} warmup; reference: median of "
          f"{args.reference_repeats} after 1 warmup, skipped above {args.reference_max_pairs / 1e6:g} M pairs\n")

    rows = []
    for size in args.sizes:
        camera = table_cameras(C, size)
        for N in args.num_splats:
            gaussians = tabletop_scene(B, N, dtype, torch.Generator().manual_seed(args.seed))
            for name in ("means", "scales", "quats", "opacities", "colors"):
                getattr(gaussians, name).requires_grad_(True)

            def forward(render=rasterize, gaussians=gaussians, camera=camera) -> None:
                with torch.no_grad():
                    render(gaussians, camera, config=config)

            def forward_backward(render=rasterize, gaussians=gaussians, camera=camera) -> None:
                out = render(gaussians, camera, config=config)
                (out.rgb.square().mean() + out.alpha.mean()).backward()

            # ---- tiled path ----
            tiled_fwd = median_seconds(forward, args.warmup, args.repeats)
            tiled_bwd = median_seconds(forward_backward, args.warmup, args.repeats)
            with torch.no_grad():
                coverage = rasterize(gaussians, camera, config=config).alpha.mean().item()

            # ---- all-pairs reference, where its memory stays under the limit ----
            pairs = B * C * size * size * N
            ref_fwd = ref_bwd = math.nan
            if pairs <= args.reference_max_pairs:
                ref_fwd = median_seconds(lambda: forward(rasterize_reference), 1, args.reference_repeats)
                ref_bwd = median_seconds(lambda: forward_backward(rasterize_reference), 1, args.reference_repeats)
            rows.append((size, N, coverage, pairs, tiled_fwd, tiled_bwd, ref_fwd, ref_bwd))

    # ---- report ----
    def rate(seconds: float) -> str:
        return "skipped" if math.isnan(seconds) else f"{B / seconds:.2f}"

    def ratio(ref: float, tiled: float) -> str:
        return "-" if math.isnan(ref) else f"{ref / tiled:.0f}x"

    print("| image | N | mean alpha | pairs (M) | tiled fwd scenes/s | tiled fwd+bwd scenes/s "
          "| reference fwd scenes/s | reference fwd+bwd scenes/s | speed-up fwd | speed-up fwd+bwd |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for size, N, coverage, pairs, tiled_fwd, tiled_bwd, ref_fwd, ref_bwd in rows:
        print(f"| {size}x{size} | {N} | {coverage:.2f} | {pairs / 1e6:.1f} | {rate(tiled_fwd)} | {rate(tiled_bwd)} "
              f"| {rate(ref_fwd)} | {rate(ref_bwd)} | {ratio(ref_fwd, tiled_fwd)} | {ratio(ref_bwd, tiled_bwd)} |")
