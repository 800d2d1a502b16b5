"""How a world model of several tasks tells them apart: the task's index among the model's tasks, checked and
turned into the inputs of the networks that read it.

A model of K > 1 tasks with ``task_input="embedding"`` gives the DiT a learned task embedding (added to its noise
embedding, so it reaches every adaLN modulation) and the state transition and reward head a one-hot task vector;
with ``task_input="scene"`` no network is told the task, which then shows only in the scene itself (its objects in
the latents, its object and goal positions in the state). Either way the renderer composites each task's own
static background.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

TASK_INPUTS = ("scene", "embedding")


def check_task(task: Tensor | None, num_tasks: int, batch: int) -> Tensor | None:
    """``task [B]`` (long indices into the model's tasks) checked for a network with ``num_tasks`` task inputs;
    None where the network reads no task (``num_tasks`` 0: whatever is given is not read).

    Raises:
        ValueError: a network with task inputs gets no ``task``, or one of another shape, dtype or range.
    """
    if not num_tasks:
        return None
    if task is None:
        raise ValueError(f"this network tells {num_tasks} tasks apart: pass task, [B] indices into the model's "
                         "tasks")
    if task.shape != (batch,) or task.dtype != torch.long:
        raise ValueError(f"task must be [B] = [{batch}] long indices, got {list(task.shape)} {task.dtype}")
    if len(task) and not (0 <= int(task.min()) and int(task.max()) < num_tasks):
        raise ValueError(f"task indices must lie in [0, {num_tasks}), got {task.tolist()}")
    return task


def task_one_hot(task: Tensor | None, num_tasks: int, batch: int, dtype: torch.dtype) -> list[Tensor]:
    """``[one-hot [B, K]]`` of :func:`check_task`'s ``task``, or ``[]`` for a network without task inputs (to
    extend a list of input features)."""
    task = check_task(task, num_tasks, batch)
    return [] if task is None else [F.one_hot(task, num_tasks).to(dtype)]


def task_told(tasks: tuple[str, ...], task_input: str) -> bool:
    """Whether the networks of a model of ``tasks`` know which task they serve: a single task needs no telling,
    several need ``task_input`` "embedding"."""
    return len(tasks) == 1 or task_input == "embedding"


def task_count(tasks: tuple[str, ...], task_input: str) -> int:
    """K, the ``num_tasks`` of the networks of a model of ``tasks`` that read the task: the task count with
    ``task_input`` "embedding" and several tasks, else 0."""
    return len(tasks) if len(tasks) > 1 and task_input == "embedding" else 0
