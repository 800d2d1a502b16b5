"""Exact batched Chamfer distance between point sets, with a validity mask per point.

Dimensions: B scenes, P points of the first set, Q points of the second.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _nearest_pairs(
    pred: Tensor, target: Tensor, pred_mask: Tensor | None, target_mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """Nearest valid target of every pred point ``[B, P]`` and nearest valid pred of every target ``[B, Q]``."""
    with torch.no_grad():
        # Pairwise differences, not the |a|^2 + |b|^2 - 2ab expansion: that one cancels catastrophically in
        # float32 at millimetre distances and would pick wrong neighbours.
        dist = torch.cdist(pred, target, compute_mode="donot_use_mm_for_euclid_dist")  # [B, P, Q]
        to_target = dist if target_mask is None else dist.masked_fill(~target_mask[:, None], torch.inf)
        to_pred = dist if pred_mask is None else dist.masked_fill(~pred_mask[..., None], torch.inf)
        return to_target.argmin(dim=2), to_pred.argmin(dim=1)


def _gather_points(points: Tensor, index: Tensor) -> Tensor:
    """``points [B, Q, 3]`` at ``index [B, P]`` -> ``[B, P, 3]``."""
    return points.gather(1, index[..., None].expand(*index.shape, points.shape[-1]))


def chamfer_distance(
    pred: Tensor, target: Tensor, pred_mask: Tensor | None = None, target_mask: Tensor | None = None
) -> Tensor:
    """Symmetric Chamfer distance: the mean nearest-neighbour distance from each set to the other, averaged.

    ``0.5 * (mean_p min_q |p - q| + mean_q min_p |q - p|)`` over all pairs (no approximation), in the units
    of the points (metres here). The nearest neighbours are found without gradient and the distances of the
    chosen pairs are recomputed with it, so the gradient is the exact one of this piecewise-smooth function.

    Args:
        pred: ``[B, P, 3]`` points.
        target: ``[B, Q, 3]`` points, same dtype and device.
        pred_mask: optional ``[B, P]`` bool, True for points that count; at least one per scene.
        target_mask: optional ``[B, Q]`` bool, likewise for ``target``.

    Returns:
        ``[B]`` distances, >= 0.

    Raises:
        ValueError: on shapes that disagree or a mask that keeps no point of some scene.

    Example:
        >>> a = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]])
        >>> chamfer_distance(a, torch.tensor([[[0.0, 0, 0]]])).tolist()
        [0.25]
    """
    if pred.ndim != 3 or target.ndim != 3 or pred.shape[-1] != 3 or target.shape[-1] != 3:
        raise ValueError(f"pred and target must be [B, P, 3] and [B, Q, 3], got {list(pred.shape)} and "
                         f"{list(target.shape)}")
    if pred.shape[0] != target.shape[0]:
        raise ValueError(f"pred has {pred.shape[0]} scenes but target has {target.shape[0]}")
    for name, mask, points in (("pred_mask", pred_mask, pred), ("target_mask", target_mask, target)):
        if mask is None:
            continue
        if mask.dtype != torch.bool or mask.shape != points.shape[:2]:
            raise ValueError(f"{name} must be a bool {list(points.shape[:2])} tensor, got {mask.dtype} "
                             f"{list(mask.shape)}")
        if not mask.any(dim=1).all():
            raise ValueError(f"{name} keeps no point in some scene")

    pred_to_target, target_to_pred = _nearest_pairs(pred, target, pred_mask, target_mask)

    def one_way(source: Tensor, source_mask: Tensor | None, dest: Tensor, nearest: Tensor) -> Tensor:
        dist = (source - _gather_points(dest, nearest)).square().sum(-1).clamp_min(1e-24).sqrt()  # clamp: finite grad
        if source_mask is None:
            return dist.mean(dim=1)
        return (dist * source_mask).sum(dim=1) / source_mask.sum(dim=1)

    return 0.5 * (one_way(pred, pred_mask, target, pred_to_target) + one_way(target, target_mask, pred, target_to_pred))
