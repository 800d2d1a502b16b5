"""Appearance memory for dream renders: real pixels of the start frame wherever the model predicts no change.

Dimensions: B images, H x W pixels.

The VAE reconstructs the arm at about 30 dB, while a copy of the real start frame is exact wherever nothing
moved. A dream frame therefore shows the real start frame except where the model's own renders of the
predicted frame and of the start frame differ, i.e. where the model predicts motion; there it shows the
prediction. Only the start frame and the model's predictions enter, so a dream stays open loop.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def memory_composite(predicted: Tensor, predicted_start: Tensor, real_start: Tensor, threshold: float = 0.06,
                     dilate: int = 1) -> Tensor:
    """Blend a predicted render with the real start frame outside the predicted change.

    Args:
        predicted: ``[B, H, W, 3]`` render of the predicted frame, in [0, 1].
        predicted_start: ``[B, H, W, 3]`` render of the model's own encoding of the start frame.
        real_start: ``[B, H, W, 3]`` the real start frame (or ``[1, H, W, 3]``), in [0, 1].
        threshold: mean absolute rgb difference above which a pixel counts as changed.
        dilate: the change mask grows by this many pixels (moving edges blur over a pixel or two).

    Returns:
        ``[B, H, W, 3]`` composite in [0, 1].
    """
    change = ((predicted - predicted_start).abs().mean(-1, keepdim=True) > threshold).float()  # [B, H, W, 1]
    if dilate > 0:
        k = 2 * dilate + 1
        change = F.max_pool2d(change.permute(0, 3, 1, 2), k, stride=1, padding=dilate).permute(0, 2, 3, 1)
    return torch.where(change > 0, predicted, real_start.expand_as(predicted))
