"""Benchmark: the wall time of an MBPO real step on frames against the state loop's, split into its parts.

    python bench/mbpo_cost.py --model runs/models/bptd-hand3k-target10k       # button-press-topdown-v3
    python bench/mbpo_cost.py --loops state latent latent-fast               # a subset, in this order

Each loop runs ``gwm-gym mbpo``'s settings (iVideoGPT's: 32 rollouts of 10 steps per real episode, 2 SAC updates
per real step, a model update every 5) for ``seed_steps`` random real steps and then ``steady_steps`` more, one after
another in this process, each in a temporary folder. Reported per loop: the wall time per real step of each part the
loop's ``progress.csv`` splits (real env with its capture and encoding, agent updates, imagination, model updates,
evaluation) over the steady steps alone (the row at their end minus the row at the end of the seed steps; the loop
runs ``eval_every`` steps more, so that the row at their end holds the imagination from the episode that ended there,
which the loop runs at the start of the next one), its total,
and the ratio of that total to the state loop's. Evaluation runs ``eval_episodes`` per ``eval_every`` real steps, the
default's share (20 episodes per 1000 steps: 2 per 100).

The loops (``LOOPS``): ``state`` (the default ``--obs-mode state``), ``latent`` (frames, the model's sampler),
``latent-fast`` (one bfloat16 DiT call per imagined frame), ``latent-proprio-fast`` (the same with the robot's hand and
gripper beside the latents and their anchors), ``latent-fast-frozen`` (one bfloat16 call, the DiT not updated).
"""

from __future__ import annotations

import os
import platform
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from gwm_gym.agents.mbpo import MBPOConfig, run_mbpo
from gwm_gym.agents.mbpo_evaluation import PARTS
from gwm_gym.finetune import UpdateConfig

FAST = {"sampling_steps": 1, "sampling_precision": "bfloat16"}
LOOPS = {
    "state": {"obs_mode": "state"},
    "latent": {"obs_mode": "latent"},
    "latent-fast": {"obs_mode": "latent", **FAST},
    "latent-proprio-fast": {"obs_mode": ("latent", "anchors", "proprio"), **FAST},
    "latent-fast-frozen": {"obs_mode": "latent", **FAST, "model_update": UpdateConfig(dynamics_batch=0)},
}


@dataclass
class Args:
    task: str = "button-press-topdown-v3"
    model: str | None = None
    """world model (checkpoint path or shipped name); default the task's shipped model"""
    loops: tuple[str, ...] = tuple(LOOPS)
    """which loops of ``LOOPS`` to run, in this order"""
    seed_steps: int = 200
    """random real steps before the agent learns (not timed)"""
    steady_steps: int = 200
    """real steps after them, timed (a multiple of ``eval_every``)"""
    eval_every: int = 100
    eval_episodes: int = 2
    threads: int = 1


def loop_config(args: Args, name: str, out: Path) -> MBPOConfig:
    total = args.seed_steps + args.steady_steps + args.eval_every
    return MBPOConfig(task=args.task, model=args.model, total_steps=total, seed_steps=args.seed_steps,
                      eval_every=args.eval_every, eval_episodes=args.eval_episodes, threads=args.threads,
                      progress=False, out=out, **LOOPS[name])


def steady_seconds(rows: list[dict], seed_steps: int, steady_steps: int) -> dict[str, float]:
    """Seconds per real step of each part of :data:`PARTS` between the rows at ``seed_steps`` and ``steady_steps``
    later."""
    first = next(r for r in rows if r["real_steps"] == seed_steps)
    last = next(r for r in rows if r["real_steps"] == seed_steps + steady_steps)
    steps = last["real_steps"] - first["real_steps"]
    return {part: (last[f"{part}_s"] - first[f"{part}_s"]) / steps for part in PARTS}


def main(args: Args) -> None:
    unknown = [n for n in args.loops if n not in LOOPS]
    if unknown or args.seed_steps % args.eval_every or args.steady_steps % args.eval_every:
        raise SystemExit(f"loops must be among {list(LOOPS)} (got {unknown}); seed_steps and steady_steps must be "
                         f"multiples of eval_every")
    torch.set_num_threads(args.threads)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.loops:
            report = run_mbpo(loop_config(args, name, Path(tmp) / name))
            results[name] = steady_seconds(report["rows"], args.seed_steps, args.steady_steps)
            print(f"{name}: " + ", ".join(f"{p} {1000 * s:.0f} ms" for p, s in results[name].items()), flush=True)
    baseline = sum(results["state"].values()) if "state" in results else None
    print(f"\n{args.task}, model {args.model or 'shipped'}, {args.steady_steps} real steps after {args.seed_steps} "
          f"seed steps, torch threads {args.threads}, {platform.machine()} {os.cpu_count()} cores; ms per real step")
    print("\n| loop | " + " | ".join(PARTS) + " | total | against state |\n|---|" + "---|" * (len(PARTS) + 2))
    for name, seconds in results.items():
        total = sum(seconds.values())
        ratio = f"{total / baseline:.2f}x" if baseline else "-"
        print(f"| {name} | " + " | ".join(f"{1000 * s:.0f}" for s in seconds.values())
              + f" | {1000 * total:.0f} | {ratio} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
