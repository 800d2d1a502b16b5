"""Benchmark: behaviour-cloning success per cell of tasks x demonstrations x seeds x encoders x heads, one
:func:`~gwm_gym.agents.bc.bc` run (``gwm-gym bc``) per cell; resumable.

    python bench/bc.py --tasks reach-v3 --demos 10 --seeds 1 --encoders gwm     # one cell
    python bench/bc.py                                                            # the whole grid
    python bench/bc.py --done-only --out runs/bench/bc                            # table and picture of what ran
    python bench/bc.py --from-table docs/results/<page>/table.csv                 # redraw a landed picture

A cell runs into ``<out>/<task>/<encoder>-<head>/demos<N>-seed<k>/`` and is skipped when its ``results.json`` is
there. The cells of one task and seed share one dataset, ``<out>/<task>/demos-seed<k>``: a cell of N demonstrations
uses its episodes 0 .. N - 1, so the 10-demonstration cell's demonstrations are the first of the 50's. Transformer
cells read ``history`` steps, MLP cells the current one. At the end ``<out>/table.csv`` holds one row per cell
(success, return, the random policy's on the same layouts, the fit, seconds per part) and ``<out>/success.png``
plots it: success against demonstrations, one panel per task, a line per encoder and head (the mean over seeds,
each seed a dot), the random policy dashed.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import matplotlib
import numpy as np
import torch
import tyro

from gwm_gym.agents.bc import RESULTS_FILE, BCConfig, bc

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after the headless backend is chosen

COLUMNS = ("task", "encoder", "head", "demos", "seed", "success_rate", "mean_return", "random_success_rate",
           "random_mean_return", "train_mse", "mean_action_mse", "collect_s", "encode_s", "train_s", "eval_s",
           "random_s", "total_s")


@dataclass
class Args:
    tasks: tuple[str, ...] = ("reach-v3", "button-press-topdown-v3")
    """MetaWorld tasks with a model"""
    demos: tuple[int, ...] = (10, 25, 50)
    """demonstrations per cell"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds (the demonstrations' layouts, the held-out layouts, the training)"""
    encoders: tuple[str, ...] = ("gwm", "vae", "cnn")
    """encoders"""
    heads: tuple[str, ...] = ("mlp",)
    """policy heads ("mlp", "transformer")"""
    transformer_history: int = 4
    """H of the transformer cells"""
    bc: BCConfig = field(default_factory=lambda: BCConfig(progress=False))
    """what every cell shares (its task, demos, seed, encoder, head, out and data are the cell's)"""
    out: Path = Path("runs/bench/bc")
    """where the cells, the table and the picture go"""
    done_only: bool = False
    """skip the cells without a results.json instead of running them: the table and picture of a partial grid"""
    from_table: Path | None = None
    """run nothing: redraw the picture from this table.csv (e.g. one landed under docs/results/) beside it"""


def cell_config(args: Args, task: str, encoder: str, head: str, demos: int, seed: int) -> BCConfig:
    """The :class:`BCConfig` of one cell."""
    policy = replace(args.bc.policy, head=head, history=args.transformer_history if head == "transformer" else 1)
    return replace(args.bc, task=task, encoder=encoder, demos=demos, seed=seed, policy=policy,
                   out=args.out / task / f"{encoder}-{head}" / f"demos{demos}-seed{seed}",
                   data=args.out / task / f"demos-seed{seed}")


def row(report: dict) -> dict:
    """One table row of a cell's ``results.json``."""
    seconds = report["seconds"]
    return {"task": report["task"], "encoder": report["encoder"], "head": report["head"],
            "demos": report["demos"]["episodes"], "seed": report["config"]["seed"],
            "success_rate": report["policy"]["success_rate"], "mean_return": report["policy"]["mean_return"],
            "random_success_rate": report["random"]["success_rate"],
            "random_mean_return": report["random"]["mean_return"], "train_mse": report["train"]["mse"],
            "mean_action_mse": report["train"]["mean_action_mse"],
            **{f"{part}_s": seconds[part] for part in ("collect", "encode", "train", "eval", "random", "total")}}


def plot(rows: list[dict], path: Path) -> None:
    """Success against demonstrations per task (see the module docstring)."""
    tasks = sorted({r["task"] for r in rows})
    figure, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        mine = [r for r in rows if r["task"] == task]
        for method in sorted({(r["encoder"], r["head"]) for r in mine}):
            cells = [r for r in mine if (r["encoder"], r["head"]) == method]
            demos = sorted({r["demos"] for r in cells})
            mean = [np.mean([r["success_rate"] for r in cells if r["demos"] == n]) for n in demos]
            (line,) = ax.plot(demos, mean, marker="o", label="-".join(method))
            ax.scatter([r["demos"] for r in cells], [r["success_rate"] for r in cells], s=10, alpha=0.4,
                       color=line.get_color())
        demos = sorted({r["demos"] for r in mine})
        ax.plot(demos, [np.mean([r["random_success_rate"] for r in mine if r["demos"] == n]) for n in demos],
                ls="--", marker="x", color="grey", label="random")
        ax.set(title=task, xlabel="demonstrations", ylabel="success rate (held-out layouts)", ylim=(-0.05, 1.05),
               xticks=demos)
        ax.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def read_table(path: Path) -> list[dict]:
    """The rows of a ``table.csv`` this script wrote, numbers as numbers."""
    with path.open(newline="") as f:
        return [{k: v if k in ("task", "encoder", "head") else float(v) for k, v in r.items()}
                for r in csv.DictReader(f)]


def main(args: Args) -> None:
    if args.from_table is not None:
        picture = args.from_table.with_name("success.png")
        plot(read_table(args.from_table), picture)
        print(f"wrote {picture}")
        return
    torch.set_num_threads(args.bc.threads)
    rows = []
    for task in args.tasks:
        for seed in args.seeds:
            for demos in sorted(args.demos):
                for encoder in args.encoders:
                    for head in args.heads:
                        config = cell_config(args, task, encoder, head, demos, seed)
                        results = config.out / RESULTS_FILE
                        if results.is_file():
                            report = json.loads(results.read_text())
                        elif args.done_only:
                            continue
                        else:
                            print(f"cell {config.out}")
                            report = bc(config)
                        rows.append(row(report))
                        print({k: rows[-1][k] for k in COLUMNS[:8]}, "seconds", report["seconds"])
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / "table.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, args.out / "success.png")
    print(f"wrote {args.out / 'table.csv'} and {args.out / 'success.png'}")


if __name__ == "__main__":
    main(tyro.cli(Args))
