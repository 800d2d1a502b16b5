"""The metrics of ``gwm-gym evaluate`` over its rollouts: the methods compared, one rollout's scores, the summary.

Dimensions: H horizon.

Each rollout scores every method of :data:`METHODS` at each of its H steps (:class:`RolloutScores`);
:func:`summarise` turns them into the result ``gwm-gym evaluate`` writes as ``metrics.json``: the per-step image
metrics and the reward scores averaged over rollouts, the moved-region PSNR and the stale share pooled over their
pixels, and the state errors, over all rollouts and over each episode kind's (see :mod:`gwm_gym.evaluate`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from gwm_gym.data.exploration import LEGACY_EXPLORATION
from gwm_gym.metrics import pooled_psnr

METHODS = ("gwm", "gwm_memory", "copy_last", "vae")
MOVED_METHODS = ("gwm", "gwm_memory", "copy_last", "vae")
"""the methods scored on the moved region (``vae``: the ceiling of any dynamics decoded by this VAE)"""
STALE_METHODS = ("gwm", "gwm_memory", "vae")
"""the methods whose stale share is reported: those of :data:`MOVED_METHODS` but ``copy_last``, which shows the start
frame itself and so is stale on every moved pixel (share 1) by construction"""
STATE_ROWS = {"gwm": "gwm (the dream's state)", "shown": "shown (state head on the dream's frames)",
              "constant": "constant (start state held)"}
"""the state errors reported: the dream's own state (its state transition's, or the state head's reading of its
frames for models without one), the state head's reading of the dream's frames (where the arm is drawn), and the
start state held constant"""
KINDS = ("expert", "random")
"""the held-out episodes' behaviour kinds every moved-region and state metric is split by"""


@dataclass
class RolloutScores:
    """What one rollout of H steps scores, each value per step ``[H]``.

    Attributes:
        images: ``{method: {"psnr" | "ssim" | "depth_error": [H]}}`` of every method of :data:`METHODS`.
        moved: ``{method: (squared error sum [H], moved pixels [H])}`` of :data:`MOVED_METHODS`.
        stale: ``{method: (stale pixels [H], moved pixels [H])}`` of :data:`STALE_METHODS`.
        states: ``{"gwm" | "shown" | "constant": (hand [H], object [H])}`` errors in cm (see :data:`STATE_ROWS`);
            None without a state head.
        chamfer: the decoded prediction's Chamfer distance to the real foreground, metres.
        reward, true_reward: the predicted and the real rewards.
        success_hit: whether the predicted success (logit > 0) was the real one.
        kind: the behaviour kind of its episode (see :data:`KINDS`).
    """

    images: dict[str, dict[str, Tensor]]
    moved: dict[str, tuple[Tensor, Tensor]]
    stale: dict[str, tuple[Tensor, Tensor]]
    states: dict[str, tuple[Tensor, Tensor]] | None
    chamfer: Tensor
    reward: Tensor
    true_reward: Tensor
    success_hit: Tensor
    kind: str


def summarise(rollouts: list[RolloutScores], horizon: int, report_horizons: tuple[int, ...],
              state_horizons: tuple[int, ...]) -> dict:
    """The result of ``gwm-gym evaluate`` but the settings it records besides (``sampling_steps``, ``guidance``,
    ``driver``, left None here): the rollout count, the per-horizon image metrics, Chamfer distance and reward
    scores, then the moved-region PSNR, stale share and state errors of all rollouts and of each kind's.

    Args:
        rollouts: every rollout's scores, in the order they ran.
        horizon: H, their steps.
        report_horizons: horizons the table lists (the moved-region metrics also at 25 when within H).
        state_horizons: horizons of the state errors (those beyond H dropped).
    """
    table = {m: {k: torch.stack([r.images[m][k] for r in rollouts]).mean(0).tolist()  # [H] mean over rollouts
                 for k in rollouts[0].images[m]} for m in rollouts[0].images}
    rp, rt = torch.cat([r.reward for r in rollouts]).cpu(), torch.cat([r.true_reward for r in rollouts]).cpu()
    corr = float(np.corrcoef(rp.numpy(), rt.numpy())[0, 1]) if rt.std() > 0 and rp.std() > 0 else float("nan")
    result = {
        "rollouts": len(rollouts),
        "sampling_steps": None,
        "guidance": None,
        "horizon": horizon,
        "report_horizons": list(report_horizons),
        "per_horizon": table,
        "chamfer_m": torch.stack([r.chamfer for r in rollouts]).mean(0).tolist(),
        "reward_mae": float((rp - rt).abs().mean()),
        "reward_corr": corr,
        "success_acc": float(torch.cat([r.success_hit for r in rollouts]).float().mean()),
    }
    return result | _moved_and_state(rollouts, horizon, report_horizons, state_horizons)


