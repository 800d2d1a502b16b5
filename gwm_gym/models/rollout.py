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

from gwm_gym.models.edm import DenoiserFn, EDMConfig, sample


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


@torch.no_grad()
def autoregressive_rollout(
    denoiser: DenoiserFn,
    context: Tensor,
    actions: Tensor,
    past_actions: Tensor,
    config: EDMConfig,
    generator: torch.Generator,
    positions: Tensor | None = None,
    to_frame: Callable[[Tensor, Tensor], Tensor] | None = None,
) -> Tensor:
    """Imagine H frames ahead, batched over B: sample each next frame, then shift it into the context window.

    Step h predicts x_{t+h+1} from the last T frames (true ones first, then the model's own) and the actions
    ``a_{t+h-A+1..t+h}``, taken from ``past_actions`` followed by ``actions``.

    Args:
        denoiser: ``D(x [B, M, C], sigma [B], context=[B, T, M, C], actions=[B, A, D], positions=...)``,
            e.g. a :class:`~gwm_gym.models.edm.Denoiser` around a :class:`~gwm_gym.models.dit.DiT`.
        context: ``[B, T, M, C]`` frames x_{t-T+1..t}, oldest first.
        actions: ``[B, H, D]`` future actions a_t..a_{t+H-1}; ``actions[:, 0]`` is taken at the last context
            frame.
        past_actions: ``[B, A - 1, D]`` actions a_{t-A+1..t-1} (zeros right after a reset, when there were none).
        config: sampler settings.
        generator: source of all sampling noise; a fixed state gives the same rollout.
        positions: ``[B, M, 3]`` token anchor positions, passed to the denoiser when not None.
        to_frame: maps ``(sample [B, M, C], last context frame [B, M, C])`` to the next frame, for a denoiser
            trained on another target than the frame itself (e.g. the normalised change); None: the sample.

    Returns:
        ``[B, H, M, C]`` predicted frames x_{t+1..t+H}.

    Raises:
        ValueError: if ``context``, ``actions`` and ``past_actions`` disagree in shape.
    """
    if context.ndim != 4:
        raise ValueError(f"context must be [B, T, M, C], got {list(context.shape)}")
    B, T, M, C = context.shape
    if actions.ndim != 3 or actions.shape[0] != B or past_actions.shape[::2] != actions.shape[::2]:
        raise ValueError(f"actions must be [B={B}, H, D] and past_actions [B, A-1, D] with the same D, got "
                         f"{list(actions.shape)} and {list(past_actions.shape)}")  # fmt: skip
    A = past_actions.shape[1] + 1
    cond = {} if positions is None else {"positions": positions}
    all_actions = torch.cat([past_actions, actions], dim=1)  # [B, A - 1 + H, D]
    window, frames = context, []
    for h in range(actions.shape[1]):
        history = all_actions[:, h : h + A]  # [B, A, D] = a_{t+h-A+1..t+h}
        next_frame = sample(denoiser, (B, M, C), config, generator, device=context.device, dtype=context.dtype,
                            context=window, actions=history, **cond)  # fmt: skip
        if to_frame is not None:
            next_frame = to_frame(next_frame, window[:, -1])
        frames.append(next_frame)
        window = torch.cat([window[:, 1:], next_frame[:, None]], dim=1)
    return torch.stack(frames, dim=1)
