"""Training on several processes with torch.distributed: ``torchrun --nproc-per-node N -m gwm_gym train ...``.

Every process holds the whole dataset. Each training step, all of them draw the same global batch (its indices,
and one noise seed per row) from one generator in the same state, and each trains on its own share of the rows:
process r on rows ``r b .. (r + 1) b - 1`` of a batch of ``N b``. DistributedDataParallel averages the gradients
of the processes' row means, which is the gradient of the whole batch's mean, so N processes take the steps that
one process takes on the whole batch (to float rounding). Rank 0 alone collects data and writes checkpoints, logs
and progress; the others wait for it where they read what it wrote. On CPUs the processes talk over gloo; on GPUs
each takes the GPU of its ``LOCAL_RANK`` and they talk over nccl.
"""

from __future__ import annotations

import inspect
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel

from gwm_gym.device import resolve_device

SEED_RANGE = 2**62
"""noise seeds of the rows are drawn from ``[0, SEED_RANGE)``"""


@dataclass(frozen=True)
class Processes:
    """This process's place among the training processes.

    Attributes:
        rank: this process's index, 0 for the one that writes.
        world_size: N, the number of processes.
        device: where this process trains.
    """

    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")

    @classmethod
    def from_environment(cls, device: str | None = "cpu") -> Processes:
        """The processes torchrun started (its ``WORLD_SIZE``), or this process alone, on ``device`` (see
        :func:`~gwm_gym.device.resolve_device`). Under torchrun a CUDA device means this process's GPU
        (``cuda:LOCAL_RANK``) and the nccl backend, the CPU the gloo backend; the process group is joined here.

        Raises:
            ValueError: an unknown device, or a CUDA device this machine lacks.
        """
        where = resolve_device(device)
        if int(os.environ.get("WORLD_SIZE", "1")) == 1:
            return cls(device=where)
        if where.type == "cuda":
            where = resolve_device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
            torch.cuda.set_device(where)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if where.type == "cuda" else "gloo")
        return cls(dist.get_rank(), dist.get_world_size(), where)

    @property
    def main(self) -> bool:
        """Whether this process is the one that writes (rank 0)."""
        return self.rank == 0

    def rows(self, batch: int) -> slice:
        """This process's rows of a global batch of ``batch``.

        Raises:
            ValueError: ``batch`` is not a multiple of ``world_size``.
        """
        if batch % self.world_size:
            raise ValueError(f"a batch of {batch} does not split over {self.world_size} processes; use a multiple")
        share = batch // self.world_size
        return slice(self.rank * share, (self.rank + 1) * share)

    def barrier(self) -> None:
        """Wait for all processes (nothing to wait for alone)."""
        if self.world_size > 1:
            dist.barrier()

    def wrap(self, module: nn.Module) -> nn.Module:
        """``module`` whose gradients are averaged over the processes (DistributedDataParallel), or itself alone.
        The processes hold the same buffers by construction, so they are not broadcast on each call."""
        if self.world_size == 1:
            return module
        # torch 2.13 renamed the option (the old name warns); older releases know only the old one
        options = inspect.signature(DistributedDataParallel).parameters
        no_sync = "forward_sync_buffers" if "forward_sync_buffers" in options else "broadcast_buffers"
        devices = {"device_ids": [self.device.index]} if self.device.type == "cuda" else {}
        return DistributedDataParallel(module, **devices, **{no_sync: False})

    def any(self, flag: bool) -> bool:
        """Whether ``flag`` holds on any process (this process's own alone); every process must ask together."""
        if self.world_size == 1:
            return flag
        held = torch.tensor([float(flag)], device=self.device)  # nccl: on the GPU
        dist.all_reduce(held, op=dist.ReduceOp.MAX)
        return bool(held.item())

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """``values`` averaged over the processes (each process's own alone)."""
        if self.world_size == 1 or not values:
            return values
        total = torch.tensor(list(values.values()), dtype=torch.float64, device=self.device)  # nccl: on the GPU
        dist.all_reduce(total)
        return dict(zip(values, (total / self.world_size).tolist()))


@dataclass
class BatchDraw:
    """The random draws of one training step: a global batch's, of which this process keeps its rows.

    Attributes:
        generator: the step's generator, in the same state on every process.
        processes: this process's place, which picks the rows.
        step: the optimiser steps the stage has taken before this one.
    """

    generator: torch.Generator
    processes: Processes
    step: int = 0

    def indices(self, count: int, batch: int) -> Tensor:
        """This process's rows of ``batch`` indices drawn uniformly from ``range(count)``."""
        return torch.randint(count, (batch,), generator=self.generator)[self.processes.rows(batch)]

    def generators(self, batch: int) -> list[torch.Generator]:
        """One generator for each of this process's rows of a batch of ``batch``, seeded by the global batch's
        draw, so a row's noise does not depend on how the batch is split."""
        seeds = torch.randint(SEED_RANGE, (batch,), generator=self.generator)[self.processes.rows(batch)]
        return [torch.Generator().manual_seed(int(s)) for s in seeds]
