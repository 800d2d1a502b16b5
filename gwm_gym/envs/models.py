"""Which world model an env runs: a loaded model, a checkpoint path or shipped name, or the task's default."""

from __future__ import annotations

from pathlib import Path

import gwm_gym
from gwm_gym.capture import family_of
from gwm_gym.device import resolve_device
from gwm_gym.models.world_model import GaussianWorldModel


def resolve_model(task: str, model: str | Path | GaussianWorldModel | None,
                  device: str | None = None) -> GaussianWorldModel:
    """The model for ``task`` on ``device`` (see :func:`~gwm_gym.device.resolve_device`); None leaves a given
    model where it is and loads a named one on the CPU. ``model=None`` takes the shipped checkpoint that covers the
    task (:func:`gwm_gym.shipped_tasks`). A given model on another device is moved there (in place,
    so that the envs sharing it keep sharing it).

    Raises:
        ValueError: an unknown task or device, no model for the task (the message lists the tasks that have one),
            or a model that does not cover the task (one model may cover several, ``config.tasks``).
    """
    where = None if device is None else resolve_device(device)
    family_of(task)  # an unknown task is refused with the list of tasks
    if model is None:
        shipped = gwm_gym.shipped_tasks()
        if task not in shipped:
            raise ValueError(
                f"no shipped model for {task!r}; tasks with a model: {list(shipped)}. Make one with `gwm-gym train "
                f"--task {task} --out runs/models/{task}` and pass model='runs/models/{task}' (`gwm-gym models` lists "
                "the models on this machine, those fetched from the hub too)"
            )
        model = shipped[task]
    if not isinstance(model, GaussianWorldModel):
        model = gwm_gym.load(model, device=where or "cpu")
    model.task_index(task)
    if where is not None and model.device != where:
        model.to(where)
    return model.eval()
