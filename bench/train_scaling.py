"""Benchmark: world-model training on 1 and on N processes (torch.distributed, gloo), per stage: steps/s, samples/s
(the global batch, the same in every setting, times steps/s) and peak memory per process.

    python bench/train_scaling.py                       # 1 and 2 processes of 1 thread, and 1 process of 2 threads
    python bench/train_scaling.py --steps 100 --data runs/data

Each setting trains the CPU default model from scratch for ``steps`` steps of every stage on the same dataset (collected
first if missing) with the default global batches. Each process runs what ``torchrun --nproc-per-node N -m gwm_gym
train`` runs; the rate of a stage is the median of its TensorBoard ``steps_per_s`` points, so data loading, scene
building and validation are left out. Ratios are against the first setting.
"""

from __future__ import annotations

import json
import os
import resource
import socket
import statistics
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.multiprocessing as mp
import tyro
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from gwm_gym.train import STAGES, TENSORBOARD_DIR, TrainConfig, train


@dataclass
class Args:
    data: Path = Path("runs/data_bench")
    """dataset (collected to ``episodes`` episodes of reach-v3 if it has fewer)"""
    episodes: int = 6
    """episodes of the dataset"""
    steps: int = 40
    """optimiser steps of every stage"""
    settings: tuple[str, ...] = ("1x1", "2x1", "1x2")
    """processes x torch threads per process"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _process(rank: int, world_size: int, port: int, config: TrainConfig, memory: Path) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(config.threads)
    train(config)
    (memory / f"{rank}.json").write_text(json.dumps(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def stage_rates(out: Path) -> dict[str, float]:
    """Median ``steps_per_s`` of each stage in a run's TensorBoard files."""
    events = EventAccumulator(str(out / TENSORBOARD_DIR), size_guidance={"scalars": 0})
    events.Reload()
    return {s: statistics.median(e.value for e in events.Scalars(f"{s}/steps_per_s")) for s in STAGES}


def main(args: Args) -> None:
    base = TrainConfig(data=args.data, episodes=args.episodes, progress=False, checkpoint_every=10 * args.steps,
                       state_episodes=20)
    stages = {f"{s}_stage": replace(getattr(base, f"{s}_stage"), steps=args.steps) for s in STAGES}
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for setting in args.settings:
            processes, threads = (int(x) for x in setting.split("x"))
            out, memory = Path(tmp) / setting, Path(tmp) / f"{setting}-memory"
            memory.mkdir()
            config = replace(base, out=out, threads=threads, **stages)
            mp.start_processes(_process, args=(processes, _free_port(), config, memory), nprocs=processes,
                               start_method="spawn")
            peak = [json.loads((memory / f"{r}.json").read_text()) for r in range(processes)]
            rows[setting] = (stage_rates(out), max(peak))
    first = rows[args.settings[0]][0]
    print(f"{args.steps} steps per stage, reach-v3, {args.episodes} episodes; global batch per stage: "
          + ", ".join(f"{s} {getattr(base, f'{s}_stage').batch}" for s in STAGES))
    print("| processes x threads | " + " | ".join(f"{s} steps/s (samples/s, ratio)" for s in STAGES)
          + " | peak memory per process (MiB) |")
    print("|---" * (len(STAGES) + 2) + "|")
    for setting, (rates, peak) in rows.items():
        cells = [f"{rates[s]:.2f} ({rates[s] * getattr(base, f'{s}_stage').batch:.0f}, {rates[s] / first[s]:.2f}x)"
                 for s in STAGES]
        print(f"| {setting} | " + " | ".join(cells) + f" | {peak:.0f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
