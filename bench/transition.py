"""Benchmark: hand error (cm) of models' state transitions, open loop from the first frame of a dataset's episodes
under their recorded actions, by episode kind, beside the start state held constant.

    python bench/transition.py --models runs/models/reach-v3-t runs/models/reach-v3-s --data runs/eval_data

Only the transition runs (no frames), so a few seconds score every episode; ``gwm-gym evaluate`` gives the same
"gwm" state rows inside its full rollouts from several start frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from gwm_gym.data import open_dataset
from gwm_gym.models.state import HAND
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.train import action_histories


@dataclass
class Args:
    models: tuple[Path, ...]
    """checkpoint directories of models with a state transition (of one task)"""
    data: Path = Path("runs/eval_data")
    """dataset whose episodes of the models' task are scored"""
    horizons: tuple[int, ...] = (1, 10, 25, 50)
    """steps after the first frame"""


def hand_errors(model: GaussianWorldModel, obs: torch.Tensor, action: torch.Tensor) -> np.ndarray:
    """``[F - 1]`` hand error (cm) of the transition's open loop from ``obs[0]`` under ``action [F - 1, D]``."""
    with torch.no_grad():
        predicted = model.transition.rollout(obs[:1], action_histories(action, model.config.dit.action_history)[None])
    return (100 * (predicted[0, :, HAND] - obs[1:, HAND]).norm(dim=-1)).numpy()


def main(args: Args) -> None:
    torch.set_num_threads(1)
    models = {path: GaussianWorldModel.load(path) for path in args.models}
    tasks = {m.config.task for m in models.values()}
    if len(tasks) != 1 or any(m.transition is None for m in models.values()):
        raise SystemExit(f"need models of one task, each with a state transition; got tasks {sorted(tasks)}")
    dataset = open_dataset(args.data)
    episodes = [dataset[i] for i, r in enumerate(dataset.records) if r.task in tasks]
    header = " | ".join(f"h={h}" for h in args.horizons)
    print(f"{tasks.pop()}: hand error (cm), {len(episodes)} episodes of {args.data}\n")
    print(f"| model | episodes | {header} |\n" + "|---" * (len(args.horizons) + 2) + "|")
    for kind in sorted({e.kind for e in episodes}):
        chosen = [e for e in episodes if e.kind == kind]
        rows: dict[str, list[np.ndarray]] = {}
        for e in chosen:
            obs, action = torch.from_numpy(e.obs).float(), torch.from_numpy(e.action).float()
            rows.setdefault("start state held", []).append((100 * (obs[1:, HAND] - obs[0, HAND]).norm(dim=-1)).numpy())
            for path, model in models.items():
                rows.setdefault(str(path), []).append(hand_errors(model, obs, action))
        for name, errors in rows.items():
            means = [np.mean([err[h - 1] for err in errors if len(err) >= h]) for h in args.horizons]
            print(f"| {name} | {len(chosen)} {kind} | " + " | ".join(f"{v:.2f}" for v in means) + " |")


if __name__ == "__main__":
    main(tyro.cli(Args))
