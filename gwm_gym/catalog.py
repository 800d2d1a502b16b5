"""The world models on this machine (``gwm-gym models``): those shipped in the package and those fetched into the
local Hugging Face cache, the tasks each covers and the headline figures of its model card.

The figures are read off the card's tables as :mod:`gwm_gym.model_card` writes them, for each task the card has a
section of: the first whole-frame table (the dream's and copy-last's PSNR at h=10), the first moved-region table
(the pixels the real task changed since the start frame, the dream's PSNR there and copy-last's) and the first state
table (the dream's hand error at h=25 and the start state held). A card without a table of a kind gives no figure
of it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import gwm_gym
from gwm_gym.eval_summary import STATE_ROWS
from gwm_gym.hub import CARD_FILE
from gwm_gym.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE, stored_tasks

TITLE = "gwm-gym world model: "
"""how a card's title and its per-task sections begin (``# ...: <task>``, ``## ...: <task>``)"""
FIGURES = {
    ("metric", "gwm", "psnr", "h=10"): "whole_psnr_h10",
    ("metric", "copy_last", "psnr", "h=10"): "copy_last_whole_psnr_h10",
    ("moved region", "gwm", "psnr (dB)", "h=10"): "moved_psnr_h10",
    ("moved region", "copy_last", "psnr (dB)", "h=10"): "copy_last_moved_psnr_h10",
    ("moved-region PSNR (dB)", "gwm", "psnr", "h=10"): "moved_psnr_h10",  # cards written before the stale share
    ("moved-region PSNR (dB)", "copy_last", "psnr", "h=10"): "copy_last_moved_psnr_h10",
    ("error (cm)", STATE_ROWS["gwm"], "hand", "h=25"): "hand_cm_h25",
    ("error (cm)", STATE_ROWS["constant"], "hand", "h=25"): "constant_hand_cm_h25",
}
"""(table kind: the header's second cell, the row's method and metric, the column) -> figure name"""


@dataclass
class ModelsArgs:
    """List the world models on this machine (shipped, and fetched into the hub cache), the tasks each covers and
    the headline figures of its model card."""

    json: bool = False
    """print the entries as JSON instead of a table"""


@dataclass(frozen=True)
class ModelEntry:
    """One model on this machine.

    Attributes:
        name: what :func:`gwm_gym.load` and ``gym.make(..., model=)`` take: a shipped name, or ``org/name@commit``.
        source: ``"shipped"`` or ``"hub cache"``.
        path: its checkpoint directory.
        tasks: the tasks it covers.
        size_mb: its weights file, MiB.
        figures: per task, the card's headline figures (:data:`FIGURES`' names); empty without a card.
    """

    name: str
    source: str
    path: Path
    tasks: tuple[str, ...]
    size_mb: float
    figures: dict[str, dict[str, float]] = field(default_factory=dict)


def card_figures(card: str) -> dict[str, dict[str, float]]:
    """The headline figures of a model card's markdown, per task section (see the module docstring)."""
    figures: dict[str, dict[str, float]] = {}
    task, header, seen = None, None, set()
    for line in card.splitlines():
        if not line.startswith("|"):
            if header is not None:  # a table ended: later ones of its kind in this section are not headlines
                seen.add(header[1])
            header = None
            heading = line.lstrip("#").strip()
            if line.startswith("#") and heading.startswith(TITLE):
                task, seen = heading[len(TITLE):], set()
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells
            continue
        if task is None or len(cells) != len(header) or header[1] in seen:
            continue
        for column, value in zip(header[2:], cells[2:]):
            name = FIGURES.get((header[1], cells[0], cells[1], column))
            if name is not None and value != "-":  # "-": none measured at that horizon
                figures.setdefault(task, {})[name] = float(value)
    return figures


def entry(name: str, source: str, path: Path) -> ModelEntry | None:
    """The entry of a checkpoint directory, or None where it holds no gwm-gym checkpoint."""
    try:
        meta = json.loads((path / CONFIG_FILE).read_text())
        tasks = tuple(stored_tasks(meta["config"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    card = path / CARD_FILE
    weights = path / WEIGHTS_FILE
    return ModelEntry(name, source, path, tasks, weights.stat().st_size / 2**20 if weights.is_file() else 0.0,
                      card_figures(card.read_text()) if card.is_file() else {})


def cached_models(cache_dir: str | Path | None = None) -> list[ModelEntry]:
    """The gwm-gym checkpoints in the Hugging Face cache (default ``HF_HUB_CACHE``), one per cached revision,
    named ``org/name@commit``; none where there is no cache."""
    from huggingface_hub import constants, scan_cache_dir
    from huggingface_hub.errors import CacheNotFound

    try:  # the cache snapshot_download fills (the one gwm_gym.load reads hub ids from)
        info = scan_cache_dir(cache_dir or constants.HF_HUB_CACHE)
    except CacheNotFound:
        return []
    found = []
    for repo in sorted(info.repos, key=lambda r: r.repo_id):
        if repo.repo_type != "model":
            continue
        for revision in sorted(repo.revisions, key=lambda r: r.commit_hash):
            model = entry(f"{repo.repo_id}@{revision.commit_hash}", "hub cache", Path(revision.snapshot_path))
            if model is not None:
                found.append(model)
    return found


def catalog(cache_dir: str | Path | None = None) -> list[ModelEntry]:
    """Every model on this machine: the shipped ones by name, then the cached ones (a cached repository that holds no
    gwm-gym checkpoint is left out).

    Raises:
        ValueError: a shipped checkpoint whose config is not a gwm-gym checkpoint's (named).
    """
    shipped = []
    for name in gwm_gym.available_models():
        model = entry(name, "shipped", gwm_gym.CHECKPOINTS / name)
        if model is None:
            raise ValueError(f"shipped checkpoint config {gwm_gym.CHECKPOINTS / name / CONFIG_FILE} is not a gwm-gym "
                             "checkpoint's")
        shipped.append(model)
    return shipped + cached_models(cache_dir)


def format_catalog(models: list[ModelEntry]) -> str:
    """A markdown table of ``models``, one row per model and task, with its headline figures."""
    lines = ["| model | source | MiB | task | whole frame h=10 dB (copy-last) | moved region h=10 dB (copy-last) | "
             "hand h=25 cm (start held) |", "|---|---|---|---|---|---|---|"]

    def pair(figures: dict[str, float], key: str, baseline: str) -> str:
        if key not in figures:
            return "-"
        return f"{figures[key]:.2f}" + (f" ({figures[baseline]:.2f})" if baseline in figures else "")

    for model in models:
        for task in model.tasks:
            f = model.figures.get(task, {})
            lines.append(f"| {model.name} | {model.source} | {model.size_mb:.1f} | {task} | "
                         f"{pair(f, 'whole_psnr_h10', 'copy_last_whole_psnr_h10')} | "
                         f"{pair(f, 'moved_psnr_h10', 'copy_last_moved_psnr_h10')} | "
                         f"{pair(f, 'hand_cm_h25', 'constant_hand_cm_h25')} |")
    return "\n".join(lines)
