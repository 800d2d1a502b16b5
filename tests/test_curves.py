"""Tests for the success curves of mbpo runs (gwm_gym.agents.curves): IQM, bootstrap interval, the held-level rule,
grouping, the table and the files `gwm-gym curves` writes beside its picture."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from gwm_gym.agents.curves import (
    Curve,
    bands,
    cut_curves,
    format_summary,
    iqm,
    iqm_interval,
    label_curves,
    load_curve,
    plot_curves,
    steps_to,
    summary,
)
from gwm_gym.agents.mbpo import MBPOConfig
from gwm_gym.agents.mbpo_evaluation import COLUMNS, PROGRESS_FILE, write_csv
from gwm_gym.agents.mbpo_state import RUN_FILE
from gwm_gym.agents.sac_config import flat_record
from gwm_gym.atomic import write_json_atomic
from gwm_gym.cli import main


def curve(method: str, seed: int, success: list[float], every: int = 1000, returns: list[float] | None = None,
          task: str = "button-press-topdown-v3") -> Curve:
    """A curve evaluated every ``every`` real steps from 0, with its rows when ``returns`` are given."""
    steps = np.arange(len(success)) * every
    rows = [{"real_steps": float(s), "success_rate": r, "mean_return": g} for s, r, g in zip(steps, success, returns)] \
        if returns is not None else []
    return Curve(method, seed, task, steps, np.array(success), rows, {"task": task, "seed": seed})


def write_run(folder: Path, config: MBPOConfig, success: list[float], returns: list[float]) -> Path:
    """A run folder as `gwm-gym mbpo` leaves it: run.json and progress.csv, evaluations every eval_every steps."""
    rows = [{**dict.fromkeys(COLUMNS, 0.0), "real_steps": k * config.eval_every, "success_rate": r, "mean_return": g}
            for k, (r, g) in enumerate(zip(success, returns))]
    write_json_atomic(folder / RUN_FILE, flat_record(config), indent=1)
    write_csv(folder / PROGRESS_FILE, rows)
    return folder


@pytest.mark.parametrize(("scores", "expected"), [
    ([0.0, 0.2, 0.6, 1.0], 0.4),                          # 4 seeds: the mean of the middle two
    ([0.9, 0.1, 0.5, 0.3], 0.4),                          # in any order
    ([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0], 0.35),     # 8 seeds: the middle four
    ([0.0, 0.3, 0.9], 0.4),                               # 3 seeds: nothing trimmed, the mean
])
def test_iqm_is_the_mean_of_the_middle_half_of_the_seeds(scores: list[float], expected: float) -> None:
    """The IQM drops the lowest and highest quarter of the seeds and averages the rest."""
    assert iqm(np.array(scores)) == pytest.approx(expected)


def test_the_interval_holds_the_iqm_shrinks_with_more_or_identical_seeds_and_repeats_for_a_seed() -> None:
    """Per step the interval contains the IQM within the seeds' range; two seeds 0 and 1 give [0, 1]; identical seeds
    give a point; the same scores repeated over 4x the seeds give a narrower interval; one seed gives none."""
    scores = np.array([[0.0, 0.1, 0.5], [0.2, 0.4, 0.6], [0.6, 0.5, 0.9], [1.0, 0.8, 0.95], [0.4, 0.3, 0.8]])
    point, low, high = iqm_interval(scores)
    np.testing.assert_allclose(point, [0.4, 0.4, 0.7667], atol=1e-4)
    assert (scores.min(0) <= low).all() and (low <= point).all() and (point <= high).all() and \
        (high <= scores.max(0)).all() and (low < high).all()
    np.testing.assert_equal(iqm_interval(scores), (point, low, high))  # the same seed resamples alike
    _, low2, high2 = iqm_interval(np.array([[0.0], [1.0]]))  # resampled IQMs 0, 0.5, 0.5, 1
    assert (low2[0], high2[0]) == (0.0, 1.0)
    same = iqm_interval(np.full((4, 2), 0.55))
    np.testing.assert_array_equal(same, np.full((3, 2), 0.55))
    _, wide_low, wide_high = iqm_interval(np.tile(scores, (4, 1)))
    assert (wide_high - wide_low < high - low).all()
    _, one_low, one_high = iqm_interval(scores[:1])
    assert np.isnan(one_low).all() and np.isnan(one_high).all()


@pytest.mark.parametrize(("success", "expected"), [
    ([0.0, 0.9, 0.3, 0.85, 0.4, 0.6], None),           # touches 0.8 twice, never holds it
    ([0.2, 0.8, 0.5, 0.8, 0.85, 0.9, 0.7], 3000),      # holds it from 3000 for 3 evaluations
    ([0.0, 0.8, 0.8, 0.8], 1000),                      # at the level counts
    ([(0.75 + 0.85) / 2] * 3, 0),                      # an IQM a rounding error off the level counts
    ([0.0, 0.3, 0.9, 1.0], None),                      # met only in the last two evaluations
    ([0.9, 0.9], None),                                # shorter than the hold
])
def test_a_level_counts_as_reached_only_where_it_holds_for_three_evaluations(
        success: list[float], expected: int | None) -> None:
    """steps_to gives the first evaluation from which the curve stays at or above the level for 3 evaluations."""
    assert steps_to(np.arange(len(success)) * 1000, np.array(success), 0.8) == expected


def test_bands_align_a_groups_runs_on_their_common_steps_and_resample_each_group_alike() -> None:
    """Seeds of one label of different lengths meet on the steps all of them evaluated; each label is its own band,
    and a band's interval does not change with the other runs drawn beside it."""
    mbpo = [curve("mbpo-pretrained", 0, [0.0, 0.2, 0.9, 1.0]), curve("mbpo-pretrained", 1, [0.1, 0.4, 0.8]),
            curve("mbpo-pretrained", 2, [0.0, 0.6, 0.7, 0.8, 0.9]), curve("mbpo-pretrained", 3, [0.3, 0.8, 1.0])]
    sac = [curve("sac", 0, [0.0, 0.1]), curve("sac", 1, [0.0, 0.3])]
    both = bands(mbpo + sac)
    band = both["mbpo-pretrained"]
    assert band.seeds == [0, 1, 2, 3] and list(band.steps) == [0, 1000, 2000]
    np.testing.assert_allclose(band.iqm, [0.05, 0.5, 0.85])
    np.testing.assert_array_equal(band.scores[:, 1], [0.2, 0.4, 0.6, 0.8])
    np.testing.assert_allclose(both["sac"].iqm, [0.0, 0.2])
    alone = bands(mbpo)["mbpo-pretrained"]
    np.testing.assert_array_equal((alone.low, alone.high), (band.low, band.high))


