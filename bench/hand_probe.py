"""Benchmark: how well a frame's latent observation says where the robot's hand is.

    python bench/hand_probe.py --models button-press-topdown-v3 runs/models/bptd-hand3k-target10k

For each model, the real twin (``obs_mode="latent"``) plays ``episodes`` episodes of slow Ornstein-Uhlenbeck random
actions on layouts from ``seed`` on; a ridge regression from the flattened latents (standardised on the first
``train`` frames) to the hand xyz is fitted on those frames and scored on the rest: R^2 per axis and the mean
error in cm beside the hand's mean distance from its mean (the error of always guessing the mean). A latent agent
can only act on the hand where its observation holds it.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import tyro

import gwm_gym  # noqa: F401  (registers the envs)


@dataclass
class Args:
    task: str = "button-press-topdown-v3"
    models: tuple[str, ...] = ("button-press-topdown-v3",)
    """shipped names or checkpoint paths of models of ``task``"""
    episodes: int = 10
    steps: int = 50
    """steps per episode"""
    train: int = 350
    """frames the regression is fitted on (the first ones); the rest score it"""
    ridge: tuple[float, ...] = (100.0, 1000.0, 3000.0)
    seed: int = 100
    threads: int = 1


def frames(task: str, model: str, args: Args) -> tuple[np.ndarray, np.ndarray]:
    """``(latents [F, M C], hands [F, 3])`` of the real twin's frames under slow random actions."""
    env = gym.make("GWMReal-MetaWorld-v0", task=task, obs_mode="latent", model=model)
    rng, latents, hands = np.random.default_rng(args.seed), [], []
    for episode in range(args.episodes):
        env.reset(seed=args.seed + episode)
        action = np.zeros(env.action_space.shape)
        for _ in range(args.steps):
            action = np.clip(0.85 * action + 0.5 * rng.normal(size=action.shape), -1, 1)
            obs, _, _, _, info = env.step(action.astype(np.float32))
            latents.append(obs.ravel())
            hands.append(info["state"][:3])
    env.close()
    return np.array(latents, dtype=np.float64), np.array(hands)


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    print(f"{args.task}: ridge from latents to the hand, fitted on {args.train} frames, scored on "
          f"{args.episodes * args.steps - args.train}\n")
    print("| model | ridge | R^2 x, y, z | mean error cm | mean spread cm |\n|---|---|---|---|---|")
    for model in args.models:
        x, y = frames(args.task, model, args)
        fit, test = slice(0, args.train), slice(args.train, None)
        x = (x - x[fit].mean(0)) / (x[fit].std(0) + 1e-6)
        mean = y[fit].mean(0)
        spread = np.linalg.norm(y[test] - y[test].mean(0), axis=1).mean() * 100
        for ridge in args.ridge:
            w = np.linalg.solve(x[fit].T @ x[fit] + ridge * np.eye(x.shape[1]), x[fit].T @ (y[fit] - mean))
            pred = x[test] @ w + mean
            r2 = 1 - ((pred - y[test]) ** 2).sum(0) / ((y[test] - y[test].mean(0)) ** 2).sum(0)
            error = np.linalg.norm(pred - y[test], axis=1).mean() * 100
            print(f"| {model} | {ridge:g} | {', '.join(f'{v:.2f}' for v in r2)} | {error:.2f} | {spread:.2f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
