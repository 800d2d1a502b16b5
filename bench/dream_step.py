"""Benchmark: where one dream env's step goes, as a user steps it (``gym.make`` of one env), and what cuts it.

    python bench/dream_step.py                              # shipped reach-v3 model, latent and rgb observations
    python bench/dream_step.py --model runs/models/FetchReach-v4 --task FetchReach-v4
    python bench/dream_step.py --num-envs 32 --obs-modes latent --no-compile   # one batched step of 32 dreams

Each configuration steps one env (or, with ``num_envs`` above 1, the batched vector env) ``steps`` times with
random actions (after ``warmup`` untimed steps) and splits the wall time of a step into nested parts, in ms per
step (medians over ``repeats`` runs):

- ``wrappers``: Gymnasium's wrappers around the env (order enforcing, the passive checker);
- ``env``: the env's own step outside the parts below (action check, infos, truncation; a vector env's whole step
  outside them, its wrappers included);
- ``sampler``: the EDM sampler (``sampling_steps`` DiT calls per step), ``transition``: the state transition,
  ``guidance``: the state guidance of the frame (state-head gradient steps);
- ``reward``: the reward head; ``step_rest``: the rest of the batched step (context shifts, stacking);
- ``observe``: the observation (rgb: ``decode`` and ``render`` of the new frame, then the appearance memory).

The configurations: the model's sampler (``config.edm.num_steps`` DiT calls) with the context's keys and values
derived again at every call, as before :meth:`~gwm_gym.models.dit.DiT.context_memory` computed them once per frame;
the same as shipped; one sampling step (``sampling_steps=1``), in float32 and in bfloat16
(``sampling_precision="bfloat16"``); two more draws of each frame for its sample spread (``spread_draws=2``, the
sampler then holds all three); no state guidance and five state-guidance steps (``guidance_steps`` 0 and 5); and
with ``compile=True`` (the DiT network compiled by ``torch.compile``) the model's sampler and one bfloat16 step.
Ratios are steps/s against the first configuration of the same observation mode, in the same process; the last
column is the wall time of the reset and first step, which holds the compilation.
"""

from __future__ import annotations

import statistics
import time
from collections import defaultdict
from collections.abc import Callable
from contextlib import ExitStack, nullcontext
from dataclasses import dataclass
from typing import Any
from unittest import mock

import gymnasium as gym
import numpy as np
import torch
import tyro

import gwm_gym
from gwm_gym.envs import env_ids
from gwm_gym.models.edm import sample

PARTS = ("wrappers", "env", "sampler", "transition", "guidance", "reward", "step_rest", "observe", "decode",
         "render")


@dataclass
class Args:
    task: str = "reach-v3"
    model: str | None = None
    """checkpoint; default the task's shipped model"""
    obs_modes: tuple[str, ...] = ("latent", "rgb")
    steps: int = 40
    warmup: int = 5
    repeats: int = 3
    threads: int = 1
    num_envs: int = 1
    """dreams stepped together: 1 a ``gym.make`` env, more the batched ``gym.make_vec`` env"""
    only: tuple[str, ...] = ()
    """run only the configurations whose names hold one of these (e.g. --only before shipped "1 step")"""
    compile: bool = True
    """also time ``compile=True`` (torch.compile on the CPU needs a C++ compiler)"""


class Timers:
    """Wall time spent inside patched callables, by part; a part's own time excludes the parts nested in it."""

    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)
        self._stack: list[list[float]] = []

    def wrap(self, name: str, fn: Callable) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            self._stack.append([0.0])
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                nested = self._stack.pop()[0]
                self.total[name] += elapsed - nested
                if self._stack:
                    self._stack[-1][0] += elapsed
        return timed


