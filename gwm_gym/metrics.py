"""Image metrics between rendered and real frames (dimensions: ..., H, W, 3 channels last)."""

from __future__ import annotations

import torch
from torch import Tensor


def psnr(pred: Tensor, target: Tensor, mask: Tensor | None = None, max_value: float = 1.0) -> Tensor:
    """Peak signal-to-noise ratio in dB, one value per image.

    Args:
        pred: ``[..., H, W, 3]`` float in [0, max_value].
        target: same shape as ``pred``.
        mask: optional ``[..., H, W]`` bool; only these pixels count (at least one per image).
        max_value: the peak value of the range.

    Returns:
        ``[...]`` PSNR; +inf where the images are identical.
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred and target shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    sq = (pred.double() - target.double()) ** 2
    if mask is None:
        mse = sq.mean(dim=(-3, -2, -1))
    else:
        if mask.shape != pred.shape[:-1]:
            raise ValueError(f"mask must be {tuple(pred.shape[:-1])}, got {tuple(mask.shape)}")
        count = mask.sum(dim=(-2, -1))
        if (count == 0).any():
            raise ValueError("mask selects no pixel in at least one image")
        mse = (sq.sum(dim=-1) * mask).sum(dim=(-2, -1)) / (count * pred.shape[-1])
    return 10 * torch.log10(max_value**2 / mse)


def ssim(pred: Tensor, target: Tensor, max_value: float = 1.0) -> Tensor:
    """Structural similarity (11x11 Gaussian window, sigma 1.5, as Wang et al. 2004), one value per image.

    Args:
        pred: ``[..., H, W, 3]`` float in [0, max_value], H and W >= 11.
        target: same shape as ``pred``.

    Returns:
        ``[...]`` SSIM in [-1, 1].
    """
    from pytorch_msssim import ssim as _ssim

    if pred.shape != target.shape:
        raise ValueError(f"pred and target shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    lead = pred.shape[:-3]
    pred, target = (x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2).double() for x in (pred, target))  # NCHW
    return _ssim(pred, target, data_range=max_value, size_average=False).reshape(lead)
