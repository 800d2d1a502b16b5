"""Success curves of model-based and model-free runs: the ``progress.csv`` of many ``gwm-gym mbpo`` runs grouped
by method and by the settings that tell the runs apart, as the interquartile mean (IQM) over seeds per evaluation
with its 95 % bootstrap confidence interval, and the real steps from which the IQM holds a success rate.

The statistics are rliable's (Agarwal et al., 2021, "Deep RL at the Edge of the Statistical Precipice"): the IQM
is ``scipy.stats.trim_mean(scores, 0.25)``, as rliable's ``aggregate_iqm`` computes it (the mean of the middle
half of the seeds; with fewer than 4 seeds nothing is trimmed and it is their mean), and its interval is the
percentile bootstrap over seeds, which is rliable's stratified bootstrap for the runs of one task, here through
``scipy.stats.bootstrap``. rliable itself is not a dependency: 1.2.0 pins ``arch<8``, whose 7.2 fails on import with
pandas 3, and it would bring pandas, statsmodels and seaborn for a trimmed mean and a bootstrap.

T names the evaluations of a curve, S the seeds of a group.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import reduce
from pathlib import Path
from typing import Any

import numpy as np

from gwm_gym.agents.mbpo import MBPOConfig
from gwm_gym.agents.mbpo_evaluation import PROGRESS_FILE
from gwm_gym.agents.mbpo_state import RUN_FILE
from gwm_gym.agents.sac_config import flat_record
from gwm_gym.atomic import write_all_atomic, write_json_atomic

LEVELS = (0.5, 0.8)
"""the success rates whose real steps the summary reports"""
HOLD = 3
"""evaluations running that the IQM must stay at or above a level for the level to count as reached (a noisy curve
touches a level long before it holds it)"""
RECENT = 5
"""evaluations the summary's recent success and return are averaged over (one evaluation of 20 episodes is noisy)"""
CONFIDENCE = 0.95
"""the bootstrap intervals' coverage"""
RESAMPLES = 10_000
"""bootstrap resamples per interval"""
UNLABELLED = ("task", "init", "imagination", "seed", "total_steps", "out", "threads", "device", "progress", "verbose",
              "tensorboard_log")
"""run settings that never name a group: the method and task say the first three, the rest do not change what a
run learns (a longer run is the same run extended)"""


@dataclass
class Curve:
    """One run's evaluations: ``steps`` and ``success`` (rate over its evaluation episodes) per row; ``label``
    names its group (see :func:`label_curves`), ``settings`` are the run's flattened ``run.json``."""

    method: str
    seed: int
    task: str
    steps: np.ndarray
    success: np.ndarray
    rows: list[dict[str, Any]] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    label: str = ""

    def __post_init__(self) -> None:
        self.label = self.label or self.method


def load_curve(run: str | Path) -> Curve:
    """The curve of the run in directory ``run``.

    Raises:
        FileNotFoundError: ``run`` has no ``run.json`` or no ``progress.csv``.
    """
    run = Path(run)
    for name in (RUN_FILE, PROGRESS_FILE):
        if not (run / name).is_file():
            raise FileNotFoundError(f"{run} is not an mbpo run: {name} is missing")
    settings = _flat(json.loads((run / RUN_FILE).read_text()))
    config = MBPOConfig(**{k: settings[k] for k in ("task", "init", "imagination", "seed")})
    rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(io.StringIO((run / PROGRESS_FILE)
                                                                                        .read_text()))]
    return Curve(config.method, config.seed, config.task, np.array([r["real_steps"] for r in rows], np.int64),
                 np.array([r["success_rate"] for r in rows]), rows, settings)


def label_curves(curves: Sequence[Curve]) -> list[Curve]:
    """Label each curve with its method and, where runs of one method and task differ in other settings, its own
    values of those settings where they differ from the defaults (e.g. ``mbpo-pretrained, real_ratio 0.8``), so
    that only runs of the same settings are averaged as seeds of one line; runs of several tasks are also labelled
    with their task."""
    defaults, tasks = _flat(flat_record(MBPOConfig())), dict.fromkeys(c.task for c in curves)
    for curve in curves:
        peers = [c for c in curves if (c.method, c.task) == (curve.method, curve.task)]
        varying = [k for k in curve.settings if k not in UNLABELLED and
                   len({json.dumps(c.settings.get(k)) for c in peers}) > 1]
        own = [f"{k} {curve.settings[k]}" for k in varying if curve.settings[k] != defaults.get(k)]
        curve.label = ", ".join([curve.task] * (len(tasks) > 1) + [curve.method, *own])
    return list(curves)


