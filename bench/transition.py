"""Benchmark: hand (or object) error (cm) of models' state transitions, open loop from the first frame of a
dataset's episodes under their recorded actions, by episode kind, beside the start state held constant; and one
step ahead from every real state (teacher-forced), where staying put errs by the hand's own motion.

    python bench/transition.py --models runs/models/reach-v3-t runs/models/reach-v3-s --data runs/eval_data
    python bench/transition.py --models runs/models/button-press-topdown-v3-r3 --uniform-episodes 20
    python bench/transition.py --models runs/models/FetchPush-v4-q runs/models/FetchPush-v4-g \
        --data runs/eval_data_fetch_push --part object
    python bench/transition.py --models runs/models/metaworld-six --task hammer-v3 --data runs/eval_data6

``--uniform-episodes`` adds fresh capture-free episodes whose every action is drawn uniformly and independently
per step (as SAC explores at first), from a seed no training run uses. Only the transition runs (no frames), so
a few seconds score every episode; ``gwm-gym evaluate`` gives the same "gwm" state rows inside its full rollouts
from several start frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from gwm_gym.capture import family_of
from gwm_gym.data import open_dataset
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.training.batches import action_histories


@dataclass
class Args:
    models: tuple[Path, ...]
    """checkpoint directories of models with a state transition, each covering ``task``"""
    task: str | None = None
    """the task scored; default the models' one task (needed when a model covers several)"""
    data: Path = Path("runs/eval_data")
    """dataset whose episodes of the models' task are scored"""
    horizons: tuple[int, ...] = (1, 10, 25, 50)
    """steps after the first frame"""
    uniform_episodes: int = 0
    """fresh capture-free episodes of independent uniform random actions to score as well"""
    uniform_seed: int = 2000
    """seed of those episodes (their own: training runs use other seeds)"""
    part: str = "hand"
    """what is scored: the layout's "hand" or "object" position"""


def hand_targets(model: GaussianWorldModel, target: torch.Tensor | None) -> torch.Tensor | None:
    """The episode's hand targets ``[F, 3]`` where ``model`` tracks them (None otherwise)."""
    if not model.hand_target:
        return None
    if target is None:
        raise SystemExit("a model tracks the hand's target and an episode holds none: collect the data again")
    return target


def open_loop_errors(model: GaussianWorldModel, task: str, obs: torch.Tensor, action: torch.Tensor,
                     part: slice, target: torch.Tensor | None = None) -> np.ndarray:
    """``[F - 1]`` error (cm) of ``part`` in the transition's open loop from ``obs[0]`` under ``action [F - 1, D]``
    (from the hand's ``target [F, 3]`` at ``obs[0]`` where the model tracks it)."""
    target = hand_targets(model, target)
    with torch.no_grad():
        predicted = model.transition.rollout(obs[:1], action_histories(action, model.config.dit.action_history)[None],
                                             torch.full((1,), model.task_index(task)),
                                             None if target is None else target[:1])
    return (100 * (predicted[0, :, part] - obs[1:, part]).norm(dim=-1)).numpy()


def one_step_errors(model: GaussianWorldModel, task: str, obs: torch.Tensor, action: torch.Tensor,
                    part: slice, target: torch.Tensor | None = None) -> np.ndarray:
    """``[F - 1]`` error (cm) of ``part`` in the transition's prediction from every real state ``obs[t]``."""
    target = hand_targets(model, target)
    with torch.no_grad():
        predicted = model.transition(obs[:-1], action_histories(action, model.config.dit.action_history),
                                     torch.full((len(obs) - 1,), model.task_index(task)),
                                     None if target is None else target[:-1])
    return (100 * (predicted[:, part] - obs[1:, part]).norm(dim=-1)).numpy()


def uniform_runs(task: str, protocol: dict, count: int, seed: int) -> list[tuple]:
    """``count`` capture-free episodes of independent uniform random actions: ``(kind, obs, action, target)``."""
    from gwm_gym.data import CollectConfig, ExplorationConfig, ProtocolConfig, state_episodes

    config = CollectConfig(tasks=(task,), episodes=count, seed=seed, capture=ProtocolConfig(**protocol),
                           exploration=ExplorationConfig(random_episode_share=1.0, random_process="uniform"))
    return [("uniform (fresh)", r.obs, r.action, r.target) for r in state_episodes(task, config, progress=False)]


def main(args: Args) -> None:
    torch.set_num_threads(1)
    models = {path: GaussianWorldModel.load(path) for path in args.models}
    covered = set.intersection(*(set(m.config.tasks) for m in models.values()))
    task = args.task or (next(iter(covered)) if len(covered) == 1 else None)
    if task not in covered or any(m.transition is None for m in models.values()):
        raise SystemExit(f"need models with a state transition that all cover the task ({args.task or 'one task'}); "
                         f"they share {sorted(covered)}")
    part = getattr(next(iter(models.values())).layout, args.part)
    if args.part not in ("hand", "object") or part is None:
        raise SystemExit(f"part must be 'hand' or 'object' (one the task's layout has), got {args.part!r}")
    dataset = open_dataset(args.data)
    recorded = (dataset[i] for i, r in enumerate(dataset.records) if r.task == task)
    family = family_of(task)
    episodes = [(e.kind, e.obs, e.action, family.target_of(e.state)) for e in recorded]
    if args.uniform_episodes:
        protocol = next(iter(models.values())).config.protocol
        episodes += uniform_runs(task, protocol, args.uniform_episodes, args.uniform_seed)
    header = " | ".join(f"h={h}" for h in args.horizons)
    print(f"{task}: {args.part} error (cm), {len(episodes)} episodes ({args.data}"
          f"{f', {args.uniform_episodes} fresh uniform' if args.uniform_episodes else ''})\n")
    print(f"| model | episodes | {header} | one step |\n" + "|---" * (len(args.horizons) + 3) + "|")
    for kind in sorted({e[0] for e in episodes}):
        chosen = [(torch.from_numpy(o).float(), torch.from_numpy(a).float(),
                   None if t is None else torch.from_numpy(t).float()) for k, o, a, t in episodes if k == kind]
        rows: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
        for obs, action, target in chosen:
            held = rows.setdefault("start state held", ([], []))
            held[0].append((100 * (obs[1:, part] - obs[0, part]).norm(dim=-1)).numpy())
            held[1].append((100 * (obs[1:, part] - obs[:-1, part]).norm(dim=-1)).numpy())  # staying put
            for path, model in models.items():
                row = rows.setdefault(str(path), ([], []))
                row[0].append(open_loop_errors(model, task, obs, action, part, target))
                row[1].append(one_step_errors(model, task, obs, action, part, target))
        for name, (errors, steps) in rows.items():
            means = [np.mean([err[h - 1] for err in errors if len(err) >= h]) for h in args.horizons]
            print(f"| {name} | {len(chosen)} {kind} | " + " | ".join(f"{v:.2f}" for v in means)
                  + f" | {np.concatenate(steps).mean():.2f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
