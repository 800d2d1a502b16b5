"""Benchmark: how well the world models of an ``gwm-gym mbpo`` run predict the agent's own latest real episodes: the
model of the run's last checkpoint (fine-tuned in the loop) beside the models given (e.g. the one it started from).

    python bench/mbpo_model.py --run runs/mbpo/button-press-topdown-v3-mbpo-pretrained-s0 \
        --models runs/models/button-press-topdown-v3-v

Per model: the transition's open-loop hand and object errors (cm) at 1 and 10 steps from each episode's start and at
10 steps from every 5th moment (``moment_*``, beside holding the moment's state, ``moment_const_*``), the
reward head's mean absolute error per step, and its success predictions against the real successes (false
positives are what an agent can exploit: imagined success bonuses where the real task gives none). For an ensemble
transition also its members' mean disagreement per step (cm; ``StateTransition.disagreement``) and how it
correlates with the step's one-step hand error (Pearson), i.e. whether cutting rollouts on it cuts where the model errs.
For a frame-mode run (its episodes captured) also the DiT's one-step latent MSE on them beside copying the last frame,
and the spread of ``--spread-draws`` more draws of each frame (``GaussianWorldModel.sample_spread``, what
``gwm-gym mbpo --spread-draws`` cuts rollouts on): its mean, its correlation with the drawn frame's squared error
(Pearson), and the error of the 5 % of frames that spread most against the others'.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

import gwm_gym
from gwm_gym.agents.mbpo import EPISODES_DIR, LATEST_FILE, MODEL_DIR
from gwm_gym.data import BehaviourRun, load_runs
from gwm_gym.finetune import captured_windows, validation
from gwm_gym.models.guidance import GuidanceConfig
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.training.batches import StateRun, action_histories, reward_windows, state_source
from gwm_gym.training.validation import dynamics_errors


@dataclass
class Args:
    run: Path
    """an mbpo run directory"""
    models: tuple[Path, ...] = ()
    """further models to score beside the run's last checkpoint"""
    episodes: int = 30
    """the run's latest real episodes to score on"""
    spread_draws: int = 2
    """frame-mode runs: draws beside each frame's whose spread is scored"""


def score(model_path: Path, runs: list[StateRun], frames: list[BehaviourRun], draws: int) -> dict[str, float]:
    model = gwm_gym.load(model_path)
    v = validation(model, runs)
    counts = {"true_success": 0, "false_success": 0, "missed_success": 0}
    with torch.no_grad():
        for r in runs:
            out, _, success = reward_windows(model, [state_source(r)], [0], r.action.shape[0])
            predicted = out.success_logit[0] > 0
            counts["true_success"] += int((predicted & success[0]).sum())
            counts["false_success"] += int((predicted & ~success[0]).sum())
            counts["missed_success"] += int((~predicted & success[0]).sum())
    keys = ("val_hand_cm_h1", "val_hand_cm_h10", "val_object_cm_h10", "moment_val_hand_cm_h10",
            "moment_const_hand_cm_h10", "moment_val_object_cm_h10", "moment_const_object_cm_h10", "val_reward_mae")
    dit = dit_scores(model, frames, draws) if frames else {}
    return {**{k: round(v[k], 3) for k in keys if k in v}, **dit, **counts, **ensemble_scores(model, runs)}


@torch.no_grad()
def dit_scores(model: GaussianWorldModel, frames: list[BehaviourRun], draws: int) -> dict[str, float]:
    """The DiT's one-step MSE over every window of the captured episodes beside copy-last's (as
    ``finetune.validation`` gives them), and with ``draws`` its sample spread and how it tells the one-step error."""
    windows = captured_windows(model, frames)
    pred, error, copy_last = dynamics_errors(model, windows)
    out = {"val_dit_mse": float(f"{error.mean().item():.4g}"), "copy_last_mse": float(f"{copy_last.mean().item():.4g}")}
    if not draws:
        return out
    ctx, act, _, pos, states, task = windows[:6]
    spread = model.sample_spread(pred, ctx, act, pos, torch.Generator().manual_seed(1), draws, states[:, 0],
                                 states[:, 1], task=task, guidance=GuidanceConfig()).double()  # unguided, as pred
    error = error.mean(dim=(-2, -1)).double()
    top = spread >= torch.quantile(spread, 0.95)
    return {**out, "spread_mean": float(f"{spread.mean().item():.4g}"),
            "spread_error_corr": round(torch.corrcoef(torch.stack([spread, error]))[0, 1].item(), 2),
            "dit_mse_top5_spread": float(f"{error[top].mean().item():.4g}"),
            "dit_mse_rest": float(f"{error[~top].mean().item():.4g}")}


@torch.no_grad()
def ensemble_scores(model: GaussianWorldModel, runs: list[StateRun]) -> dict[str, float]:
    """An ensemble transition's mean one-step disagreement (cm) over the runs' steps and its correlation with the
    one-step hand error; {} for a single member."""
    transition = model.transition
    if transition.config.ensemble == 1:
        return {}
    obs = torch.cat([r.obs[:-1] for r in runs])
    history = torch.cat([action_histories(r.action, model.config.dit.action_history) for r in runs])
    hand = model.layout.hand
    error = (transition(obs, history)[:, hand] - torch.cat([r.obs[1:] for r in runs])[:, hand]).norm(dim=1)
    spread = transition.disagreement(obs, history)
    corr = torch.corrcoef(torch.stack([spread.double(), error.double()]))[0, 1]
    return {"disagreement_cm": round(100 * spread.mean().item(), 3), "disagreement_error_corr": round(corr.item(), 2)}


def main(args: Args) -> None:
    torch.set_num_threads(1)
    task = json.loads((args.run / "run.json").read_text())["task"]
    latest_runs = [r for _, r in load_runs(args.run / EPISODES_DIR, task)][-args.episodes :]
    runs, frames = [StateRun.of(r) for r in latest_runs], [r for r in latest_runs if r.captured]
    latest = json.loads((args.run / LATEST_FILE).read_text())
    print(f"{len(runs)} latest real episodes of {args.run} ({sum(bool(r.success.any()) for r in runs)} successful, "
          f"{sum(r.action.shape[0] for r in runs)} steps)")
    named = {f"checkpoint at {latest['real_steps']} steps": args.run / latest["checkpoint"] / MODEL_DIR,
             **{str(p): p for p in args.models}}
    for name, path in named.items():
        print(f"{name}: {score(path, runs, frames, args.spread_draws)}")


if __name__ == "__main__":
    main(tyro.cli(Args))
