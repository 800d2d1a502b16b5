"""Tests for gwm-gym evaluate: the report of the tiny model, written to its own directory, never into the model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import gwm_gym
from gwm_gym.atomic import TEMP_SUFFIX
from gwm_gym.cli import main
from gwm_gym.evaluate import EvaluateConfig, format_table, model_card


def tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for a directory)."""
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else None for p in sorted(root.rglob("*"))}


def test_evaluate_writes_report_and_card_to_out_only(tmp_path: Path, tiny_model_path: Path, capsys) -> None:
    """Evaluation reports every method at every horizon and writes metrics, plot, video and a complete model card to
    ``--out``, leaving the model directory byte-identical; a card is refused without a training record or a metric."""
    before = tree(tiny_model_path)
    out = tmp_path / "eval"
    main(["evaluate", "--model", str(tiny_model_path), "--data", str(tiny_model_path.parent / "data"),
          "--out", str(out), "--horizon", "3", "--starts", "0", "2", "--report-horizons", "1", "3", "--no-progress"])
    assert tree(tiny_model_path) == before
    result = json.loads((out / "metrics.json").read_text())
    assert set(result["per_horizon"]) == {"gwm", "gwm_memory", "copy_last", "vae"}
    for metrics in result["per_horizon"].values():
        assert all(len(v) == 3 for v in metrics.values())
    assert result["per_horizon"]["copy_last"]["psnr"][0] > 20  # the real frame t0 is a fair guess of t0 + 1
    assert (out / "rollout.gif").stat().st_size > 1000 and (out / "metrics.png").stat().st_size > 1000
    card = (out / "MODEL_CARD.md").read_text()
    assert card.startswith("# gwm-gym world model: reach-v3") and format_table(result) in card
    assert "Reward MAE" in card and not list(out.glob("*" + TEMP_SUFFIX))
    assert "| gwm | psnr |" in capsys.readouterr().out

    meta = json.loads((tiny_model_path / "config.json").read_text())
    with pytest.raises(ValueError, match=r"lacks \['reward_mae'\]"):
        model_card(meta, {k: v for k, v in result.items() if k != "reward_mae"})
    with pytest.raises(ValueError, match="records no `gwm-gym train` run"):
        model_card({**meta, "training": {"val_episodes": [0]}}, result)


@pytest.mark.parametrize("where", ["model", "inside model", "shipped checkpoints"])
def test_evaluate_refuses_out_in_a_model(tiny_model_path: Path, where: str) -> None:
    """An output directory that is the model, lies inside it, or lies in the package's checkpoints is refused."""
    out = {"model": tiny_model_path, "inside model": tiny_model_path / "eval",
           "shipped checkpoints": gwm_gym.CHECKPOINTS / "reach-v3" / "eval"}[where]
    with pytest.raises(ValueError, match="evaluation never writes into a model, choose another --out"):
        EvaluateConfig(model=tiny_model_path, out=out)


def test_evaluate_default_out_is_outside_the_model(tiny_model_path: Path, capsys) -> None:
    """The default output directory is runs/eval/<model directory name>, for a shipped model too; the command
    stops with the refusal when --out is the model."""
    assert EvaluateConfig(model=tiny_model_path).out == Path("runs/eval") / tiny_model_path.name
    assert EvaluateConfig(model=gwm_gym.CHECKPOINTS / "reach-v3").out == Path("runs/eval/reach-v3")
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", "--model", str(tiny_model_path), "--out", str(tiny_model_path), "--no-progress"])
    assert exit_info.value.code == 2
    assert "evaluation never writes into a model" in " ".join(capsys.readouterr().err.replace("│", " ").split())