def _moved_and_state(rollouts: list[RolloutScores], horizon: int, report_horizons: tuple[int, ...],
                     state_horizons: tuple[int, ...]) -> dict:
    """The moved-region PSNR, the stale share and the state errors over all rollouts and over each kind's (None for
    a kind without rollouts; state errors None without a state head)."""
    moved_hs = sorted({*report_horizons, *([25] if 25 <= horizon else [])})
    state_hs = sorted({h for h in state_horizons if h <= horizon})

    def summary(rows: list[RolloutScores]) -> dict:
        pooled: dict[str, list] = {}
        for m in MOVED_METHODS:
            sse = torch.stack([r.moved[m][0] for r in rows]).sum(0)
            pixels = torch.stack([r.moved[m][1] for r in rows]).sum(0)
            pooled[m] = [_finite_or_none(pooled_psnr(sse, pixels)[h - 1]) for h in moved_hs]
        pooled["pixels"] = [int(pixels[h - 1]) for h in moved_hs]  # the same mask for every method
        shares = {}
        for m in STALE_METHODS:
            n_stale, n_moved = (torch.stack([r.stale[m][j] for r in rows]).sum(0).double() for j in (0, 1))
            share = n_stale / n_moved  # NaN where no pixel moved
            shares[m] = [_finite_or_none(share[h - 1]) for h in moved_hs]
        states = None
        if rows[0].states is not None:
            states = {}
            for who in STATE_ROWS:
                hand, obj = (torch.stack([r.states[who][j] for r in rows]).mean(0) for j in (0, 1))
                states[who] = {"hand_cm": [float(hand[h - 1]) for h in state_hs],
                               "object_cm": [float(obj[h - 1]) for h in state_hs]}
        return {"rollouts": len(rows), "moved_psnr": pooled, "stale_share": shares, "state_errors": states}

    everything = summary(rollouts)
    by_kind = {}
    for kind in dict.fromkeys([*KINDS, *sorted({r.kind for r in rollouts})]):
        rows = [r for r in rollouts if r.kind == kind]
        by_kind[kind] = summary(rows) if rows else None  # None: no held-out episode of this kind
    return {"moved_horizons": moved_hs, "moved_psnr": everything["moved_psnr"],
            "stale_share": everything["stale_share"], "state_horizons": state_hs,
            "state_errors": everything["state_errors"], "by_kind": by_kind}


def _finite_or_none(value: Tensor) -> float | None:
    """A PSNR or share as a JSON number: None where no pixel moved (NaN), +inf stays a float."""
    return None if value.isnan() else float(value)


def random_driver(exploration: dict) -> dict:
    """What drove the random actions of a dataset, from its manifest's ``exploration`` (a setting it lacks at its
    :data:`~gwm_gym.data.exploration.LEGACY_EXPLORATION` value): ``{"random_process": "uniform" | "ou" | "mixed",
    "ou_theta": float, or None for "uniform"}``."""
    settings = {**LEGACY_EXPLORATION, **exploration}
    process = settings["random_process"]
    return {"random_process": process, "ou_theta": None if process == "uniform" else settings["ou_theta"]}