def run(env: gym.Env, steps: int, warmup: int, mode: Callable[[], Any]) -> dict[str, float]:
    """ms per step of each part, and steps/s, over ``steps`` steps after ``warmup``."""
    inner, rng = env.unwrapped, np.random.default_rng(0)
    batch, model = inner._batch, inner.model
    with mode():  # resets too: an env stepped under inference_mode holds inference tensors
        env.reset(seed=0)
        for _ in range(warmup):
            env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
    timers = Timers()
    vector = isinstance(env, gym.vector.VectorEnv)
    patches = [(model, "predict", "sampler"), (model, "guided", "guidance"), (model, "reward", "reward"),
               (batch, "observe", "observe"), (model, "decode", "decode"), (model, "render", "render"),
               (batch, "step", "step_rest")] + ([] if vector else [(inner, "step", "env")])
    if model.transition is not None:
        patches.append((model.transition, "forward", "transition"))
    outer = timers.wrap("wrappers", env.step)
    with ExitStack() as stack, mode():
        for obj, name, part in patches:
            stack.enter_context(mock.patch.object(obj, name, timers.wrap(part, getattr(obj, name))))
        if vector:  # the vector env resets its own finished dreams; its step is taken after the patches
            outer = timers.wrap("env", env.step)
        start = time.perf_counter()
        for _ in range(steps):
            _, _, _, truncated, _ = outer(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            if not vector and truncated:
                env.reset()
        seconds = time.perf_counter() - start
    ms = {k: 1000 * v / steps for k, v in timers.total.items()}
    return {**{p: ms.get(p, 0.0) for p in PARTS}, "steps_per_s": steps * (env.num_envs if vector else 1) / seconds}


def per_call_predict(model: Any) -> Callable[..., Any]:
    """``model.predict`` as it ran before the context's keys and values were computed once per frame: every
    sampler call derives them from the context again."""
    def predict(context: Any, history: Any, anchors: Any, generator: Any, states: Any = None, edm: Any = None,
                task: Any = None, points: Any = None) -> Any:
        cond = model.dit_condition(anchors, task, states, points)
        sampled = sample(model.denoiser, tuple(context[:, 0].shape), edm or model.config.edm, generator,
                         dtype=context.dtype, context=model.dynamics_context(context), actions=history, **cond)
        return model.to_frame(sampled, context[:, -1])
    return predict


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    for obs_mode in args.obs_modes:
        configs: list[tuple[str, dict, Callable[[], Any]]] = [
            ("the model's sampler, context keys per call (before)", {"per_call": True}, nullcontext),
            ("the model's sampler (as shipped)", {}, nullcontext),
            ("1 step (sampling_steps=1)", {"sampling_steps": 1}, nullcontext),
            ("1 step, bfloat16 (sampling_precision)", {"sampling_steps": 1, "sampling_precision": "bfloat16"},
             nullcontext),
            ("the model's sampler, spread_draws=2", {"spread_draws": 2}, nullcontext),
            ("no guidance (guidance_steps=0)", {"guidance_steps": 0}, nullcontext),
            ("guidance_steps=5", {"guidance_steps": 5}, nullcontext),
        ]
        if args.compile:
            configs += [("the model's sampler, compile=True", {"compile": True}, nullcontext),
                        ("1 step, bfloat16, compile=True",
                         {"sampling_steps": 1, "sampling_precision": "bfloat16", "compile": True}, nullcontext)]
        configs = [c for c in configs if not args.only or any(part in c[0] for part in args.only)]
        envs, first_s = [], []
        for _, kwargs, _ in configs:
            model = gwm_gym.load(args.model or args.task)  # a fresh model: compile=True compiles it in place
            if kwargs.pop("per_call", False):
                model.predict = per_call_predict(model)
            common = {"task": args.task, "model": model, "obs_mode": obs_mode, "start": "bank", **kwargs}
            env = (gym.make(env_ids(args.task)[0], **common) if args.num_envs == 1 else
                   gym.make_vec(env_ids(args.task)[0], num_envs=args.num_envs, **common))
            start = time.perf_counter()
            env.reset(seed=0)
            env.step(env.action_space.sample())
            first_s.append(time.perf_counter() - start)
            envs.append(env)
        results: list[list[dict[str, float]]] = [[] for _ in configs]
        for _ in range(args.repeats):  # round robin, so that a neighbour's load falls on every configuration
            for k, (env, (_, _, mode)) in enumerate(zip(envs, configs)):
                results[k].append(run(env, args.steps, args.warmup, mode))
        rows = [(name, {**{key: statistics.median(r[key] for r in runs) for key in runs[0]}, "first_s": first})
                for (name, _, _), runs, first in zip(configs, results, first_s)]
        for env in envs:
            env.close()
        base = rows[0][1]["steps_per_s"]
        print(f"\n{args.task}, obs_mode {obs_mode!r}, {args.num_envs} env(s), {args.threads} thread(s): ms per "
              "(batched) step")
        print("| configuration | " + " | ".join(PARTS) + " | steps/s | ratio | reset + first step (s) |")
        print("|---" * (len(PARTS) + 4) + "|")
        for name, r in rows:
            print(f"| {name} | " + " | ".join(f"{r[p]:.2f}" for p in PARTS)
                  + f" | {r['steps_per_s']:.1f} | {r['steps_per_s'] / base:.2f}x | {r['first_s']:.1f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
