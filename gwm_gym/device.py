"""Where the tensors live and in what precision the matrix products run: the ``device`` and ``precision`` options
of training, evaluation, agents and the dream envs; and how much memory the process holds, which long runs record."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import torch

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"
PRECISIONS = ("fp32", "bf16")
"""``fp32``: float32 throughout; ``bf16``: bfloat16 autocast (matrix products and convolutions in bfloat16, the
weights, optimiser and losses in float32)"""


def resolve_device(device: str | torch.device | None = "auto") -> torch.device:
    """The torch device ``device`` names: ``auto`` (or None) the first CUDA device when there is one, else the CPU.

    Raises:
        ValueError: a name that is not one of :data:`DEVICE_CHOICES`, or a CUDA device this machine lacks (the
            message says how many it has).
    """
    if device is None or device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be {DEVICE_CHOICES}, got {device!r}") from exc
    if resolved.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be {DEVICE_CHOICES}, got {device!r}")
    if resolved.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if (resolved.index or 0) >= count:
            raise ValueError(f"device {device!r} asked for, and this machine has {count} CUDA device(s) usable by "
                             f"torch {torch.__version__}; use --device cpu or auto")
        return torch.device("cuda", resolved.index if resolved.index is not None else torch.cuda.current_device())
    return resolved


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ValueError naming them."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """The autocast context of ``precision`` on ``device`` (a no-op for ``fp32``)."""
    if check_precision(precision) == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def rss_mb() -> float:
    """This process's resident memory now (not its peak), MiB, from ``/proc/self/statm``; NaN on a system without
    it (not Linux)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except FileNotFoundError:
        return float("nan")
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
