"""Training windows and batched autoregressive rollouts of the latent dynamics, under one action alignment.

Alignment: ``a_t`` is the action taken at frame ``x_t``; it moves the scene to ``x_{t+1}``. The prediction of
``x_{t+1}`` is conditioned on the T context frames ``x_{t-T+1..t}`` and the A actions ``a_{t-A+1..t}`` (oldest
first; the last one is the action taken at the last context frame).

Dimensions: B batch (episodes), L frames of an episode, K windows, H rollout horizon, M tokens, C channels,
T context frames, A action history, D action dimension.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor


def dynamics_windows(
    frames: Tensor, actions: Tensor, context_frames: int, action_history: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Every full training window of a batch of episodes.

    A window ends at a frame t with t >= T - 1 and t >= A - 1 (so nothing is padded) and t <= L - 2.

    Args:
        frames: ``[B, L, M, C]`` latent frames x_0..x_{L-1}.
        actions: ``[B, L - 1, D]`` (or ``[B, L, D]``, the last unused) with ``actions[:, t]`` = a_t.
        context_frames: T.
        action_history: A.

    Returns:
        ``(context [B K, T, M, C], history [B K, A, D], target [B K, M, C])``, episode-major, where
        K = L - max(T, A).

    Raises:
        ValueError: if the shapes disagree or the episodes are too short for one window.
    """
    if frames.ndim != 4 or actions.ndim != 3:
        raise ValueError(f"frames must be [B, L, M, C] and actions [B, L-1, D], got {list(frames.shape)} "
                         f"and {list(actions.shape)}")  # fmt: skip
    B, L = frames.shape[:2]
    if actions.shape[0] != B or actions.shape[1] not in (L - 1, L):
        raise ValueError(f"actions must be [B={B}, L-1={L - 1} (or L), D] for {L} frames, got {list(actions.shape)}")
    T, A = context_frames, action_history
    first = max(T, A) - 1
    K = L - 1 - first
    if T < 1 or A < 1 or K < 1:
        raise ValueError(f"episodes of {L} frames hold no window of T={T} context frames and A={A} actions")
    t = torch.arange(first, L - 1, device=frames.device)  # [K] last context frame of each window
    context = frames[:, t[:, None] + torch.arange(1 - T, 1, device=frames.device)]  # [B, K, T, M, C]
    history = actions[:, t[:, None] + torch.arange(1 - A, 1, device=frames.device)]  # [B, K, A, D]
    target = frames[:, t + 1]  # [B, K, M, C]
    return context.flatten(0, 1), history.flatten(0, 1), target.flatten(0, 1)


StepFn = Callable[[Tensor, Tensor], Tensor]
"""``step(window [B, T, M, C], history [B, A, D]) -> next frame [B, M, C]``, e.g.
:meth:`gwm_gym.models.world_model.GaussianWorldModel.predict` with its anchors and generator bound."""


@torch.no_grad()
def autoregressive_rollout(step: StepFn, context: Tensor, actions: Tensor, past_actions: Tensor) -> Tensor:
    """Imagine H frames ahead, batched over B: predict each next frame, then shift it into the context window.

    Step h predicts x_{t+h+1} from the last T frames (true ones first, then the model's own) and the actions
    ``a_{t+h-A+1..t+h}``, taken from ``past_actions`` followed by ``actions``.

    Args:
        step: the one-step model (see :data:`StepFn`); all its randomness comes from its own generator, so a
            fixed generator state gives the same rollout.
        context: ``[B, T, M, C]`` frames x_{t-T+1..t}, oldest first.
        actions: ``[B, H, D]`` future actions a_t..a_{t+H-1}; ``actions[:, 0]`` is taken at the last context
            frame.
        past_actions: ``[B, A - 1, D]`` actions a_{t-A+1..t-1} (zeros right after a reset, when there were none).

    Returns:
        ``[B, H, M, C]`` predicted frames x_{t+1..t+H}.

    Raises:
        ValueError: if ``context``, ``actions`` and ``past_actions`` disagree in shape.
    """
    if context.ndim != 4:
        raise ValueError(f"context must be [B, T, M, C], got {list(context.shape)}")
    B = context.shape[0]
    if actions.ndim != 3 or actions.shape[0] != B or past_actions.shape[::2] != actions.shape[::2]:
        raise ValueError(f"actions must be [B={B}, H, D] and past_actions [B, A-1, D] with the same D, got "
                         f"{list(actions.shape)} and {list(past_actions.shape)}")  # fmt: skip
    A = past_actions.shape[1] + 1
    all_actions = torch.cat([past_actions, actions], dim=1)  # [B, A - 1 + H, D]
    window, frames = context, []
    for h in range(actions.shape[1]):
        next_frame = step(window, all_actions[:, h : h + A])  # history a_{t+h-A+1..t+h}
        frames.append(next_frame)
        window = torch.cat([window[:, 1:], next_frame[:, None]], dim=1)
    return torch.stack(frames, dim=1)
