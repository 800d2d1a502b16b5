"""The validations of the training stages and of their fine-tuning, on held-out episodes: the state transition's
open-loop position errors, the reward head's errors over whole episodes and the DiT's one-step latent error, each
beside a baseline that predicts nothing.

Dimensions: N windows or rollouts, K rollout steps, M tokens, C latent channels.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from gwm_gym.models.state import position_errors
from gwm_gym.models.transition import StateTransition
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.training.batches import (
    RewardSource,
    StateRun,
    action_histories,
    dynamics_condition,
    reward_windows,
    run_target,
)

MOMENT_STRIDE = 5
"""steps between the moments of a held-out episode that :func:`transition_validation` also rolls out from"""


@torch.no_grad()
def transition_validation(transition: StateTransition, runs: Sequence[StateRun],
                          action_history: int) -> dict[str, float]:
    """Hand and object position errors (cm) of open-loop rollouts of ``runs`` beside those of the start state held
    constant: from their first frame at 1, 10 and 25 steps (``val_*`` and ``const_*``, those within the shortest
    run), and from every :data:`MOMENT_STRIDE`-th moment of each run at 1 and 10 steps (``moment_*``, those that fit
    in it; the branches a model-based agent imagines start at any moment, where an arm in mid-motion or in contact
    errs more than from a still start)."""
    horizon = min(r.action.shape[0] for r in runs)
    histories = [action_histories(r.action, action_history) for r in runs]
    out = _open_loop_errors(transition, [(r, h, 0) for r, h in zip(runs, histories)], horizon, (1, 10, 25), "")
    for h in (1, 10):
        starts = [(r, hist, t) for r, hist in zip(runs, histories)
                  for t in range(0, r.action.shape[0] - h + 1, MOMENT_STRIDE)]
        if starts:
            out.update(_open_loop_errors(transition, starts, h, (h,), "moment_"))
    return out


def _open_loop_errors(transition: StateTransition, starts: Sequence[tuple[StateRun, Tensor, int]], horizon: int,
                      steps: Sequence[int], prefix: str) -> dict[str, float]:
    """Mean hand and object errors (cm) at ``steps`` (those within ``horizon``) of ``horizon``-step rollouts from each
    ``(run, its action histories, start)``, and of the start state held constant, keyed ``<prefix>val_*`` and
    ``<prefix>const_*``."""
    obs = torch.stack([r.obs[t] for r, _, t in starts])
    histories = torch.stack([h[t : t + horizon] for _, h, t in starts])
    target = torch.stack([run_target(r)[t] for r, _, t in starts]) if transition.config.hand_target else None
    predicted = transition.rollout(obs, histories, torch.tensor([r.task for r, _, _ in starts], device=obs.device),
                                   target)
    real = torch.stack([r.obs[t + 1 : t + horizon + 1] for r, _, t in starts])
    hand, obj = position_errors(predicted, real, transition.layout)
    const_hand, const_obj = position_errors(obs[:, None].expand_as(real), real, transition.layout)
    out = {}
    for h in steps:
        if h <= horizon:
            out.update({f"{prefix}val_hand_cm_h{h}": hand[:, h - 1].mean().item(),
                        f"{prefix}const_hand_cm_h{h}": const_hand[:, h - 1].mean().item(),
                        f"{prefix}val_object_cm_h{h}": obj[:, h - 1].mean().item(),
                        f"{prefix}const_object_cm_h{h}": const_obj[:, h - 1].mean().item()})
    return out


@torch.no_grad()
def reward_validation(model: GaussianWorldModel, sources: Sequence[RewardSource]) -> dict[str, float]:
    """The reward head's mean absolute reward error and success accuracy over whole episodes ``sources``."""
    errors, hits, count = [], 0, 0
    for src in sources:
        out, reward, success = reward_windows(model, [src], [0], src[3].shape[0])
        errors.append((out.reward[0] - reward[0]).abs())
        hits += int(((out.success_logit[0] > 0) == success[0]).sum())
        count += success.numel()
    return {"val_reward_mae": torch.cat(errors).mean().item(), "val_success_acc": hits / count}


@torch.no_grad()
def dynamics_errors(model: GaussianWorldModel, windows: Sequence[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """The DiT's one-step prediction ``[N, M, C]`` of :func:`episode_windows` (their first six fields; fixed sampling
    noise, real states as its conditioning), its squared error and copying the last context frame's (``[N, M, C]``
    each)."""
    ctx, act, target, pos, states, task = windows[:6]
    cond = dynamics_condition(model, states, task)
    pred = model.predict(ctx, act, pos, torch.Generator().manual_seed(0), cond.get("states"), task=task,
                         points=cond.get("points"))
    return pred, (pred - target).square(), (ctx[:, -1] - target).square()


def dynamics_validation(model: GaussianWorldModel, windows: Sequence[Tensor]) -> dict[str, float]:
    """The DiT's one-step MSE on :func:`episode_windows` (:func:`dynamics_errors`), beside copying the last context
    frame's."""
    _, error, copy_last = dynamics_errors(model, windows)
    return {"val_mse": error.mean().item(), "copy_last_mse": copy_last.mean().item()}
