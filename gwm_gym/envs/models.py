"""Which world model an env runs: a loaded model, a checkpoint path or shipped name, or the task's default."""

from __future__ import annotations

from pathlib import Path

import gwm_gym
from gwm_gym.capture import family_of
from gwm_gym.models.world_model import GaussianWorldModel


def resolve_model(task: str, model: str | Path | GaussianWorldModel | None) -> GaussianWorldModel:
    """The model for ``task``.

    Raises:
        ValueError: an unknown task, no model for the task (the message lists the tasks that have one), or a
            model trained on another task.
    """
    family_of(task)  # an unknown task is refused with the list of tasks
    if model is None:
        if task not in gwm_gym.available_models():
            raise ValueError(
                f"no shipped model for {task!r}; tasks with a model: {gwm_gym.available_models()} "
                "(or pass model= a checkpoint trained with `gwm-gym train`)"
            )
        model = task
    if not isinstance(model, GaussianWorldModel):
        model = gwm_gym.load(model)
    if model.config.task != task:
        raise ValueError(f"the model was trained on {model.config.task!r}, not on {task!r}")
    return model.eval()