def test_the_summary_reports_iqms_with_intervals_and_the_held_steps_in_its_table() -> None:
    """Per label: the final and recent IQM with their intervals (none for one seed), the IQM return, and the steps
    from which the IQM holds 50 % and 80 %, where single seeds only touched 80 % earlier."""
    curves = [curve("mbpo-pretrained", 0, [0.0, 0.9, 0.5, 0.8, 0.9, 1.0], returns=[1, 2, 3, 4, 5, 6]),
              curve("mbpo-pretrained", 1, [0.0, 0.3, 0.6, 0.8, 0.8, 0.9], returns=[1, 2, 3, 4, 5, 8]),
              curve("mbpo-pretrained", 2, [0.1, 0.2, 0.6, 0.9, 1.0, 1.0], returns=[1, 2, 3, 4, 5, 10]),
              curve("mbpo-pretrained", 3, [0.0, 0.5, 0.3, 0.7, 0.8, 0.9, 0.0], returns=[1, 2, 3, 4, 5, 12, 0]),
              curve("sac", 0, [0.0, 0.5, 0.55, 0.6], returns=[0, 1, 2, 3])]
    table = summary(curves)
    row = table["mbpo-pretrained"]
    assert row["seeds"] == [0, 1, 2, 3] and row["last_step"] == [5000, 5000, 5000, 6000]
    assert row["best_success"] == [(1.0, 5000), (0.9, 5000), (1.0, 4000), (0.9, 5000)]
    # the IQMs per common step: 0, 0.4, 0.55, 0.8, 0.85, 0.95
    assert row["steps_to_50"] == 2000 and row["steps_to_80"] == 3000
    assert row["final"]["step"] == 5000 and row["final"]["iqm"] == pytest.approx(0.95)
    assert row["final"]["low"] <= 0.95 <= row["final"]["high"]
    # each seed's mean over the last 5 common steps: 0.82, 0.68, 0.74, 0.64 -> the middle two
    assert row["recent"]["iqm"] == pytest.approx(0.71)
    assert row["recent_return"] == pytest.approx(4.6)  # each seed's mean return there: 4, 4.4, 4.8, 5.2
    sac = table["sac"]
    assert sac["final"] == {"step": 3000, "iqm": 0.6, "low": None, "high": None}
    assert sac["steps_to_50"] == 1000 and sac["steps_to_80"] is None
    lines = format_summary(table).splitlines()
    assert lines[0].startswith("| run | seeds | real steps | final IQM [95 % CI] (at) |") and len(lines) == 4
    final, recent = row["final"], row["recent"]
    assert lines[2] == (f"| mbpo-pretrained | 4 | 5000, 5000, 5000, 6000 | 0.95 [{final['low']:.2f}, "
                        f"{final['high']:.2f}] (5000) | 0.71 [{recent['low']:.2f}, {recent['high']:.2f}] | "
                        "1.00 (5000), 0.90 (5000), 1.00 (4000), 0.90 (5000) | 5 | 2000 | 3000 |")
    assert lines[3] == "| sac | 1 | 3000 | 0.60 (3000) | 0.41 | 0.60 (3000) | 2 | 1000 | never |"


