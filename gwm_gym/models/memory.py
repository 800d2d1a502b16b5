"""Appearance memory for dream renders: real pixels of the start frame wherever the model predicts no change.

Dimensions: B images, H x W pixels.

A copy of the real start frame is exact wherever nothing moved, while the VAE's render blurs and misses thin parts.
A dream frame therefore shows the real start frame except where the model's own renders of the predicted frame and
of the start frame differ, i.e. where the model predicts motion; there it shows the prediction. Thin parts that
neither render draws (fingers, handles) would stay behind as a ghost of the start frame when the part they belong
to moves, so the change also spreads through the pixels where the model's start render does not show what the
real start frame does, from the change into the parts attached to it. Only the start frame and the model's
predictions enter, so a dream stays open loop.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _grow(mask: Tensor, pixels: int) -> Tensor:
    """``[B, H, W, 1]`` float mask grown by ``pixels`` in every direction (a square neighbourhood)."""
    k = 2 * pixels + 1
    return F.max_pool2d(mask.permute(0, 3, 1, 2), k, stride=1, padding=pixels).permute(0, 2, 3, 1)


def memory_composite(predicted: Tensor, predicted_start: Tensor, real_start: Tensor, threshold: float = 0.06,
                     dilate: int = 1, reach: int = 4) -> Tensor:
    """Blend a predicted render with the real start frame outside the predicted change.

    Args:
        predicted: ``[B, H, W, 3]`` render of the predicted frame, in [0, 1].
        predicted_start: ``[B, H, W, 3]`` render of the model's own encoding of the start frame.
        real_start: ``[B, H, W, 3]`` the real start frame (or ``[1, H, W, 3]``), in [0, 1].
        threshold: mean absolute rgb difference above which a pixel counts as changed, and above which the
            model's start render does not show a real start pixel.
        dilate: the change mask grows by this many pixels (moving edges blur over a pixel or two).
        reach: the change then grows by up to this many pixels more, one pixel a step, through the pixels the
            model's start render does not show (0: not at all).

    Returns:
        ``[B, H, W, 3]`` composite in [0, 1].
    """
    change = ((predicted - predicted_start).abs().mean(-1, keepdim=True) > threshold).float()  # [B, H, W, 1]
    if dilate > 0:
        change = _grow(change, dilate)
    if reach > 0:
        unshown = ((real_start - predicted_start).abs().mean(-1, keepdim=True) > threshold).float()
        for _ in range(reach):
            change = torch.maximum(change, _grow(change, 1) * unshown)
    return torch.where(change > 0, predicted, real_start.expand_as(predicted))
