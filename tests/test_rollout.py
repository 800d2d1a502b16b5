"""Tests for gwm_gym.models.rollout's one action/context alignment: start padding, windows and the rollout step."""

from __future__ import annotations

import pytest
import torch

from gwm_gym.models.rollout import autoregressive_rollout, context_window, dynamics_windows, rollout_step

D = 2


def episode(L: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames ``[L, 1, 1]`` holding their own index and actions ``[L - 1, D]`` holding 100 + their index."""
    frames = torch.arange(L, dtype=torch.float32)[:, None, None]
    actions = (100 + torch.arange(L - 1, dtype=torch.float32))[:, None].expand(-1, D)
    return frames, actions


@pytest.mark.parametrize(("T", "A"), [(1, 1), (2, 3), (3, 2), (4, 4)])
def test_context_window_pads_the_start_with_frame_zero_and_zero_actions(T: int, A: int) -> None:
    """At t0 the context is x_{t0-T+1..t0} and the past actions a_{t0-A+1..t0-1}, frame 0 and zeros before 0."""
    frames, actions = episode(8)
    for t0 in range(8):
        context, past = context_window(frames, actions, t0, T, A)
        assert context[:, 0, 0].tolist() == [max(i, 0) for i in range(t0 - T + 1, t0 + 1)]
        assert past[:, 0].tolist() == [100 + i if i >= 0 else 0 for i in range(t0 - A + 1, t0)]
        assert past.shape == (A - 1, D)
    batched, batched_past = context_window(frames, actions, torch.tensor([0, 5]), T, A)
    torch.testing.assert_close(batched[1], context_window(frames, actions, 5, T, A)[0])
    torch.testing.assert_close(batched_past[0], torch.zeros(A - 1, D))


def test_context_window_rejects_starts_outside_the_episode() -> None:
    """A start past the last frame, before frame 0, or without the actions before it raises a ValueError."""
    frames, actions = episode(4)
    with pytest.raises(ValueError, match="start 4 is outside the episode's 4 frames"):
        context_window(frames, actions, 4, 2, 2)
    with pytest.raises(ValueError, match="starts must be >= 0"):
        context_window(frames, actions, -1, 2, 2)
    with pytest.raises(ValueError, match="needs the 3 actions before it, got 2"):
        context_window(frames, actions[:2], 3, 2, 2)


@pytest.mark.parametrize(("T", "A"), [(2, 3), (3, 2), (2, 2)])
def test_padded_windows_are_the_context_windows_and_extend_the_full_ones(T: int, A: int) -> None:
    """Padded training windows at t are context_window(t) plus a_t with target x_{t+1}; from t = max(T, A) - 1
    on they are exactly the unpadded windows."""
    frames, actions = episode(9)
    context, history, target = dynamics_windows(frames[None], actions[None], T, A, padded=True)
    assert context.shape[0] == 8
    for t in range(8):
        expected_context, past = context_window(frames, actions, t, T, A)
        torch.testing.assert_close(context[t], expected_context)
        torch.testing.assert_close(history[t], torch.cat([past, actions[t : t + 1]]))
        torch.testing.assert_close(target[t], frames[t + 1])
    full = dynamics_windows(frames[None], actions[None], T, A)
    first = max(T, A) - 1
    for padded_part, full_part in zip((context, history, target), full):
        torch.testing.assert_close(padded_part[first:], full_part)


def test_rollout_is_rollout_step_repeated() -> None:
    """autoregressive_rollout feeds rollout_step's shifted windows back: the same frames step by step."""
    gen = torch.Generator().manual_seed(0)
    context, past = torch.randn(2, 3, 4, 5, generator=gen), torch.randn(2, 1, 5, generator=gen)
    actions = torch.randn(2, 4, 5, generator=gen)

    def step(window: torch.Tensor, history: torch.Tensor) -> torch.Tensor:
        return window.mean(1) + history.sum(1)[:, None]

    frames = autoregressive_rollout(step, context, actions, past)
    for h in range(4):
        next_frame, context, past = rollout_step(step, context, past, actions[:, h])
        torch.testing.assert_close(frames[:, h], next_frame)
        torch.testing.assert_close(context[:, -1], next_frame)
        torch.testing.assert_close(past[:, -1], actions[:, h])
