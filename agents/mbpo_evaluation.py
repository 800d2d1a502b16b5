"""The evaluations of an MBPO run: the agent on real layouts held out from training, and its ``progress.csv``.

Every ``eval_every`` real steps (and before the first) the agent plays ``eval_episodes`` real layouts (seeds
``eval_seed`` on, deterministic actions), and a row of :data:`COLUMNS` goes to ``<out>/progress.csv``: its scores, the
model's losses since the last row, the imagination's counts, the process's memory and where the wall time went.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gwm_gym.agents.train import run_real_episodes
from gwm_gym.atomic import write_text_atomic
from gwm_gym.envs.real import RealEnv
from gwm_gym.models.world_model import GaussianWorldModel

if TYPE_CHECKING:
    from gwm_gym.agents.mbpo import MBPOConfig

PROGRESS_FILE = "progress.csv"
PARTS = ("real", "agent", "imagination", "model", "eval")
"""where the wall time goes, per part (``<part>_s`` columns of the CSV)"""
COLUMNS = ("real_steps", "success_rate", "mean_return", "transition_loss", "reward_loss", "dynamics_loss", "imagined",
           "cut_rollouts", "rss_mb", "wall_s", *(f"{p}_s" for p in PARTS))
LOSSES = ("transition", "reward", "dynamics")
"""the model losses a row averages (``<loss>_loss`` columns; NaN without an update since the last row)"""


def held_out_scores(config: MBPOConfig, model: GaussianWorldModel, act: Callable[[np.ndarray], np.ndarray],
                    ) -> dict[str, Any]:
    """``act`` on the evaluation layouts, in the run's observation mode (see
    :func:`~gwm_gym.agents.train.run_real_episodes`)."""
    env = RealEnv(config.task, obs_mode=config.obs_mode, model=model, capture=config.captured)
    seeds = [config.eval_seed + k for k in range(config.eval_episodes)]
    try:
        return run_real_episodes(env, act, seeds)
    finally:
        env.close()


def random_scores(config: MBPOConfig, model: GaussianWorldModel) -> dict[str, Any]:
    """A uniform random policy on the evaluation layouts (the floor of the curves)."""
    env = RealEnv(config.task, obs_mode="state", model=model, capture=False)
    env.action_space.seed(config.seed)
    try:
        seeds = [config.eval_seed + k for k in range(config.eval_episodes)]
        result = run_real_episodes(env, lambda obs: env.action_space.sample(), seeds)
    finally:
        env.close()
    return {"success_rate": result["success_rate"], "mean_return": result["mean_return"]}


def progress_row(real_steps: int, scores: dict[str, Any], losses: list[dict[str, float]], imagined: int, cuts: int,
                 rss_mb: float, wall_s: float, seconds: dict[str, float]) -> dict[str, Any]:
    """A row of :data:`COLUMNS`: the agent's ``scores`` (:func:`held_out_scores`), the mean of each of
    :data:`LOSSES` over ``losses``, the counts, the resident memory (MiB) and the seconds in all and per part."""
    mean = {k: float(np.mean([d[k] for d in losses if k in d] or np.nan)) for k in LOSSES}
    return {"real_steps": real_steps, "success_rate": scores["success_rate"], "mean_return": scores["mean_return"],
            **{f"{k}_loss": mean[k] for k in LOSSES}, "imagined": imagined, "cut_rollouts": cuts,
            "rss_mb": round(rss_mb, 1), "wall_s": round(wall_s, 2),
            **{f"{p}_s": round(s, 2) for p, s in seconds.items()}}


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """The progress rows as CSV (atomically); a column a row predates is NaN."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=COLUMNS, restval="nan")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, text.getvalue())
