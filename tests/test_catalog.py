"""Tests for ``gwm-gym models``: the shipped and cached models, their tasks and their cards' headline figures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import COMMIT, cached_repo

import gwm_gym
from gwm_gym.catalog import FIGURES, card_figures, catalog, format_catalog
from gwm_gym.cli import main
from gwm_gym.eval_summary import METHODS, MOVED_METHODS, STALE_METHODS, STATE_ROWS
from gwm_gym.model_card import format_table


def result_with(value: dict[str, float]) -> dict:
    """An evaluation result (as :func:`gwm_gym.evaluate.evaluate` returns it) over horizons 1-25 whose every
    figure is ``value[kind] + index / 100`` (the index of the method), at any horizon."""
    horizons, kinds = list(range(1, 26)), ["expert", "random"]

    def rows(kind: str, methods: tuple[str, ...]) -> dict:
        return {m: [value[kind] + i / 100] * 3 for i, m in enumerate(methods)}

    part = {"rollouts": 4, "moved_psnr": {**rows("moved", MOVED_METHODS), "pixels": [10, 20, 30]},
            "stale_share": rows("stale", STALE_METHODS),
            "state_errors": {who: {"hand_cm": [value["hand"] + i / 100] * 3, "object_cm": [1.0] * 3}
                             for i, who in enumerate(STATE_ROWS)}}
    return {**part, "report_horizons": [1, 10, 20], "moved_horizons": [1, 10, 25], "state_horizons": [1, 10, 25],
            "per_horizon": {m: {"psnr": [value["whole"] + i / 100] * len(horizons), "ssim": [0.5] * len(horizons)}
                            for i, m in enumerate(METHODS)},
            "chamfer_m": [0.01] * len(horizons), "driver": {"random_process": "uniform", "ou_theta": None},
            "by_kind": {kinds[0]: {**part, "moved_psnr": {**rows("other", MOVED_METHODS), "pixels": [1, 2, 3]}},
                        kinds[1]: None}}


def test_a_cards_headline_figures_are_read_back_per_task_from_its_first_tables() -> None:
    """The writer's tables read back: whole frame and moved region at h=10, the hand at h=25, the dream beside
    copy-last and the start state held; a later table of a kind (an episode kind's) is not the headline."""
    first = result_with({"whole": 28.0, "moved": 17.0, "stale": 0.2, "hand": 3.0, "other": 5.0})
    second = result_with({"whole": 25.0, "moved": 15.0, "stale": 0.3, "hand": 4.0, "other": 6.0})
    card = "\n".join(["# gwm-gym world model: two-tasks", "", "Prose | with a bar.", "",
                      "## gwm-gym world model: reach-v3", "", format_table(first), "",
                      "## gwm-gym world model: push-v3", "", format_table(second)])
    figures = card_figures(card)
    assert figures == {
        "reach-v3": {"whole_psnr_h10": 28.0, "copy_last_whole_psnr_h10": 28.02, "moved_psnr_h10": 17.0,
                     "copy_last_moved_psnr_h10": 17.02, "hand_cm_h25": 3.0, "constant_hand_cm_h25": 3.02},
        "push-v3": {"whole_psnr_h10": 25.0, "copy_last_whole_psnr_h10": 25.02, "moved_psnr_h10": 15.0,
                    "copy_last_moved_psnr_h10": 15.02, "hand_cm_h25": 4.0, "constant_hand_cm_h25": 4.02},
    }
    assert card_figures("# gwm-gym world model: reach-v3\n\nNo tables.") == {}


def test_the_shipped_models_are_listed_with_every_task_and_their_cards_figures() -> None:
    """Every shipped model, every task it covers (the six-task one row per task), and the figures of its card
    (shipped cards of either table format) as the card prints them."""
    models = {m.name: m for m in catalog(cache_dir="/nonexistent")}
    assert sorted(models) == gwm_gym.available_models()
    covered = {task: name for name, m in models.items() for task in m.tasks}
    assert set(covered) == set(gwm_gym.shipped_tasks())
    for model in models.values():
        card = (model.path / "MODEL_CARD.md").read_text()
        assert model.source == "shipped" and 1 < model.size_mb < 64
        for task in model.tasks:
            assert set(model.figures[task]) == set(FIGURES.values()), (model.name, task)
            assert all(f"| {value:.4g} |" in card or f"| {value:g} |" in card
                       for value in model.figures[task].values()), (model.name, task)
    table = format_catalog(list(models.values()))
    assert table.count("\n") == 1 + sum(len(m.tasks) for m in models.values())


def test_a_cached_hub_checkpoint_is_listed_by_its_id_and_commit(tiny_model_path: Path, offline_cache: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    cached_repo(offline_cache, "org/tiny-reach", tiny_model_path)
    (offline_cache / "models--org--other" / "snapshots" / COMMIT).mkdir(parents=True)  # no checkpoint: left out
    (offline_cache / "models--org--other" / "refs").mkdir()
    (offline_cache / "models--org--other" / "refs" / "main").write_text(COMMIT)
    cached = [m for m in catalog() if m.source == "hub cache"]
    assert [(m.name, m.tasks) for m in cached] == [(f"org/tiny-reach@{COMMIT}", ("reach-v3",))]
    assert gwm_gym.load(cached[0].name).config.task == "reach-v3"  # what the list names, load takes
    main(["models", "--json"])
    listed = json.loads(capsys.readouterr().out)
    assert [m["name"] for m in listed] == [*gwm_gym.available_models(), f"org/tiny-reach@{COMMIT}"]
    main(["models"])
    out = capsys.readouterr().out
    assert f"| org/tiny-reach@{COMMIT} | hub cache |" in out and "gwm-gym train --task <task>" in out


def test_a_damaged_shipped_config_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "config.json").write_text("{not json")
    monkeypatch.setattr(gwm_gym, "CHECKPOINTS", tmp_path)
    with pytest.raises(ValueError, match=r"broken/config.json is not a gwm-gym checkpoint's"):
        catalog(cache_dir=tmp_path / "no-cache")
