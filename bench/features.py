"""Benchmark: the cost per frame of the GWM features (the DiT after its first denoising step) beside the VAE latents.

    python bench/features.py                     # shipped reach-v3 model, one thread

One real twin episode (random actions) gives the frames; each row is the median over ``repeats`` calls (after
``warmup``) in ms per frame:

- ``VAE latents``: the encoder alone on one frame's reconstructed foreground (what a ``latent`` observation costs
  after the capture);
- ``features``: :class:`~gwm_gym.models.features.GWMFeatures` (frozen) on one moment, and on ``batch`` moments at
  once (a replay batch), divided by ``batch``; ``fine-tuned``: its forward and backward on ``batch``;
- ``real step``: one step of the twin with ``rgb`` observations, then wrapped in
  :class:`~gwm_gym.wrappers.moment.MomentObservation` (capture of every camera, reconstruction, T encodes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import tyro
from timing import median_seconds

import gwm_gym
from gwm_gym.envs import REAL_ID
from gwm_gym.envs.moments import Moments
from gwm_gym.models.features import GWMFeatures
from gwm_gym.wrappers.moment import MomentObservation


@dataclass
class Args:
    task: str = "reach-v3"
    model: str | None = None
    """checkpoint; default the task's shipped model"""
    batch: int = 32
    """moments per batched call"""
    steps: int = 20
    """real steps timed per observation kind"""
    warmup: int = 3
    repeats: int = 20
    threads: int = 1


def step_ms(env: gym.Env, actions: np.ndarray) -> float:
    """Median ms of ``env.step`` over ``actions``, from a fresh seeded episode."""
    env.reset(seed=0)
    times = []
    for action in actions:
        start = time.perf_counter()
        env.step(action)
        times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    model = gwm_gym.load(args.model or args.task)
    rng = np.random.default_rng(0)
    D = model.config.dit.action_dim

    # --- frames: the moments of one episode under random actions, as the real twin gives them
    env = gym.make(REAL_ID, task=args.task, model=model, obs_mode="rgb")
    env.reset(seed=0)
    twin, moments = env.unwrapped, []
    for _ in range(args.batch):
        moments.append(Moments.of_twins([twin]))
        env.step(rng.uniform(-1, 1, D).astype(np.float32))
    batch = [torch.cat([getattr(m, f) for m in moments]) for f in ("context", "anchors", "past_actions", "obs")]
    one = [x[:1] for x in batch]
    foreground, anchors = twin.pipeline.foreground(twin.last_frame), twin.anchors
    actions = rng.uniform(-1, 1, (args.steps, D)).astype(np.float32)

    # --- timed calls
    frozen, tuned = GWMFeatures(model), GWMFeatures(gwm_gym.load(args.model or args.task), frozen=False).train()

    def backward() -> None:
        tuned(*batch).square().mean().backward()

    rows = {"VAE latents (one frame)": median_seconds(lambda: twin.pipeline.latents([foreground], anchors),
                                                      args.warmup, args.repeats) * 1000,
            "features, frozen, batch 1": median_seconds(lambda: frozen(*one), args.warmup, args.repeats) * 1000,
            f"features, frozen, batch {args.batch}": median_seconds(lambda: frozen(*batch), args.warmup,
                                                                     args.repeats) * 1000 / args.batch,
            f"features, fine-tuned forward + backward, batch {args.batch}": median_seconds(
                backward, args.warmup, args.repeats) * 1000 / args.batch,
            "real step, rgb observation": step_ms(env, actions),
            "real step, MomentObservation": step_ms(MomentObservation(env), actions)}
    env.close()

    dit = model.config.dit
    print(f"\n{args.task} ({args.model or 'shipped'}): M={dit.num_tokens} tokens, W={dit.width}, depth {dit.depth}, "
          f"T={dit.context_frames}; features F={frozen.features_dim}; {args.threads} thread(s)")
    print("| what | ms per frame |\n|---|---|")
    for name, ms in rows.items():
        print(f"| {name} | {ms:.2f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
