"""Tests for gwm_gym.models.memory: the real start frame where nothing is predicted to change."""

from __future__ import annotations

import torch

from gwm_gym.models.memory import memory_composite


def test_unchanged_prediction_shows_the_real_start_frame() -> None:
    """A prediction equal to the model's start render gives back the real start frame exactly."""
    gen = torch.Generator().manual_seed(0)
    start_render, real = torch.rand(2, 8, 8, 3, generator=gen), torch.rand(1, 8, 8, 3, generator=gen)
    noisy = (start_render + 0.01 * torch.randn(start_render.shape, generator=gen)).clamp(0, 1)  # below threshold
    torch.testing.assert_close(memory_composite(noisy, start_render, real), real.expand(2, -1, -1, -1))


def test_predicted_change_is_shown_with_its_dilated_border() -> None:
    """Where the prediction differs the prediction is shown, one pixel beyond the change; elsewhere real."""
    start_render, real = torch.zeros(1, 9, 9, 3), torch.full((1, 9, 9, 3), 0.5)
    predicted = start_render.clone()
    predicted[0, 4, 4] = 1.0
    out = memory_composite(predicted, start_render, real, dilate=1)
    torch.testing.assert_close(out[0, 3:6, 3:6], predicted[0, 3:6, 3:6])
    assert (out[0, :3] == 0.5).all() and (out[0, 6:] == 0.5).all()
