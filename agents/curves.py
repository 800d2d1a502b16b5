"""Success curves of model-based and model-free runs: the ``progress.csv`` of many ``gwm-gym mbpo`` runs grouped
by method and by the settings that tell the runs apart, drawn with their spread over seeds, and the real steps
each run needs to reach a success rate.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gwm_gym.agents.mbpo import PROGRESS_FILE, RUN_FILE, MBPOConfig
from gwm_gym.atomic import write_atomic

LEVELS = (0.5, 0.8)
"""the success rates whose first real step the summary reports"""
RECENT = 5
"""evaluations the summary's recent success is averaged over (one evaluation of 20 episodes is noisy)"""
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
    defaults, tasks = _flat(asdict(MBPOConfig())), dict.fromkeys(c.task for c in curves)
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


def steps_to(curve: Curve, level: float) -> int | None:
    """The first evaluated real step at which ``curve``'s success rate reaches ``level`` (None: never)."""
    hit = np.flatnonzero(curve.success >= level)
    return int(curve.steps[hit[0]]) if hit.size else None


def summary(curves: Sequence[Curve]) -> dict[str, dict[str, Any]]:
    """Per label (a method, with the settings that set its runs apart): its seeds, each seed's last evaluated step
    and best success with its step, the final success, the recent success and return (of the last :data:`RECENT`
    evaluations), each averaged over the seeds, and per level the real steps each seed needed (None where it never
    got there)."""
    out: dict[str, dict[str, Any]] = {}
    for label in dict.fromkeys(c.label for c in curves):
        group = [c for c in curves if c.label == label]
        best = [int(np.argmax(c.success)) for c in group]  # the first of equal bests
        out[label] = {"seeds": [c.seed for c in group], "last_step": [int(c.steps[-1]) for c in group],
                       "best_success": [(float(c.success[i]), int(c.steps[i])) for c, i in zip(group, best)],
                       "final_success": float(np.mean([c.success[-1] for c in group])),
                       "recent_success": float(np.mean([c.success[-RECENT:].mean() for c in group])),
                       "recent_return": float(np.mean([np.mean([r["mean_return"] for r in c.rows[-RECENT:]])
                                                       for c in group if c.rows] or [np.nan])),
                       **{f"steps_to_{round(level * 100)}": [steps_to(c, level) for c in group] for level in LEVELS}}
    return out


def format_summary(table: dict[str, dict[str, Any]]) -> str:
    """The summary as a Markdown table (per-seed entries in seed order, comma separated; one real-step count
    where every seed ran as far)."""
    levels = [f"steps_to_{round(level * 100)}" for level in LEVELS]
    lines = [f"| run | seeds | real steps | best success (at) | final success | mean of the last {RECENT} | "
             f"mean return, last {RECENT} | " + " | ".join(f"real steps to {round(level * 100)} %" for level in LEVELS)
             + " |", "|" + "---|" * (7 + len(LEVELS))]
    for label, row in table.items():
        reached = [", ".join("never" if s is None else str(s) for s in row[k]) for k in levels]
        ran = ", ".join(str(s) for s in row["last_step"]) if len(set(row["last_step"])) > 1 else \
            str(row["last_step"][0])
        best = ", ".join(f"{rate:.2f} ({step})" for rate, step in row["best_success"])
        lines.append(f"| {label} | {len(row['seeds'])} | {ran} | {best} | {row['final_success']:.2f} | "
                     f"{row['recent_success']:.2f} | {row['recent_return']:.0f} | " + " | ".join(reached) + " |")
    return "\n".join(lines)


def plot_curves(curves: Sequence[Curve], path: str | Path, title: str | None = None) -> Path:
    """Success against real steps, one line per label (the mean over its seeds, on the steps all of them
    reached) with the band between its lowest and highest seed; written atomically to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for label in dict.fromkeys(c.label for c in curves):
        group = [c for c in curves if c.label == label]
        length = min(len(c.steps) for c in group)
        steps, success = group[0].steps[:length], np.stack([c.success[:length] for c in group])
        line, = axis.plot(steps, success.mean(0), label=f"{label} ({len(group)} seed{'s' * (len(group) > 1)})")
        if len(group) > 1:
            axis.fill_between(steps, success.min(0), success.max(0), color=line.get_color(), alpha=0.2)
    axis.set_xlabel("real environment steps")
    axis.set_ylabel("success rate (held-out layouts)")
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3)
    axis.legend(loc="best")
    axis.set_title(title or ", ".join(dict.fromkeys(c.task for c in curves)))
    figure.tight_layout()
    write_atomic(path, lambda f: figure.savefig(f, format="png", dpi=120))
    plt.close(figure)
    return Path(path)


@dataclass
class CurvesArgs:
    """Draw the success curves of mbpo runs (one line per method and settings, spread over seeds) and print their
    table."""

    runs: tuple[Path, ...] = ()
    """mbpo run directories"""
    out: Path = Path("runs/mbpo/curves.png")
    """the picture"""
    title: str | None = None
    """the picture's title; default the tasks"""
    until: int | None = None
    """only the evaluations up to this many real steps (runs of different lengths compared at one budget)"""


def run(args: CurvesArgs) -> dict[str, dict[str, Any]]:
    """The ``curves`` subcommand: plot, print the table; returns the summary."""
    if not args.runs:
        raise ValueError("give the run directories: --runs runs/mbpo/<run> ...")
    curves = label_curves([load_curve(r) for r in args.runs])
    if args.until is not None:
        curves = cut_curves(curves, args.until)
    plot_curves(curves, args.out, args.title)
    table = summary(curves)
    print(format_summary(table))
    print(f"wrote {args.out}")
    return table
