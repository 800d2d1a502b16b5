"""Benchmark: does an agent trained only in the dream beat a random policy in the real twin? One row per seed.

    python bench/agent_transfer.py                                   # shipped reach-v3 model, SAC on latents
    python bench/agent_transfer.py --seeds 0 1 2 --total-timesteps 20000
    python bench/agent_transfer.py --model runs/models/reach-v3 --algo ppo

Each seed is one ``gwm-gym agent`` run (:func:`gwm_gym.agents.train_in_dream`) in ``<out>/seed<k>``: a rerun
continues or re-evaluates the runs found there. Transfer is the agent's real mean return over the random
policy's on the same layouts; a dream that teaches the task gives a ratio well above 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from gwm_gym.agents import AgentConfig, train_in_dream


@dataclass
class Args:
    task: str = "reach-v3"
    """task with a model"""
    model: str | None = None
    """checkpoint path or shipped name; default the task's shipped model"""
    algo: str = "sac"
    """SB3 algorithm: "sac" or "ppo\""""
    obs_mode: str = "latent"
    """observation of the agent: "rgb", "splat" or "latent\""""
    seeds: tuple[int, ...] = (0,)
    """one run per seed (agent, dreams and evaluation layouts)"""
    total_timesteps: int = 4000
    """dream transitions per run"""
    num_envs: int = 16
    """dream envs stepped as one batch"""
    learning_starts: int = 1000
    """SAC: transitions collected before the first update"""
    eval_episodes: int = 4
    """real-twin episodes per run, for the agent and the random policy alike"""
    out: Path = Path("runs/bench/agent_transfer")
    """one directory per seed under this one"""
    threads: int = 2
    """torch threads"""


def main(args: Args) -> None:
    rows = []
    for seed in args.seeds:
        config = AgentConfig(task=args.task, model=args.model, algo=args.algo, obs_mode=args.obs_mode,
                             num_envs=args.num_envs, total_timesteps=args.total_timesteps, seed=seed,
                             learning_starts=args.learning_starts, eval_episodes=args.eval_episodes,
                             out=args.out / f"seed{seed}", threads=args.threads, progress=False)
        report = train_in_dream(config)
        rows.append((seed, report["train"], report["agent"], report["random"]))

    print(f"{args.task}, {args.algo} on {args.obs_mode}, {args.total_timesteps} dream steps, "
          f"{args.eval_episodes} real episodes per seed\n")
    print("| seed | dream steps/s | agent return | random return | ratio | agent success | random success |")
    print("|---|---|---|---|---|---|---|")
    for seed, train, agent, rand in rows:
        ratio = agent["mean_return"] / rand["mean_return"] if rand["mean_return"] else float("nan")
        print(f"| {seed} | {train['steps_per_s']} | {agent['mean_return']:.1f} | {rand['mean_return']:.1f} | "
              f"{ratio:.2f} | {agent['success_rate']:.2f} | {rand['success_rate']:.2f} |")
    if len(rows) > 1:
        agent_mean = np.mean([agent["mean_return"] for _, _, agent, _ in rows])
        rand_mean = np.mean([rand["mean_return"] for _, _, _, rand in rows])
        print(f"| mean | | {agent_mean:.1f} | {rand_mean:.1f} | {agent_mean / rand_mean:.2f} | | |")


if __name__ == "__main__":
    main(tyro.cli(Args))
