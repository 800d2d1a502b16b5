"""Batched, deterministic farthest point sampling over point clouds and Gaussians.

Dimensions: B scenes, N points per scene, k samples per scene.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from gwm_gym.splats.gaussians import Gaussians


def _start_indices(start: Tensor | int, batch: int, num_points: int, device: torch.device) -> Tensor:
    """``[B]`` int64 start indices from an int (shared by every scene) or a per-scene tensor."""
    if isinstance(start, Tensor):
        if start.is_floating_point() or start.is_complex() or start.dtype == torch.bool:
            raise ValueError(f"start must be an integer tensor, got {start.dtype}")
        if start.ndim == 0:
            start = start.expand(batch)
        if tuple(start.shape) != (batch,):
            raise ValueError(f"start must be an int or a [B={batch}] tensor, got shape {tuple(start.shape)}")
        start = start.to(device=device, dtype=torch.int64)
    elif isinstance(start, int) and not isinstance(start, bool):
        start = torch.full((batch,), start, dtype=torch.int64, device=device)
    else:
        raise ValueError(f"start must be an int or an integer tensor, got {type(start).__name__}")
    if ((start < 0) | (start >= num_points)).any():
        raise ValueError(f"start indices must lie in [0, N={num_points}), got {start.tolist()}")
    return start


@torch.no_grad()
def farthest_point_sample(points: Tensor, k: int, start: Tensor | int = 0, mask: Tensor | None = None) -> Tensor:
    """Greedy farthest point sampling: each next point maximises its distance to the points chosen so far.

    The first pick is ``start``; ties go to the lowest index; no randomness. The returned indices within a
    scene are distinct (after all distinct positions are taken, duplicates of them are picked next).

    Args:
        points: ``[B, N, 3]`` floating-point positions (any unit); computed in their dtype and device.
        k: samples per scene, ``1 <= k <= N`` (and at most the number of valid points of every scene).
        start: index into N of the first sample: an int for every scene or a ``[B]`` integer tensor.
        mask: optional ``[B, N]`` bool, True for points that may be sampled; ``start`` must be valid.

    Returns:
        ``[B, k]`` int64 indices into N, in the order they were chosen.

    Raises:
        ValueError: bad shapes or dtypes, ``k`` out of range, or a start index that is out of range or masked.

    Example:
        >>> pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0.1, 0, 0], [0.5, 0, 0]]])
        >>> farthest_point_sample(pts, 3).tolist()
        [[0, 1, 3]]
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be [B, N, 3], got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"points must be a floating-point tensor, got {points.dtype}")
    B, N, _ = points.shape
    if isinstance(k, bool) or not isinstance(k, int) or k <= 0:
        raise ValueError(f"k must be a positive int, got {k!r}")
    if k > N:
        raise ValueError(f"k={k} exceeds the number of points N={N}")
    start = _start_indices(start, B, N, points.device)
    if mask is not None:
        if mask.dtype != torch.bool or tuple(mask.shape) != (B, N):
            raise ValueError(f"mask must be a [B={B}, N={N}] bool tensor, got {mask.dtype} {tuple(mask.shape)}")
        mask = mask.to(points.device)
        valid = mask.sum(dim=1)
        if (valid < k).any():
            raise ValueError(f"k={k} exceeds the number of valid points per scene {valid.tolist()}")
        if not mask.gather(1, start[:, None]).all():
            raise ValueError(f"start indices {start.tolist()} must point at valid (unmasked) points")

    if points.device.type == "cpu" and points.dtype == torch.float32:
        return _fps_fpsample(points, k, start, mask)
    return _fps_torch(points, k, start, mask)


def _fps_fpsample(points: Tensor, k: int, start: Tensor, mask: Tensor | None) -> Tensor:
    """CPU float32 path through the compiled ``fpsample`` (same greedy rule and ties as :func:`_fps_torch`,
    2.5-6x faster for N = 1400-8000); masked points are dropped first, which keeps the others' order."""
    import fpsample

    chosen = torch.empty((points.shape[0], k), dtype=torch.int64)
    for b in range(points.shape[0]):
        keep = torch.arange(points.shape[1]) if mask is None else mask[b].nonzero()[:, 0]
        first = int((keep == start[b]).nonzero()[0, 0])
        local = fpsample.fps_sampling(points[b, keep].numpy(), k, start_idx=first).astype(np.int64)
        if len(np.unique(local)) < k:  # fpsample repeats indices once only duplicate positions remain
            scene_mask = None if mask is None else mask[b : b + 1]
            chosen[b] = _fps_torch(points[b : b + 1], k, start[b : b + 1], scene_mask)[0]
        else:
            chosen[b] = keep[torch.from_numpy(local)]
    return chosen


def _fps_torch(points: Tensor, k: int, start: Tensor, mask: Tensor | None) -> Tensor:
    """Any device and dtype: k vectorised steps over the batch (the reference for the fpsample path)."""
    B, N, _ = points.shape
    # Squared distance to the chosen set; -inf marks points that can never be picked (masked or chosen).
    min_dist = torch.full((B, N), float("inf"), dtype=points.dtype, device=points.device)
    if mask is not None:
        min_dist.masked_fill_(~mask, float("-inf"))

    # One contiguous [B, N] row per axis and in-place updates: 2-8x faster on CPU than a [B, N, 3] difference,
    # because each of the k steps is dominated by per-op overhead and memory traffic, not arithmetic.
    x, y, z = (axis.contiguous() for axis in points.unbind(dim=-1))
    dist = torch.empty_like(min_dist)
    scratch = torch.empty_like(min_dist)
    chosen = torch.empty((B, k), dtype=torch.int64, device=points.device)
    current = start[:, None]  # [B, 1]
    for i in range(k):
        chosen[:, i : i + 1] = current
        torch.sub(x, x.gather(1, current), out=dist)
        dist.square_()
        torch.sub(y, y.gather(1, current), out=scratch)
        dist.addcmul_(scratch, scratch)
        torch.sub(z, z.gather(1, current), out=scratch)
        dist.addcmul_(scratch, scratch)
        torch.minimum(min_dist, dist, out=min_dist)
        min_dist.scatter_(1, current, float("-inf"))
        current = min_dist.argmax(dim=1, keepdim=True)
    return chosen


def fps_gaussians(g: Gaussians, k: int, start: Tensor | int = 0, mask: Tensor | None = None) -> Gaussians:
    """The k Gaussians per scene that farthest point sampling picks from their centres.

    Args:
        g: B scenes of N Gaussians.
        k: Gaussians kept per scene, ``1 <= k <= N``.
        start: first pick, as in :func:`farthest_point_sample`.
        mask: optional ``[B, N]`` bool of Gaussians that may be picked.

    Returns:
        Gaussians with ``[B, k]`` splats, in the order FPS chose them.

    Raises:
        ValueError: as :func:`farthest_point_sample`.
    """
    return g.select(farthest_point_sample(g.means, k, start=start, mask=mask))
