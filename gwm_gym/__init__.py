"""gwm-gym: Gymnasium dream environments driven by a Gaussian World Model."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

__version__ = "0.1.0"

CHECKPOINTS = Path(__file__).parent / "checkpoints"

from gwm_gym import envs as envs  # noqa: E402 - registers the Gymnasium IDs, without importing gymnasium

if TYPE_CHECKING:
    from gwm_gym.models.world_model import GaussianWorldModel


def available_models() -> list[str]:
    """Names of the checkpoints shipped inside the package."""
    if not CHECKPOINTS.is_dir():
        return []
    return sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "config.json").is_file())


def shipped_tasks() -> dict[str, str]:
    """Every task a shipped checkpoint covers, mapped to that checkpoint's name: the checkpoint named after the task
    if there is one, else the first by name of the shipped models of several tasks whose ``config.tasks`` lists it.

    Raises:
        ValueError: a shipped ``config.json`` that is not a checkpoint's config (the message names the file).
    """
    from gwm_gym.models.checkpoint import CONFIG_FILE, stored_tasks

    covered: dict[str, str] = {}
    for name in available_models():
        path = CHECKPOINTS / name / CONFIG_FILE
        try:
            tasks = stored_tasks(json.loads(path.read_text())["config"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"shipped checkpoint config {path} is not a gwm-gym checkpoint's: {exc!r}") from exc
        for task in tasks:
            if task == name or task not in covered:
                covered[task] = name
    return dict(sorted(covered.items()))


def load(name_or_path: str | os.PathLike, device: str = "cpu") -> GaussianWorldModel:
    """A trained :class:`~gwm_gym.models.world_model.GaussianWorldModel` by checkpoint path, shipped name or
    Hugging Face Hub id (``org/name[@revision]``, see :mod:`gwm_gym.hub`), in that order.

    Raises:
        FileNotFoundError: none of the three; the message lists the shipped names (and, for a hub id, why the hub
            gave none).
        ValueError: the checkpoint is corrupt, of another format version, has a malformed config field or
            NaN or inf weights, or its weights do not match the ``weights_sha256`` of its config; the message
            names the field or tensors (see :meth:`~gwm_gym.models.world_model.GaussianWorldModel.load`).
    """
    from gwm_gym.hub import hub_checkpoint, hub_reference
    from gwm_gym.models.world_model import GaussianWorldModel

    path = Path(name_or_path)
    if not path.is_dir() and (CHECKPOINTS / str(name_or_path)).is_dir():
        path = CHECKPOINTS / str(name_or_path)
    hub = None if path.is_dir() else hub_reference(str(name_or_path))
    if hub is not None:
        try:
            path = hub_checkpoint(*hub)
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"no checkpoint {str(name_or_path)!r}: not a directory, not a shipped model "
                                    f"(shipped: {available_models() or 'none'}), and {exc}") from exc
    if not path.is_dir():
        raise FileNotFoundError(
            f"no checkpoint {str(name_or_path)!r}: not a directory, and not a shipped model "
            f"(shipped: {available_models() or 'none'})"
        )
    return GaussianWorldModel.load(path, device=device)