def test_a_common_budget_drops_the_later_evaluations() -> None:
    """cut_curves keeps the evaluations and rows up to the budget and refuses a curve with none by then."""
    early = cut_curves([curve("sac", 0, [0.0, 0.5, 0.9, 1.0], returns=[0, 1, 2, 3])], 1000)[0]
    assert list(early.steps) == [0, 1000] and len(early.rows) == 2
    assert summary([early])["sac"]["best_success"] == [(0.5, 1000)]
    with pytest.raises(ValueError, match="no evaluation by -1 real steps"):
        cut_curves([early], -1)


def test_curves_group_runs_by_the_settings_that_set_them_apart() -> None:
    """Runs of one method that differ in a setting are separate lines, labelled with their non-default values;
    seeds, lengths and output folders never split a group; several tasks are labelled with their task."""
    def labelled(method: str, seed: int, task: str = "button-press-topdown-v3", **settings) -> Curve:
        flat = {"task": task, "seed": seed, "out": f"runs/{seed}", "total_steps": 1000 * (seed + 1),
                "real_ratio": 0.5, "model_update.lr": 1e-4, **settings}
        return Curve(method, seed, task, np.array([0, 1000]), np.array([0.0, 0.1 * seed]), [], flat)

    curves = label_curves([labelled("mbpo-pretrained", 0), labelled("mbpo-pretrained", 1),
                           labelled("mbpo-pretrained", 0, real_ratio=0.8),
                           labelled("mbpo-pretrained", 1, real_ratio=0.8),
                           labelled("mbpo-pretrained", 2, **{"model_update.lr": 1e-5}), labelled("sac", 0),
                           labelled("sac", 1)])
    assert [c.label for c in curves] == ["mbpo-pretrained"] * 2 + ["mbpo-pretrained, real_ratio 0.8"] * 2 + [
        "mbpo-pretrained, model_update.lr 1e-05", "sac", "sac"]
    table = summary(curves)
    assert table["mbpo-pretrained, real_ratio 0.8"]["seeds"] == [0, 1] and table["sac"]["seeds"] == [0, 1]
    assert table["mbpo-pretrained"]["final"]["iqm"] == pytest.approx(0.05)
    tasks = label_curves([labelled("sac", 0), labelled("sac", 0, task="door-lock-v3")])
    assert [c.label for c in tasks] == ["button-press-topdown-v3, sac", "door-lock-v3, sac"]


def test_the_cli_redraws_landed_runs_and_writes_the_pictures_data_beside_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`gwm-gym curves` over run folders landed under docs/results writes the PNG, a CSV of IQM and interval per
    step and a JSON of the table, and prints the table; the notebook's calls draw the same picture's data."""
    landed = tmp_path / "docs" / "results" / "2025-01-01-tiny"
    success = {0: [0.0, 0.8, 0.9, 0.85], 1: [0.0, 0.6, 0.8, 0.9], 2: [0.1, 0.9, 0.8, 0.8]}
    for seed, rates in success.items():
        write_run(landed / f"sac-s{seed}", MBPOConfig(task="reach-v3", seed=seed, imagination=False, total_steps=3000),
                  rates, [10.0 * seed] * 4)
    out = landed / "curves.png"
    main(["curves", "--runs", *(str(landed / f"sac-s{s}") for s in success), "--out", str(out)])
    printed = capsys.readouterr().out
    assert "| sac | 3 | 3000 |" in printed and printed.rstrip().endswith("(curves.csv, curves.json)")
    assert iio.imread(out).ndim == 3
    rows = list(csv.DictReader(out.with_suffix(".csv").open()))
    assert [(r["label"], r["seeds"], r["real_steps"]) for r in rows] == [("sac", "3", str(k * 1000)) for k in range(4)]
    np.testing.assert_allclose([float(r["iqm"]) for r in rows], [1 / 30, 23 / 30, 25 / 30, 2.55 / 3])
    assert all(float(r["low"]) <= float(r["iqm"]) <= float(r["high"]) for r in rows)
    table = json.loads(out.with_suffix(".json").read_text())
    assert table["sac"]["steps_to_80"] is None and table["sac"]["steps_to_50"] == 1000  # the IQM at 1000 is 0.77
    assert table["sac"]["recent_return"] == pytest.approx(10.0)
    # the notebook's cell: load, plot, summarise
    curves = [load_curve(landed / f"sac-s{s}") for s in success]
    assert plot_curves(curves, tmp_path / "nb.png", title="reach-v3, tiny settings") == tmp_path / "nb.png"
    assert (tmp_path / "nb.csv").read_text() == out.with_suffix(".csv").read_text()
    assert format_summary(summary(curves)).splitlines()[2].startswith("| sac | 3 | 3000 |")
