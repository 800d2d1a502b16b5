"""Benchmark: steps/s of the batched dream vector env at several sizes against the real twin, same obs mode.

    python bench/envs.py                                   # shipped reach-v3 model, rgb observations
    python bench/envs.py --obs-mode latent --model runs/models/reach-v3
    python bench/envs.py --obs-mode state --model runs/models/reach-v3-r --no-real-capture   # frame-free dream
    python bench/envs.py --obs-mode state --model runs/models/reach-v3-r --no-real-capture --dream-render
    python bench/envs.py --obs-mode latent --device cuda --num-envs 32 256 1024   # the dreams on a GPU
    python bench/envs.py --obs-mode latent --num-envs 32 --compile --guidance-steps 0   # the dream's speed levers
    python bench/envs.py --obs-mode latent --num-envs 32 --sampling-steps 1 --sampling-precision bfloat16
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import tyro

import gwm_gym
from gwm_gym.device import resolve_device


@dataclass
class Args:
    task: str = "reach-v3"
    """task with a model"""
    model: str | None = None
    """checkpoint path or shipped name; default the task's shipped model"""
    obs_mode: str = "rgb"
    """observation mode of both envs"""
    start: str = "bank"
    """dream starts: "bank" (the checkpoint's, as the figures of docs/results/benchmarks.md) or "real" (the env
    default: each autoreset also resets a hidden real twin)"""
    num_envs: tuple[int, ...] = (1, 8, 32, 64)
    """dream batch sizes"""
    steps: int = 20
    """timed steps per env and round (after 2 warm-up steps)"""
    repeats: int = 3
    """rounds, each timing the real twin then every dream size (medians reported)"""
    threads: int = 2
    """torch threads"""
    device: str = "cpu"
    """where the dreams run (the envs' ``device``: cpu, cuda, cuda:N, auto); the real twin encodes there too"""
    real_capture: bool = True
    """the real twin captures every frame; off (``obs_mode`` "state" only) it runs the bare simulator"""
    dream_render: bool = False
    """make the dreams with render_mode "rgb_array", so that they draw every frame even where the observation and
    the reward need none (a state dream of a model with a transition and a reward head over the state)"""
    sampling_steps: int | None = None
    """the dreams' EDM sampler steps (``gym.make(..., sampling_steps=)``); default the model's"""
    sampling_precision: str | None = None
    """the DiT calls' arithmetic, "float32" or "bfloat16" (``gym.make(..., sampling_precision=)``); default the
    model's"""
    guidance_steps: int | None = None
    """the dreams' state-guidance steps (``gym.make(..., guidance_steps=)``); default the model's"""
    compile: bool = False
    """the dreams' DiT compiled by ``torch.compile`` (``gym.make(..., compile=True)``; its compilation is paid in the
    untimed warm-up steps)"""


def warmed(env: gym.Env | gym.vector.VectorEnv) -> gym.Env | gym.vector.VectorEnv:
    """``env`` reset and stepped twice (a compiled DiT compiles there)."""
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(2):
        env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
    return env


def steps_per_second(env: gym.Env | gym.vector.VectorEnv, n: int, steps: int, rng: np.random.Generator) -> float:
    """Env steps per second (all ``n`` envs together) over ``steps`` random steps; one env is reset when done."""
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        if n == 1 and (terminated or truncated):
            env.reset()
    return n * steps / (time.perf_counter() - start)


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    model = gwm_gym.load(args.model or args.task, device=resolve_device(args.device))
    kw = {"task": args.task, "obs_mode": args.obs_mode, "model": model}
    dream = {"sampling_steps": args.sampling_steps, "sampling_precision": args.sampling_precision,
             "guidance_steps": args.guidance_steps, "compile": args.compile}
    real = warmed(gym.make("GWMReal-MetaWorld-v0", capture=args.real_capture, **kw))
    dreams = {n: warmed(gym.make_vec("GWMDream-MetaWorld-v0", num_envs=n, start=args.start,
                                     render_mode="rgb_array" if args.dream_render else None, **dream, **kw))
              for n in args.num_envs}
    rates: dict[str, list[float]] = {"real": [], **{str(n): [] for n in dreams}}
    rng = np.random.default_rng(0)
    for _ in range(args.repeats):  # the real twin and each dream size in turn, so a neighbour's load falls on all
        rates["real"].append(steps_per_second(real, 1, args.steps, rng))
        for n, env in dreams.items():
            rates[str(n)].append(steps_per_second(env, n, args.steps, rng))
    for env in [real, *dreams.values()]:
        env.close()
    real_rate = statistics.median(rates["real"])
    print(f"{args.task}, obs_mode={args.obs_mode}, real capture {args.real_capture}, dream render "
          f"{args.dream_render}, dreams {dream}, torch threads {torch.get_num_threads()}, device {model.device}; "
          f"medians of {args.repeats} interleaved rounds of {args.steps} steps\n")
    print(f"| env | envs | steps/s | ratio to real |\n|---|---|---|---|\n| real twin | 1 | {real_rate:.1f} | 1.00 |")
    for n in dreams:
        rate = statistics.median(rates[str(n)])
        print(f"| dream (batched) | {n} | {rate:.1f} | {rate / real_rate:.2f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
