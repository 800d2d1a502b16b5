"""The files of an MBPO run and its checkpoints: where they live, how one is written whole, which one a rerun resumes.

``<out>`` holds ``run.json`` (the settings), ``progress.csv``, ``report.json``, the real episodes under ``episodes/``
and one checkpoint directory, ``checkpoint-<real steps>``: the agent, SAC's buffers (real and imagined), the world
model, and the loop's state (``loop.pt``: its generator, progress rows, counters, the model updater's state). A
checkpoint is written whole into a fresh directory before ``latest.json`` points to it and the older one is removed,
so an interruption at any moment leaves the last whole checkpoint.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from stable_baselines3 import SAC

from gwm_gym.atomic import write_atomic, write_json_atomic
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.train_state import save_state

RUN_FILE = "run.json"
LATEST_FILE = "latest.json"
EPISODES_DIR = "episodes"
AGENT_FILE = "agent.zip"
REPLAY_FILE = "replay_buffer.pkl"
LOOP_FILE = "loop.pt"
MODEL_DIR = "model"


def checkpoint_dir(out: Path, steps: int) -> Path:
    """The checkpoint directory of ``steps`` real steps."""
    return out / f"checkpoint-{steps:09d}"


def save_checkpoint(out: Path, agent: SAC, model: GaussianWorldModel, loop: dict[str, Any]) -> Path:
    """A whole checkpoint of the run in ``out`` at the agent's real steps in a fresh directory (agent, buffers,
    ``model`` and the ``loop`` state), then ``latest.json`` pointing to it, then the older ones removed; returns the
    directory."""
    steps = int(agent.num_timesteps)
    directory = checkpoint_dir(out, steps)
    if directory.exists():
        shutil.rmtree(directory)
    write_atomic(directory / REPLAY_FILE, agent.save_replay_buffer)
    write_atomic(directory / AGENT_FILE, agent.save)
    model.save(directory / MODEL_DIR)
    save_state(directory / LOOP_FILE, loop)
    write_json_atomic(out / LATEST_FILE, {"checkpoint": directory.name, "real_steps": steps})
    for old in out.glob("checkpoint-*"):
        if old != directory:
            shutil.rmtree(old)
    return directory


def latest_checkpoint(out: Path) -> dict[str, Any] | None:
    """``latest.json`` of the run in ``out`` (``checkpoint``, the directory's name, and its ``real_steps``), or None
    where the run was interrupted before its first checkpoint.

    Raises:
        FileNotFoundError: the checkpoint it points to is incomplete.
    """
    if not (out / LATEST_FILE).is_file():
        return None
    latest = json.loads((out / LATEST_FILE).read_text())
    if not (out / latest["checkpoint"] / LOOP_FILE).is_file():
        raise FileNotFoundError(f"{out / LATEST_FILE} points to {latest['checkpoint']}, which is incomplete")
    return latest
