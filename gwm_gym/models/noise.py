"""Standard normal draws from one generator for a whole batch, or from one generator per row: then a row's draws
do not depend on the other rows of its batch, so a batch split over the processes of a distributed run draws
what the whole batch draws in one process."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

Generators = torch.Generator | Sequence[torch.Generator]
"""one generator, or one per row of the batch"""


def normal(shape: tuple[int, ...] | torch.Size, generator: Generators, dtype: torch.dtype = torch.float32) -> Tensor:
    """``[*shape]`` draws of N(0, 1) on the generator's device; row b from ``generator[b]`` alone where a sequence
    of ``shape[0]`` generators is given.

    Raises:
        ValueError: a sequence of another length than ``shape[0]``.
    """
    if isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=generator.device, dtype=dtype)
    if len(generator) != shape[0]:
        raise ValueError(f"need one generator or one per row ({shape[0]}), got {len(generator)}")
    return torch.stack([torch.randn(shape[1:], generator=g, device=g.device, dtype=dtype) for g in generator])
