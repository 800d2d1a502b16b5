"""Benchmark: how far the point the hand is driven to (the family's ``HandTarget``, MetaWorld's mocap target) leads
the hand in a dataset's episodes, by episode kind: the distance (cm) at every frame, as median, 90th percentile and
largest. The flat state does not hold this lead; a state transition without ``--transition-hand-target`` has to
guess it from the last actions and the arm's motion.

    python bench/hand_lead.py --data runs/eval_data runs/eval_data_ou_fast runs/eval_data_uniform
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from gwm_gym.capture import family_of
from gwm_gym.data import open_dataset


@dataclass
class Args:
    data: tuple[Path, ...]
    """datasets of one or more tasks of a family with a hand target"""


def main(args: Args) -> None:
    print("| dataset | task | episodes | median cm | 90th pct cm | largest cm |\n|---|---|---|---|---|---|")
    for root in args.data:
        dataset = open_dataset(root)
        leads: dict[tuple[str, str], list[np.ndarray]] = {}
        for i, record in enumerate(dataset.records):
            episode = dataset[i]
            target = family_of(record.task).target_of(episode.state)
            if target is None:
                raise SystemExit(f"{record.task} has no hand target (or {root} recorded no simulator state)")
            hand = episode.obs[:, family_of(record.task).state_layout(record.task).hand]
            leads.setdefault((record.task, episode.kind), []).append(100 * np.linalg.norm(target - hand, axis=1))
        for (task, kind), values in sorted(leads.items()):
            flat = np.concatenate(values)
            print(f"| {root} | {task} | {len(values)} {kind} | {np.median(flat):.1f} | {np.percentile(flat, 90):.1f} "
                  f"| {flat.max():.1f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
