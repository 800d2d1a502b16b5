"""The losses of the training stages that fine-tuning shares: the reward head's on drawn windows, the DiT's EDM
loss on a batch of its windows (the VAE's is :func:`~gwm_gym.models.vae.vae_loss`, the state transition's
:meth:`~gwm_gym.training.batches.TransitionBatches.loss`).

Dimensions: N windows, M tokens, C latent channels, T context frames, A action history, S state dims.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from gwm_gym.distributed import BatchDraw
from gwm_gym.models.edm import edm_loss
from gwm_gym.models.noise import Generators
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.training.batches import RewardSource, dynamics_condition, reward_windows


def reward_batch_loss(model: GaussianWorldModel, sources: Sequence[RewardSource], window: int, batch: int,
                      draw: BatchDraw) -> tuple[Tensor, Tensor, Tensor]:
    """The reward head's ``(total, symlog MSE, success BCE)`` on this process's rows of ``batch`` windows of
    ``window`` transitions (or whole shorter episodes) drawn from ``sources`` by ``draw``."""
    picked, starts = [], []
    for _ in range(batch):
        src = sources[int(torch.randint(len(sources), (1,), generator=draw.generator))]
        starts.append(int(torch.randint(max(1, src[3].shape[0] - window + 1), (1,), generator=draw.generator)))
        picked.append(src)
    rows = draw.processes.rows(batch)
    out, reward, success = reward_windows(model, picked[rows], starts[rows], window)
    return model.reward_head.loss(out, reward, success)


def dynamics_loss(model: GaussianWorldModel, windows: Sequence[Tensor], generators: Generators,
                  state_noise: float) -> Tensor:
    """The DiT's EDM loss on a batch of :func:`episode_windows` (their first six fields)."""
    ctx, act, target, pos, states, task = windows[:6]
    cond = {"positions": pos} if model.config.dit.positions == "xyz" else {}
    return edm_loss(model.denoiser, model.diffusion_target(target, ctx[:, -1]), generators, model.config.edm,
                    context=model.dynamics_context(ctx), actions=act, **cond,
                    **dynamics_condition(model, states, task, state_noise, generators))