def _flat(settings: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested settings as one level, ``outer.inner`` keys."""
    out: dict[str, Any] = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def cut_curves(curves: Sequence[Curve], until: int) -> list[Curve]:
    """The curves' evaluations up to ``until`` real steps, so that runs of different lengths compare at one budget.

    Raises:
        ValueError: a curve has no evaluation by then.
    """
    out = []
    for curve in curves:
        keep = curve.steps <= until
        if not keep.any():
            raise ValueError(f"{curve.label} (seed {curve.seed}) has no evaluation by {until} real steps")
        out.append(replace(curve, steps=curve.steps[keep], success=curve.success[keep],
                           rows=[r for r in curve.rows if r["real_steps"] <= until]))
    return out


def steps_to(steps: np.ndarray, success: np.ndarray, level: float, hold: int = HOLD) -> int | None:
    """The first of ``steps`` [T] from which ``success`` [T] stays at or above ``level`` for ``hold`` evaluations
    running (None: nowhere in the curve, a level first met in its last ``hold - 1`` evaluations included)."""
    if len(success) < hold:
        return None
    # an IQM of rates k/20 may land a rounding error below the level it equals
    above = (success >= level) | np.isclose(success, level)
    held = np.flatnonzero(np.lib.stride_tricks.sliding_window_view(above, hold).all(axis=1))
    return int(steps[held[0]]) if held.size else None


def iqm(scores: np.ndarray, axis: int = 0) -> np.ndarray:
    """The interquartile mean of ``scores`` along ``axis``: the mean of its middle half (rliable's
    ``aggregate_iqm``)."""
    from scipy import stats

    return stats.trim_mean(scores, 0.25, axis=axis)


def iqm_interval(scores: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The IQM over seeds of ``scores`` [S, T] and its :data:`CONFIDENCE` percentile bootstrap interval over seeds
    (resampled by a generator of ``seed``).

    Returns:
        ``(iqm, low, high)``, each [T]; ``low`` and ``high`` are NaN for one seed (no spread to resample).
    """
    from scipy import stats

    point = iqm(scores)
    if len(scores) < 2:
        return point, np.full_like(point, np.nan), np.full_like(point, np.nan)
    interval = stats.bootstrap((scores,), iqm, n_resamples=RESAMPLES, batch=1000, axis=0, confidence_level=CONFIDENCE,
                               method="percentile", rng=np.random.default_rng(seed)).confidence_interval
    return point, interval.low, interval.high


@dataclass
class Band:
    """One group's IQM success over its seeds at every evaluation step all of them reached, with its interval."""

    label: str
    seeds: list[int]
    steps: np.ndarray  # [T] real steps
    scores: np.ndarray  # [S, T] each seed's success rate at those steps
    iqm: np.ndarray  # [T]
    low: np.ndarray  # [T] the interval's bounds, NaN for one seed
    high: np.ndarray  # [T]


def bands(curves: Sequence[Curve], seed: int = 0) -> dict[str, Band]:
    """Per label, the :func:`iqm_interval` of its curves on their common evaluation steps: runs of one label share
    ``eval_every``, so these are their evaluations up to the shortest run. Every group is resampled afresh from
    ``seed``, so its interval does not depend on the other runs drawn with it."""
    out = {}
    for label, group in _groups(curves).items():
        steps = reduce(np.intersect1d, [c.steps for c in group])
        scores = np.stack([c.success[np.isin(c.steps, steps)] for c in group])
        out[label] = Band(label, [c.seed for c in group], steps, scores, *iqm_interval(scores, seed))
    return out


def _groups(curves: Sequence[Curve]) -> dict[str, list[Curve]]:
    """The curves by label, in the order the labels first come."""
    return {label: [c for c in curves if c.label == label] for label in dict.fromkeys(c.label for c in curves)}


def summary(curves: Sequence[Curve], seed: int = 0) -> dict[str, dict[str, Any]]:
    """Per label (a method, with the settings that set its runs apart), on its :func:`bands` steps: its seeds, each
    seed's last evaluated step and best success with its step; the IQM success at the last common step (``final``)
    and the IQM of each seed's mean success over the last :data:`RECENT` common steps (``recent``), each with its
    interval (None for one seed); the IQM of those seeds' mean returns; and per level the first real step from which
    the IQM holds it (:func:`steps_to`; None: never)."""
    out: dict[str, dict[str, Any]] = {}
    groups = _groups(curves)
    for label, band in bands(curves, seed).items():
        group = groups[label]
        best = [int(np.argmax(c.success)) for c in group]  # the first of equal bests
        recent = iqm_interval(band.scores[:, -RECENT:].mean(1, keepdims=True), seed)
        last = set(band.steps[-RECENT:].tolist())
        returns = [np.mean([r["mean_return"] for r in c.rows if r["real_steps"] in last]) for c in group if c.rows]
        out[label] = {"seeds": band.seeds, "last_step": [int(c.steps[-1]) for c in group],
                      "best_success": [(float(c.success[i]), int(c.steps[i])) for c, i in zip(group, best)],
                      "final": {"step": int(band.steps[-1]), **_estimate(band.iqm[-1], band.low[-1], band.high[-1])},
                      "recent": _estimate(*(v[0] for v in recent)),
                      "recent_return": float(iqm(np.array(returns))) if returns else None,
                      **{f"steps_to_{round(level * 100)}": steps_to(band.steps, band.iqm, level) for level in LEVELS}}
    return out


def _estimate(point: float, low: float, high: float) -> dict[str, float | None]:
    """An IQM and its interval as plain floats, None for an interval not defined."""
    return {"iqm": float(point), **{k: None if np.isnan(v) else float(v) for k, v in (("low", low), ("high", high))}}


def format_summary(table: dict[str, dict[str, Any]]) -> str:
    """The summary as a Markdown table: IQMs with their interval in brackets, per-seed entries in seed order, comma
    separated (one real-step count where every seed ran as far)."""
    levels = [f"steps_to_{round(level * 100)}" for level in LEVELS]
    lines = [f"| run | seeds | real steps | final IQM [{CONFIDENCE * 100:.0f} % CI] (at) | IQM of the last {RECENT} "
             f"[CI] | best success per seed (at) | IQM return, last {RECENT} | " + " | ".join(
                 f"real steps to {round(level * 100)} % (IQM held {HOLD} evaluations)" for level in LEVELS) + " |",
             "|" + "---|" * (7 + len(LEVELS))]
    for label, row in table.items():
        ran = ", ".join(str(s) for s in row["last_step"]) if len(set(row["last_step"])) > 1 else \
            str(row["last_step"][0])
        best = ", ".join(f"{rate:.2f} ({step})" for rate, step in row["best_success"])
        final, recent = row["final"], row["recent"]
        ret = "n/a" if row["recent_return"] is None else f"{row['recent_return']:.0f}"
        reached = ["never" if row[k] is None else str(row[k]) for k in levels]
        lines.append(f"| {label} | {len(row['seeds'])} | {ran} | {_interval(final)} ({final['step']}) | "
                     f"{_interval(recent)} | {best} | {ret} | " + " | ".join(reached) + " |")
    return "\n".join(lines)


def _interval(estimate: dict[str, float | None]) -> str:
    """``0.80 [0.70, 0.90]``, or the IQM alone where the interval is not defined."""
    bounds = "" if estimate["low"] is None else f" [{estimate['low']:.2f}, {estimate['high']:.2f}]"
    return f"{estimate['iqm']:.2f}{bounds}"


def plot_curves(curves: Sequence[Curve], path: str | Path, title: str | None = None, seed: int = 0) -> Path:
    """Success against real steps, one line per label (its :func:`bands` IQM over seeds) with its confidence
    interval as a band; written atomically to ``path`` (PNG) together with the picture's data beside it,
    ``path`` with suffix ``.csv`` (columns label, seeds, real_steps, iqm, low, high; low and high empty for one
    seed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    table = io.StringIO()
    writer = csv.writer(table)
    writer.writerow(("label", "seeds", "real_steps", "iqm", "low", "high"))
    for band in bands(curves, seed).values():
        count = len(band.seeds)
        line, = axis.plot(band.steps, band.iqm, label=f"{band.label} ({count} seed{'s' * (count > 1)})")
        if count > 1:
            axis.fill_between(band.steps, band.low, band.high, color=line.get_color(), alpha=0.2)
        writer.writerows((band.label, count, int(step), *("" if np.isnan(v) else float(v) for v in values))
                         for step, *values in zip(band.steps, band.iqm, band.low, band.high))
    axis.set_xlabel("real environment steps")
    axis.set_ylabel(f"success rate, IQM over seeds ({CONFIDENCE * 100:.0f} % CI)")
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3)
    axis.legend(loc="best")
    axis.set_title(title or ", ".join(dict.fromkeys(c.task for c in curves)))
    figure.tight_layout()
    write_all_atomic({path: lambda f: figure.savefig(f, format="png", dpi=120),
                      Path(path).with_suffix(".csv"): lambda f: f.write(table.getvalue().encode())})
    plt.close(figure)
    return Path(path)


@dataclass
class CurvesArgs:
    """Draw the success curves of mbpo runs (one line per method and settings: the IQM over seeds with its 95 %
    bootstrap interval) and print their table."""

    runs: tuple[Path, ...] = ()
    """mbpo run directories (any folder holding run.json and progress.csv, e.g. landed ones under docs/results)"""
    out: Path = Path("runs/mbpo/curves.png")
    """the picture; its data goes beside it with suffix .csv (IQM and interval per step) and .json (the table)"""
    title: str | None = None
    """the picture's title; default the tasks"""
    until: int | None = None
    """only the evaluations up to this many real steps (runs of different lengths compared at one budget)"""
    seed: int = 0
    """seed of the bootstrap's resampling"""


def run(args: CurvesArgs) -> dict[str, dict[str, Any]]:
    """The ``curves`` subcommand: plot, print the table and write it beside the picture; returns the summary."""
    if not args.runs:
        raise ValueError("give the run directories: --runs runs/mbpo/<run> ...")
    curves = label_curves([load_curve(r) for r in args.runs])
    if args.until is not None:
        curves = cut_curves(curves, args.until)
    plot_curves(curves, args.out, args.title, args.seed)
    table = summary(curves, args.seed)
    write_json_atomic(args.out.with_suffix(".json"), table, indent=1)
    print(format_summary(table))
    print(f"wrote {args.out} and its data ({args.out.with_suffix('.csv').name}, {args.out.with_suffix('.json').name})")
    return table
