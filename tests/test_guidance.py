"""State guidance: fixed-size gradient steps that pull a frame's read position to a target."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from gwm_gym.models.guidance import GuidanceConfig, guide


def read_mean(x: Tensor) -> Tensor:
    """A differentiable reading ``[B, 3]``: the mean of the first three channels over the tokens, squashed."""
    return torch.tanh(x[..., :3].mean(dim=1))


def test_each_step_moves_the_latents_by_the_step_size_towards_the_target() -> None:
    """Every step changes a row's latents by ``step_size`` (root mean square); steps lower the distance, five more
    than one (fixed-size steps then hover around the target, within about a step of it)."""
    x = torch.randn(2, 8, 4, generator=torch.Generator().manual_seed(0))
    target = torch.tensor([[0.5, -0.5, 0.2], [-0.3, 0.1, 0.4]])
    before = (read_mean(x) - target).norm(dim=-1)
    one = guide(x, read_mean, target, GuidanceConfig(steps=1, step_size=0.05, tolerance=1e-4))
    torch.testing.assert_close((one - x).square().mean(dim=(1, 2)).sqrt(), torch.full((2,), 0.05))
    after = [(read_mean(guide(x, read_mean, target, GuidanceConfig(steps=n, step_size=0.05, tolerance=1e-4)))
              - target).norm(dim=-1) for n in (1, 5, 20)]
    assert (after[0] < before).all() and (after[1] < after[0]).all() and (after[2] < before / 2).all()
    assert not x.requires_grad and not one.requires_grad


def test_rows_within_tolerance_and_zero_steps_are_left_as_they_are() -> None:
    """A row whose reading is within ``tolerance`` of its target does not move (the other does); no steps change
    nothing."""
    x = torch.randn(2, 8, 4, generator=torch.Generator().manual_seed(1))
    target = read_mean(x).detach().clone()
    target[1] += 0.3
    out = guide(x, read_mean, target, GuidanceConfig(steps=3, tolerance=0.01))
    assert torch.equal(out[0], x[0]) and not torch.equal(out[1], x[1])
    assert torch.equal(guide(x, read_mean, target, GuidanceConfig(steps=0)), x)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"steps": -1}, "guidance steps must be >= 0, got -1"),
    ({"step_size": 0.0}, "guidance step_size and tolerance must be > 0, got 0.0 and 0.01"),
    ({"tolerance": -1.0}, "guidance step_size and tolerance must be > 0, got 0.02 and -1.0"),
])
def test_config_refuses_bad_values(kwargs: dict, message: str) -> None:
    """Negative steps and non-positive sizes are refused, naming the values."""
    with pytest.raises(ValueError, match=message):
        GuidanceConfig(**kwargs)


def test_guidance_runs_under_inference_mode_as_under_no_grad() -> None:
    """Inside ``torch.inference_mode`` (where autograd is off) the steps are those taken under ``no_grad``."""
    x = torch.randn(2, 8, 4, generator=torch.Generator().manual_seed(2))
    target = torch.tensor([[0.5, -0.5, 0.2], [-0.3, 0.1, 0.4]])
    config = GuidanceConfig(steps=3, step_size=0.05)
    with torch.no_grad():
        expected = guide(x, read_mean, target, config)
    with torch.inference_mode():
        inferred = guide(x.clone(), read_mean, target.clone(), config)
    torch.testing.assert_close(inferred, expected)
