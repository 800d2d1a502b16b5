"""Carried hand splats: the start frame's own Gaussians around the hand, moved with the hand the dream predicts.

Dimensions: B frames, N Gaussians of a packed foreground, K carried Gaussians, 14 the packed layout
(:data:`gwm_gym.splats.PACKED_LAYOUT`).

The VAE's few tokens blur the gripper and drop its thin fingers, which the reconstructed input Gaussians show. In
a family whose hand keeps its orientation (MetaWorld's mocap-driven Sawyer gripper) the gripper moves with the
hand as a rigid translation, so the real start frame's Gaussians within a radius of the start hand, shifted by the
hand's predicted displacement, draw the gripper where the dream's state puts it. They are added to the decoded
scene (which still draws the arm's links and the objects), so the dream stays open loop: only the start frame and
the model's own predictions enter.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gwm_gym.splats import PACKED_DIM, Gaussians

CARRIED = 256
"""K, the most Gaussians carried (the nearest to the hand when more lie within the radius)"""


def hand_splats(foreground: Tensor, hand: Tensor, radius: float, count: int = CARRIED) -> Tensor:
    """The Gaussians of packed foregrounds that a dream carries with the hand.

    Args:
        foreground: ``[B, N, 14]`` packed Gaussians of the start frames (invalid ones have opacity 0).
        hand: ``[B, 3]`` the hand positions in those frames, metres.
        radius: the valid Gaussians whose centres lie within this distance of the hand are carried, metres.
        count: K; the nearest K are kept when more lie within the radius.

    Returns:
        ``[B, K, 14]`` packed, centres relative to the hand, nearest first; rows past the carried ones have
        opacity 0 (and draw nothing).

    Raises:
        ValueError: on shapes that do not fit or a radius that is not positive.
    """
    if foreground.ndim != 3 or foreground.shape[-1] != PACKED_DIM or hand.shape != (foreground.shape[0], 3):
        raise ValueError(f"need foreground [B, N, {PACKED_DIM}] and hand [B, 3], got {list(foreground.shape)} and "
                         f"{list(hand.shape)}")
    if radius <= 0:
        raise ValueError(f"radius must be > 0 metres, got {radius}")
    distance = (foreground[..., :3] - hand[:, None]).norm(dim=-1)  # [B, N]
    inside = (distance < radius) & (foreground[..., 10] > 0)
    distance = torch.where(inside, distance, torch.full_like(distance, float("inf")))
    k = min(count, foreground.shape[1])
    order = distance.argsort(dim=1)[:, :k]  # nearest first, those outside last
    carried = foreground.gather(1, order[..., None].expand(-1, -1, PACKED_DIM)).clone()
    carried[..., :3] -= hand[:, None]
    carried[..., 10] *= inside.gather(1, order).to(carried.dtype)
    if k < count:
        pad = carried.new_zeros(len(carried), count - k, PACKED_DIM)
        pad[..., 3:7] = torch.tensor([1e-3, 1e-3, 1e-3, 1.0])  # a valid Gaussian (tiny, unrotated) of opacity 0
        carried = torch.cat([carried, pad], dim=1)
    return carried


def place(carried: Tensor, hand: Tensor) -> Gaussians:
    """Carried splats ``[B, K, 14]`` (from :func:`hand_splats`) drawn at the hands ``[B, 3]`` of later frames."""
    placed = carried.clone()
    placed[..., :3] += hand[:, None].to(carried)
    return Gaussians.unpack(placed)
