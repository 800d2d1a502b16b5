"""Tests for the gwm-gym command: every subcommand has --help, and the main job writes its outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gwm_gym.cli import main
from gwm_gym.data import open_dataset
from gwm_gym.splats import load_ply


@pytest.mark.parametrize("subcommand", [[], ["collect"], ["demo"], ["train"], ["evaluate"]])
def test_help(subcommand: list[str]) -> None:
    """``gwm-gym [sub] --help`` exits 0 and documents the options."""
    result = subprocess.run(
        [sys.executable, "-m", "gwm_gym.cli", *subcommand, "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "usage: gwm-gym" in result.stdout
    if subcommand in (["collect"], ["demo"]):
        assert "--tasks" in result.stdout and "--max-episode-steps" in result.stdout
    if subcommand == ["train"]:
        assert "--vae-stage.steps" in result.stdout and "--dynamics-stage.steps" in result.stdout
    if subcommand == ["evaluate"]:  # the report goes beside the model, never into it
        text = " ".join(result.stdout.replace("│", " ").split())
        assert "--out" in text and "default runs/eval/<model directory name>" in text


def test_agent_help_documents_training_and_checkpoints() -> None:
    """``gwm-gym agent --help`` exits 0 and documents the algorithm, the budget, the checkpoints and the output."""
    result = subprocess.run(
        [sys.executable, "-m", "gwm_gym.cli", "agent", "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert "usage: gwm-gym agent" in result.stdout
    for option in ("--algo", "--obs-mode", "--total-timesteps", "--eval-episodes", "--checkpoint-every", "--out"):
        assert option in result.stdout, option


def test_unknown_task_is_a_clear_error(capsys: pytest.CaptureFixture) -> None:
    """A task that MetaWorld lacks stops the command with a message listing the available tasks."""
    with pytest.raises(SystemExit) as exit_info:
        main(["collect", "--tasks", "reach-v9", "--no-progress"])
    assert exit_info.value.code == 2
    message = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert "unknown task(s) ['reach-v9']; available:" in message and "reach-v3" in message


def test_demo_writes_video_picture_ply_and_metrics(
    tmp_path: Path, tiny_model_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """The main job writes the dream-vs-real video with its metrics, the reconstruction picture, a loadable .ply,
    and a dataset; capture views come back above 30 dB."""
    main(["demo", "--out", str(tmp_path), "--episodes", "1", "--max-episode-steps", "6", "--frame", "4",
          "--model", str(tiny_model_path), "--rollout-steps", "5", "--no-progress"])
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["psnr_corner"] > 30 and metrics["psnr_corner2"] > 30 and metrics["psnr_corner3"] > 10
    assert (tmp_path / "real_vs_splats.png").stat().st_size > 10_000
    scene = load_ply(tmp_path / "scene.ply")
    assert scene.num_splats == metrics["foreground_splats"] + metrics["backdrop_splats"]
    assert len(open_dataset(tmp_path / "dataset")) == 1
    assert "real_vs_splats.png" in capsys.readouterr().out
    assert (tmp_path / "dream_vs_real.gif").stat().st_size > 10_000
    assert 0 < metrics["dream_psnr_h5"] < 60 and isinstance(metrics["real_success"], bool)
