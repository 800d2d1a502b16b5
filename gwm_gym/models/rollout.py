"""Training windows and batched autoregressive rollouts of the latent dynamics, under one action alignment.

Alignment: ``a_t`` is the action taken at frame ``x_t``; it moves the scene to ``x_{t+1}``. The prediction of
``x_{t+1}`` is conditioned on the T context frames ``x_{t-T+1..t}`` and the A actions ``a_{t-A+1..t}`` (oldest
first; the last one is the action taken at the last context frame). Before an episode's start the context is
padded: frame 0 repeated and zero actions, which is exactly what a dream holds right after a reset.
:func:`context_indices` is the one place that alignment is written; training windows, evaluation starts, the
real twin's branch state and the dream's step all go through it or through :func:`rollout_step`.

Dimensions: B batch (episodes), L frames of an episode, K windows (starts), H rollout horizon, M tokens,
C channels, T context frames, A action history, D action dimension.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor


def context_indices(t0: Tensor, context_frames: int, action_history: int) -> tuple[Tensor, Tensor]:
    """Which frames and actions the prediction made at frame ``t0`` is conditioned on.

    Args:
        t0: ``[K]`` int64 last context frames, each >= 0.
        context_frames: T >= 1.
        action_history: A >= 1.

    Returns:
        ``(frame_index [K, T], action_index [K, A - 1])``: frames x_{t0-T+1..t0} clamped to 0 (frame 0 repeated
        before the start) and past actions a_{t0-A+1..t0-1}, -1 before the start (a zero action); oldest first.

    Raises:
        ValueError: for T or A below 1 or a negative start.
    """
    if context_frames < 1 or action_history < 1:
        raise ValueError(f"need context_frames >= 1 and action_history >= 1, got {context_frames} and {action_history}")
    if t0.numel() and int(t0.min()) < 0:
        raise ValueError(f"starts must be >= 0, got {t0.tolist()}")
    frame_index = (t0[:, None] + torch.arange(1 - context_frames, 1, device=t0.device)).clamp(min=0)
    action_index = (t0[:, None] + torch.arange(1 - action_history, 0, device=t0.device)).clamp(min=-1)
    return frame_index, action_index


def context_window(
    frames: Tensor, actions: Tensor, t0: int | Tensor, context_frames: int, action_history: int
) -> tuple[Tensor, Tensor]:
    """The context and past actions at frame ``t0`` of one episode, start padded as a dream holds them.

    Args:
        frames: ``[L, ...]`` frames x_0..x_{L-1} (e.g. ``[L, M, C]`` latents, or ``arange(L)`` for indices).
        actions: ``[L', D]`` with ``actions[t]`` = a_t; a_0..a_{t0-1} are read, so L' >= t0 (when A > 1).
        t0: the last context frame, an int (or 0-d tensor) or ``[K]`` int64 starts, each in ``[0, L - 1]``.
        context_frames: T.
        action_history: A.

    Returns:
        ``(context [T, ...], past_actions [A - 1, D])`` for one start, ``[K, T, ...]`` and ``[K, A - 1, D]``
        for K starts.

    Raises:
        ValueError: a start outside the episode, or too few actions before it.
    """
    if actions.ndim != 2:
        raise ValueError(f"actions must be [L', D], got {list(actions.shape)}")
    starts = torch.as_tensor(t0, dtype=torch.long, device=frames.device)
    scalar, starts = starts.ndim == 0, starts.reshape(-1)
    frame_index, action_index = context_indices(starts, context_frames, action_history)
    last = int(starts.max()) if starts.numel() else 0
    if last >= frames.shape[0]:
        raise ValueError(f"start {last} is outside the episode's {frames.shape[0]} frames")
    if action_history > 1 and last > actions.shape[0]:
        raise ValueError(f"start {last} needs the {last} actions before it, got {actions.shape[0]}")
    padded = torch.cat([actions.new_zeros(1, actions.shape[1]), actions.to(frames.device)])  # row 0: the zero action
    context, past = frames[frame_index], padded[action_index + 1]
    return (context[0], past[0]) if scalar else (context, past)


def dynamics_windows(
    frames: Tensor, actions: Tensor, context_frames: int, action_history: int, padded: bool = False
) -> tuple[Tensor, Tensor, Tensor]:
    """Every training window of a batch of episodes.

    A window ends at a frame t <= L - 2. Without ``padded`` t >= T - 1 and t >= A - 1, so nothing is padded;
    with it every t >= 0, the early ones padded as :func:`context_window` pads them (a dream's start).

    Args:
        frames: ``[B, L, M, C]`` latent frames x_0..x_{L-1}.
        actions: ``[B, L - 1, D]`` (or ``[B, L, D]``, the last unused) with ``actions[:, t]`` = a_t.
        context_frames: T.
        action_history: A.
        padded: include the windows that reach before the episode's start.

    Returns:
        ``(context [B K, T, M, C], history [B K, A, D], target [B K, M, C])``, episode-major, where
        K = L - max(T, A) (L - 1 when ``padded``).

    Raises:
        ValueError: if the shapes disagree or the episodes are too short for one window.
    """
    if frames.ndim != 4 or actions.ndim != 3:
        raise ValueError(
            f"frames must be [B, L, M, C] and actions [B, L-1, D], got {list(frames.shape)} and {list(actions.shape)}"
        )
    B, L = frames.shape[:2]
    if actions.shape[0] != B or actions.shape[1] not in (L - 1, L):
        raise ValueError(f"actions must be [B={B}, L-1={L - 1} (or L), D] for {L} frames, got {list(actions.shape)}")
    T, A = context_frames, action_history
    first = 0 if padded else max(T, A) - 1
    if T < 1 or A < 1 or L - 1 - first < 1:
        raise ValueError(f"episodes of {L} frames hold no window of T={T} context frames and A={A} actions")
    t = torch.arange(first, L - 1, device=frames.device)  # [K] last context frame of each window
    windows = [context_window(frames[b], actions[b], t, T, A) for b in range(B)]
    context = torch.stack([w[0] for w in windows])  # [B, K, T, M, C]
    history = torch.cat([torch.stack([w[1] for w in windows]), actions[:, t, None]], dim=2)  # [B, K, A, D]
    target = frames[:, t + 1]  # [B, K, M, C]
    return context.flatten(0, 1), history.flatten(0, 1), target.flatten(0, 1)


StepFn = Callable[[Tensor, Tensor], Tensor]
"""``step(window [B, T, M, C], history [B, A, D]) -> next frame [B, M, C]``, e.g.
:meth:`gwm_gym.models.world_model.GaussianWorldModel.predict` with its anchors and generator bound."""


def rollout_step(step: StepFn, context: Tensor, past_actions: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Take ``action [B, D]`` at the last context frame: predict the next frame and shift both windows.

    Args:
        step: the one-step model (see :data:`StepFn`).
        context: ``[B, T, M, C]`` frames x_{t-T+1..t}.
        past_actions: ``[B, A - 1, D]`` actions a_{t-A+1..t-1}.
        action: ``[B, D]`` a_t.

    Returns:
        ``(next_frame [B, M, C], context [B, T, M, C], past_actions [B, A - 1, D])``: x_{t+1} and the windows
        that end at it.
    """
    history = torch.cat([past_actions, action[:, None]], dim=1)  # [B, A, D] a_{t-A+1..t}
    next_frame = step(context, history)
    return next_frame, torch.cat([context[:, 1:], next_frame[:, None]], dim=1), history[:, 1:]


@torch.no_grad()
def autoregressive_rollout(step: StepFn, context: Tensor, actions: Tensor, past_actions: Tensor) -> Tensor:
    """Imagine H frames ahead, batched over B: :func:`rollout_step` H times, the model's own frames fed back.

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
        raise ValueError(
            f"actions must be [B={B}, H, D] and past_actions [B, A-1, D] with the same D, got "
            f"{list(actions.shape)} and {list(past_actions.shape)}"
        )
    frames = []
    for h in range(actions.shape[1]):
        next_frame, context, past_actions = rollout_step(step, context, past_actions, actions[:, h])
        frames.append(next_frame)
    return torch.stack(frames, dim=1)
