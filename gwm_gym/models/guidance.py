"""State guidance: the dream's next frame pulled to the hand position its state transition predicts.

Dimensions: B batch, M latent tokens, C latent channels.

Fed its own frames, the DiT lets the arm fall behind the robot state, and it does not read the state to catch up
("Why the dream drifts" in docs/results/2026-12-23-context-and-drift.md); the state transition's hand, meanwhile,
stays close to the real one. After the DiT samples a frame, a few gradient steps on its latents lower the distance
between the hand the state head reads in the frame and the transition's hand, the way reconstruction guidance
steers a diffusion sample towards an observation through a differentiable measurement (Chung et al. 2023). Each step
has a fixed size, the root mean square change over the frame's latents, so the latents move only as far as the
steps allow, and a frame whose hand is already within ``tolerance`` of the state is left as it is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class GuidanceConfig:
    """How the dream's frames are guided to the state (off by default: checkpoints written before it)."""

    steps: int = 0
    """gradient steps per dream step (0: no guidance)"""
    step_size: float = 0.02
    """the root mean square change of a frame's (normalised) latents in one step, > 0"""
    tolerance: float = 0.01
    """metres: a frame whose read hand lies this close to the state's takes no further step, > 0"""

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"guidance steps must be >= 0, got {self.steps}")
        if self.step_size <= 0 or self.tolerance <= 0:
            raise ValueError(f"guidance step_size and tolerance must be > 0, got {self.step_size} and "
                             f"{self.tolerance}")


def guide(latents: Tensor, read: Callable[[Tensor], Tensor], target: Tensor, config: GuidanceConfig) -> Tensor:
    """``latents [B, M, C]`` after ``config.steps`` steps down the gradient of ``|read(latents) - target|``, the
    distance per row between the position ``read`` finds (``[B, 3]``, differentiable) and ``target [B, 3]``; each
    step normalised to ``config.step_size`` (root mean square over the row's latents), none for rows already within
    ``config.tolerance``; under ``torch.inference_mode`` too (``read`` must then copy any inference tensor it
    holds, as :meth:`~gwm_gym.models.world_model.GaussianWorldModel.guided` does)."""
    with torch.inference_mode(False), torch.enable_grad():  # also under inference_mode: clones leave it
        x, target = latents.detach().clone(), target.to(latents).clone()
        for _ in range(config.steps):
            x.requires_grad_(True)
            distance = (read(x) - target).norm(dim=-1)
            (grad,) = torch.autograd.grad(distance.sum(), x)
            rms = grad.square().mean(dim=(1, 2), keepdim=True).sqrt().clamp_min(1e-12)
            far = (distance.detach() > config.tolerance)[:, None, None]
            x = (x - config.step_size * far * grad / rms).detach()
    return x
