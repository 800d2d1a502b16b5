"""gwm-gym: Gymnasium dream environments driven by a Gaussian World Model."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

__version__ = "0.1.0"

CHECKPOINTS = Path(__file__).parent / "checkpoints"

from gwm_gym import envs as envs  # noqa: E402 - registers the Gymnasium IDs

if TYPE_CHECKING:
    from gwm_gym.models.world_model import GaussianWorldModel


def available_models() -> list[str]:
    """Names of the checkpoints shipped inside the package."""
    if not CHECKPOINTS.is_dir():
        return []
    return sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "config.json").is_file())


def load(name_or_path: str | os.PathLike, device: str = "cpu") -> GaussianWorldModel:
    """A trained :class:`~gwm_gym.models.world_model.GaussianWorldModel` by shipped name or checkpoint path.

    Raises:
        FileNotFoundError: neither a checkpoint directory nor a shipped name; the message lists the names.
        ValueError: the checkpoint is corrupt, of another format version, has a malformed config field or
            NaN or inf weights, or its weights do not match the ``weights_sha256`` of its config; the message
            names the field or tensors (see :meth:`~gwm_gym.models.world_model.GaussianWorldModel.load`).
    """
    from gwm_gym.models.world_model import GaussianWorldModel

    path = Path(name_or_path)
    if not path.is_dir() and (CHECKPOINTS / str(name_or_path)).is_dir():
        path = CHECKPOINTS / str(name_or_path)
    if not path.is_dir():
        raise FileNotFoundError(
            f"no checkpoint {str(name_or_path)!r}: not a directory, and not a shipped model "
            f"(shipped: {available_models() or 'none'})"
        )
    return GaussianWorldModel.load(path, device=device)
