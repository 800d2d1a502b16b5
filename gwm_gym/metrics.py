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


MOVED_THRESHOLD = 0.1
"""a pixel moved when some channel changed by more than this (colours in [0, 1])"""


def moved_mask(frames: Tensor, start: Tensor, threshold: float = MOVED_THRESHOLD) -> Tensor:
    """The pixels that changed since the start frame: ``|frames - start|`` max over channels > ``threshold``.

    Args:
        frames: ``[..., H, W, 3]`` float in [0, 1].
        start: ``[H, W, 3]`` (or broadcastable to ``frames``) the start frame.
        threshold: the change a pixel needs, in [0, 1).

    Returns:
        ``[..., H, W]`` bool.

    Raises:
        ValueError: ``threshold`` is outside [0, 1), or ``start`` does not broadcast to ``frames``.
    """
    if not 0 <= threshold < 1:
        raise ValueError(f"threshold must lie in [0, 1), got {threshold}")
    try:
        shape = torch.broadcast_shapes(frames.shape, start.shape)
    except RuntimeError:
        shape = None
    if shape != frames.shape:
        raise ValueError(f"start {tuple(start.shape)} does not broadcast to frames {tuple(frames.shape)}")
    return (frames - start).abs().amax(dim=-1) > threshold


def masked_squared_error(pred: Tensor, target: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Summed squared error and pixel count over the masked pixels of each image, to pool over many images
    with :func:`pooled_psnr` (where one image's few moved pixels would make its own PSNR noisy).

    Args:
        pred: ``[..., H, W, 3]``.
        target: same shape.
        mask: ``[..., H, W]`` bool.

    Returns:
        ``([...] float64 sum over masked pixels and channels, [...] int64 masked pixels)``.

    Raises:
        ValueError: the shapes do not fit.
    """
    if pred.shape != target.shape or mask.shape != pred.shape[:-1]:
        raise ValueError(f"need pred and target of one shape and mask of it without channels, got "
                         f"{tuple(pred.shape)}, {tuple(target.shape)} and {tuple(mask.shape)}")
    sq = ((pred.double() - target.double()) ** 2).sum(dim=-1)
    return (sq * mask).sum(dim=(-2, -1)), mask.sum(dim=(-2, -1))


def pooled_psnr(sse: Tensor, pixels: Tensor, channels: int = 3, max_value: float = 1.0) -> Tensor:
    """PSNR in dB of pooled errors: ``sse`` summed over ``pixels`` pixels of ``channels`` channels (NaN where
    no pixel was pooled, +inf where the error is zero)."""
    mse = sse.double() / (pixels.double() * channels)
    return torch.where(pixels > 0, 10 * torch.log10(max_value**2 / mse), torch.nan)


def stale_pixels(pred: Tensor, target: Tensor, start: Tensor,
                 threshold: float = MOVED_THRESHOLD) -> tuple[Tensor, Tensor]:
    """Per image, the stale and the moved pixel counts: a pixel moved where ``target`` changed since ``start``
    (:func:`moved_mask`), and a moved pixel is *stale* where ``pred`` is nearer ``start`` than ``target``
    (Euclidean over the channels; a tie is not stale). Pool both over many images and divide for the stale share,
    the part of the real motion a dream left undone.

    Args:
        pred: ``[..., H, W, 3]`` float in [0, 1] predicted frames.
        target: same shape, the real frames.
        start: ``[H, W, 3]`` (or broadcastable to ``target``) the start frame.
        threshold: the change a pixel needs to count as moved, in [0, 1).

    Returns:
        ``([...] int64 stale pixels, [...] int64 moved pixels)``.

    Raises:
        ValueError: ``pred`` and ``target`` differ in shape, ``start`` does not broadcast to them, or ``threshold``
            is outside [0, 1).
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred and target shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    moved = moved_mask(target, start, threshold)
    pred, target, start = pred.double(), target.double(), start.double()
    stale = moved & ((pred - start).norm(dim=-1) < (pred - target).norm(dim=-1))
    return stale.sum(dim=(-2, -1)), moved.sum(dim=(-2, -1))
