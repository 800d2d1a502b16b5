"""Tests for gwm_gym.atomic: a write that fails (a full disk, a failing sync or rename) or is interrupted leaves the
file as it was, and says which file and why."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import full_disk

from gwm_gym.atomic import TEMP_SUFFIX, write_atomic
from gwm_gym.data import BehaviourRun, load_run, save_run
from gwm_gym.data.runs import run_path


def failing(code: int):
    """A stand-in for an ``os`` function that fails with ``code``."""

    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    return fail


WRITERS = {
    "bytes": lambda f: f.write(b"new content " * 100),
    "torch.save": lambda f: torch.save({"weights": torch.ones(100)}, f),  # torch turns the OSError into another
}


@pytest.mark.parametrize("writer", WRITERS)
@pytest.mark.parametrize(("where", "code"), [("write", errno.ENOSPC), ("fsync", errno.EIO), ("replace", errno.EIO)])
def test_a_failed_write_leaves_the_file_as_it_was_and_names_it_and_the_cause(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, writer: str, where: str, code: int) -> None:
    """Out of space while writing, or a failing fsync or rename: the old content stays, no temporary file is left,
    and the OSError carries the errno and names the file and the cause."""
    path = tmp_path / "state.pt"
    path.write_bytes(b"old content")
    disk = full_disk(monkeypatch, room=10 if where == "write" else 10**9)
    if where != "write":
        setattr(disk, where, failing(code))
    with pytest.raises(OSError) as error:
        write_atomic(path, WRITERS[writer])
    assert error.value.errno == code
    assert str(error.value) == f"[Errno {code}] could not write {path} ({os.strerror(code)}); it is left as it was"
    assert path.read_bytes() == b"old content" and not list(tmp_path.glob(f"*{TEMP_SUFFIX}"))


def test_an_interrupt_during_a_write_stays_an_interrupt(tmp_path: Path) -> None:
    """Ctrl-C (or a stop's Interrupted) in the middle of a write leaves the file and reaches the caller as it was."""
    path = tmp_path / "state.pt"
    path.write_bytes(b"old content")

    def interrupted(f) -> None:
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, interrupted)
    assert path.read_bytes() == b"old content" and not list(tmp_path.glob(f"*{TEMP_SUFFIX}"))


def test_an_episode_save_on_a_full_disk_keeps_the_previous_episode(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Rewriting an episode file on a full disk fails naming the file and the cause; the episode there still loads."""

    def run(seed: int) -> BehaviourRun:
        steps = np.random.default_rng(seed).random((5, 4), np.float32)
        return BehaviourRun(seed, np.zeros(3), np.zeros((6, 39)), steps, steps[:, 0], steps[:, 1] > 0.5,
                            np.zeros(5, np.int8))

    save_run(tmp_path, "reach-v3", 0, run(1))
    full_disk(monkeypatch, room=200)
    path = run_path(tmp_path, "reach-v3", 0)
    with pytest.raises(OSError, match=f"could not write {path} \\(No space left on device\\)"):
        save_run(tmp_path, "reach-v3", 0, run(2))
    kept = load_run(path)
    assert kept.seed == 1 and np.array_equal(kept.action, run(1).action)
