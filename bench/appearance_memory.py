"""Figure: the dream's frames under the appearance memory with and without its reach into the parts the model does
not draw (``memory_composite(reach=...)``), beside the real frames, through ``gym.make`` as a user sees them.

    python bench/appearance_memory.py --out docs/appearance_memory.png
    python bench/appearance_memory.py --carry 0.13 --horizons 1 10 40 \
        --out docs/results/2026-12-24-carried-hand/frames.png

Rows are horizons; columns the real frame, then the dream at each ``reach``, then with the memory's own reach the
dream carrying the start frame's Gaussians within each ``carry`` radius of the hand (``gym.make(...,
carry_hand=)``). The scripted expert drives the real twin and the dream branched from it with the same actions
(the thin fingers of the start frame are what a memory without reach leaves behind).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from unittest.mock import patch

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import torch
import tyro

import gwm_gym.envs.dream_batch as dream_batch
from gwm_gym.capture import family_of
from gwm_gym.envs import env_ids
from gwm_gym.models.memory import memory_composite


@dataclass
class Args:
    task: str = "reach-v3"
    """task with a shipped model"""
    seed: int = 0
    """the real twin's reset seed (the layout)"""
    horizons: tuple[int, ...] = (10, 40)
    """steps after the branch shown, one row each"""
    reaches: tuple[int, ...] = (0, 4)
    """the memory's reach of each dream column"""
    carry: tuple[float, ...] = ()
    """radii (m) of the carried hand Gaussians of the further dream columns"""
    scale: int = 4
    """pixel repetition of the saved picture"""
    out: Path = Path("runs/appearance_memory.png")
    """the picture"""


def rollout(task: str, seed: int, horizons: tuple[int, ...],
            carry_hand: float | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Real and dream policy-camera frames at ``horizons`` of one expert episode, the dream branched at reset."""
    real_id, dream_id = env_ids(task)[1], env_ids(task)[0]
    expert = family_of(task).expert(task)
    real = gym.make(real_id, task=task, obs_mode=("rgb", "state"))
    dream = gym.make(dream_id, task=task, obs_mode="rgb", carry_hand=carry_hand)
    obs, _ = real.reset(seed=seed)
    dream.reset(seed=0, options={"from_real": real})
    reals, dreams = [], []
    for t in range(1, max(horizons) + 1):
        action = expert(obs["state"])
        obs, *_ = real.step(action)
        frame, *_ = dream.step(action)
        if t in horizons:
            reals.append(obs["rgb"])
            dreams.append(frame)
    real.close()
    dream.close()
    return reals, dreams


def main(args: Args) -> None:
    torch.set_num_threads(1)
    columns = []
    for reach in args.reaches:  # the envs' composite, with this reach
        with patch.object(dream_batch, "memory_composite", functools.partial(memory_composite, reach=reach)):
            reals, dreams = rollout(args.task, args.seed, args.horizons)
        columns.append(dreams)
    for radius in args.carry:
        columns.append(rollout(args.task, args.seed, args.horizons, radius)[1])
    rows = [np.concatenate([reals[k]] + [c[k] for c in columns], axis=1) for k in range(len(args.horizons))]
    picture = np.kron(np.concatenate(rows, axis=0), np.ones((args.scale, args.scale, 1), np.uint8))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(args.out, picture)
    print(f"{args.out}: rows h={list(args.horizons)}; columns real, then reach {list(args.reaches)}, then carried "
          f"{list(args.carry)}")


if __name__ == "__main__":
    main(tyro.cli(Args))
