"""Tests for gwm_gym.models.memory: the real start frame where nothing is predicted to change."""

from __future__ import annotations

import pytest
import torch

from gwm_gym.models.memory import memory_composite


@pytest.mark.parametrize("reach", [0, 4])
def test_unchanged_prediction_shows_the_real_start_frame(reach: int) -> None:
    """A prediction equal to the model's start render gives back the real start frame exactly, however little of
    it the start render shows."""
    gen = torch.Generator().manual_seed(0)
    start_render, real = torch.rand(2, 8, 8, 3, generator=gen), torch.rand(1, 8, 8, 3, generator=gen)
    noisy = (start_render + 0.01 * torch.randn(start_render.shape, generator=gen)).clamp(0, 1)  # below threshold
    torch.testing.assert_close(memory_composite(noisy, start_render, real, reach=reach), real.expand(2, -1, -1, -1))


def test_predicted_change_is_shown_with_its_dilated_border() -> None:
    """Where the prediction differs the prediction is shown, one pixel beyond the change; elsewhere real (a start
    render that shows the real start frame everywhere: the change spreads no further)."""
    start_render, real = torch.full((1, 9, 9, 3), 0.5), torch.full((1, 9, 9, 3), 0.5)
    predicted = start_render.clone()
    predicted[0, 4, 4] = 1.0
    out = memory_composite(predicted, start_render, real, dilate=1)
    torch.testing.assert_close(out[0, 3:6, 3:6], predicted[0, 3:6, 3:6])
    assert (out[0, :3] == 0.5).all() and (out[0, 6:] == 0.5).all()


def test_a_thin_part_the_model_misses_goes_with_the_part_that_moved() -> None:
    """A blob moves away and the model's renders lack the thin finger attached to it: the finger's start pixels are
    not shown (no ghost) with ``reach`` covering its length, stay behind without it, and a thin static part the
    model misses away from any change stays real."""
    background, blob, finger, wire = 0.2, 0.8, 0.9, 0.6
    real = torch.full((1, 16, 16, 3), background)
    real[0, 2:6, 2:6] = blob
    real[0, 6:9, 3] = finger  # three pixels below the blob
    real[0, 14, 8:15] = wire  # static, far from the blob
    start_render = real.clone()
    start_render[0, 6:9, 3] = background  # the model draws neither thin part
    start_render[0, 14, 8:15] = background
    predicted = torch.full((1, 16, 16, 3), background)
    predicted[0, 2:6, 10:14] = blob  # the blob moved right; the predicted render has no finger either
    ghost = memory_composite(predicted, start_render, real, reach=0)
    assert (ghost[0, 7:9, 3] == finger).all()  # beyond the dilated border the start frame's finger stays
    clean = memory_composite(predicted, start_render, real, reach=4)
    torch.testing.assert_close(clean[0, 6:9, 3], predicted[0, 6:9, 3])
    assert (clean[0, 14, 8:15] == wire).all()
    torch.testing.assert_close(clean[0, 2:6], predicted[0, 2:6])
