"""The resumable state of a ``gwm-gym train`` run, ``<out>/train_state.pt``: what it records and when it may resume.

The state holds the weights, the current stage's optimiser, generator and step, the history, the run's settings
(:func:`run_record`) and its training and validation episodes. A resume whose settings differ is refused with
the list of differences, except for the settings that shape no weights (the fields ``TrainConfig`` declares with
:func:`~gwm_gym.resume.resume_free`) and the stage settings of a stage the state has not started yet (nothing
trained so far depends on them).

:func:`save_state` and :func:`load_state` write and read every run state of the package (this one,
``finetune_state.pt``, and the ``loop.pt`` of an MBPO checkpoint), stamped with :data:`STATE_VERSION`: a state of a
newer format is refused, naming both versions; one without a version (written before it was recorded) loads as
version 1.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from gwm_gym import __version__
from gwm_gym.atomic import write_atomic
from gwm_gym.config_json import setting_differences, with_defaults
from gwm_gym.distributed import Processes
from gwm_gym.interrupts import StopRequest
from gwm_gym.resume import resume_free_fields

if TYPE_CHECKING:
    from gwm_gym.models.world_model import GaussianWorldModel
    from gwm_gym.training.config import TrainConfig

STATE_FILE = "train_state.pt"
STATE_VERSION = 1
"""format version of the run states this package writes and the newest it reads"""


@dataclass
class Checkpoint:
    """The resumable state of one run, ``<out>/train_state.pt``.

    Attributes:
        path: the state file.
        record: the run's settings (:func:`run_record`).
        episodes: indices of the training and validation episodes, ``{"train": [...], "val": [...]}``.
        loaded: the state the run started from (already checked against ``record`` and ``episodes``), or None.
        processes: the run's processes, of which the main one alone writes.
        stop: asks the run to save at the next step of a stage and stop (:mod:`gwm_gym.interrupts`).
    """

    path: Path
    record: dict[str, Any]
    episodes: dict[str, list[int]]
    loaded: dict | None
    processes: Processes = Processes()
    stop: StopRequest = field(default_factory=StopRequest)

    def resume(self, stage: str) -> dict | None:
        """The loaded state if it stopped in the middle of ``stage`` (its optimiser, generator and step), else None."""
        state = self.loaded
        return state if state is not None and state["stage"] == stage and state["optimizer"] is not None else None

    def save(self, model: GaussianWorldModel, optimizer: torch.optim.Optimizer | None, stage: str, step: int,
             generator: torch.Generator | None, history: dict) -> None:
        """Write the state after ``step`` steps of ``stage`` (optimiser and generator None: the stage is done); only
        the main process writes."""
        if not self.processes.main:
            return
        state = {
            "config": self.record,
            "episodes": self.episodes,
            "model": model.state_dict(),
            "optimizer": None if optimizer is None else optimizer.state_dict(),
            "stage": stage,
            "step": step,
            "generator": None if generator is None else generator.get_state(),
            "history": json.loads(json.dumps(history)),
        }
        save_state(self.path, state)


def run_record(config: TrainConfig) -> dict[str, Any]:
    """The settings of a run that shape its weights, as stored in ``train_state.pt`` (JSON types only).

    Every TrainConfig field but those it declares resume-free (:func:`~gwm_gym.resume.resume_free_fields`), nested
    configs included; the dataset root is absolute, so a resume from another working directory reads the same
    record.
    """
    free = resume_free_fields(config)
    record = {k: v for k, v in asdict(config).items() if k not in free}
    record["data"] = Path(config.data).resolve()
    return json.loads(json.dumps(record, default=str))


def start_over(out: Path) -> str:
    """How to leave a state behind, for error messages."""
    return f"to train from scratch delete {out / STATE_FILE} or choose another --out"


def check_resume(state: dict, config: TrainConfig, path: Path, stages: tuple[str, ...]) -> None:
    """Refuse to resume ``state`` under ``config`` where a setting that shaped its weights differs; the stage
    settings (``<stage>_stage``) of ``stages`` the state has not started yet may differ.

    Raises:
        ValueError: the state records no settings, or some differ; the message lists each as
            ``setting: stored vs requested`` and says how to start over.
    """
    if "config" not in state:
        raise ValueError(f"{path} records no run settings (an older gwm-gym wrote it); {start_over(path.parent)}")
    started = {*state["history"].get("done", []), state["stage"]}
    unshaped = [f"{name}_stage" for name in stages if name not in started]  # nothing trained depends on them
    # a setting added after the state was written (nested ones too) was at its default then
    stored = with_defaults(state["config"], run_record(type(config)(task=config.task)))
    differ = setting_differences(stored, run_record(config), ignore=unshaped)
    if differ:
        raise ValueError(f"{path} is the state of another run; these settings differ (stored vs requested):\n  "
                         + "\n  ".join(differ) + f"\nResume with the stored settings, or {start_over(path.parent)}.")


def save_state(path: Path, state: dict[str, Any]) -> None:
    """Write the run state ``state`` (tensors and JSON types) to ``path`` atomically, stamped with
    :data:`STATE_VERSION`.

    Raises:
        OSError: the write failed (named, with the cause); the previous state at ``path`` is left as it was.
    """
    stamped = {"format_version": STATE_VERSION, **state}
    write_atomic(path, lambda f: torch.save(stamped, f))


def load_state(path: Path) -> dict | None:
    """The run state at ``path`` (None where there is none), loaded without pickle.

    Raises:
        ValueError: the file is unreadable, not a run state, or of a newer format than :data:`STATE_VERSION` (the
            message names both versions).
    """
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)  # a GPU run's state resumes anywhere
    except Exception as exc:  # noqa: BLE001 - any unreadable state is reported the same way
        raise ValueError(f"{path} is corrupt ({exc!r}); delete it to train from scratch") from exc
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a run state (it holds a {type(state).__name__}); delete it to start over")
    version = state.get("format_version", 1)
    if not isinstance(version, int) or version > STATE_VERSION:
        raise ValueError(f"{path} is a run state of format version {version}; this gwm_gym ({__version__}) reads "
                         f"versions up to {STATE_VERSION}: upgrade gwm-gym to resume it, or delete it to start over")
    return state
