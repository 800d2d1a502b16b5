"""Behaviour episodes: the simulator's states, actions, rewards and successes of one episode (and, where the
episode was captured, its frames' latents and policy-camera images), and their files.

Dimensions: T agent steps, A action dims, S state dims, D layout dims, M tokens, C latent channels, H x W the
policy camera.

They are what a state dream learns from: ``gwm-gym train``'s state episodes (drawn afresh by each run) and the
real episodes of a model-based run (``gwm-gym mbpo``), which it writes one by one for ``gwm-gym finetune`` to read,
as ``<root>/<task>/<index:06d>.npz`` (written atomically; arrays ``obs`` [T + 1, S] float64, ``action`` [T, A]
float32, ``reward`` [T] float32, ``success`` [T] bool, ``behaviour`` [T] int8, ``layout`` [D] float64, where the
family has one ``target`` [T + 1, 3] float64 (the hand's target, :class:`~gwm_gym.capture.HandTarget`), and ``meta``,
JSON of ``format_version``, ``task``, ``index``, ``seed`` and ``steps``; a captured episode adds :data:`FRAME_KEYS`:
``latents`` [T + 1, M, C] float32, ``anchors`` [M, 3] float32 and ``rgb`` [T + 1, H, W, 3] uint8).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gwm_gym.data.episode import read_arrays, write_arrays

RUN_FORMAT_VERSION = 1
RUN_KEYS = ("obs", "action", "reward", "success", "behaviour", "layout")
OPTIONAL_KEYS = ("target",)
"""arrays a run file holds where the run has them"""
FRAME_KEYS = ("latents", "anchors", "rgb")
"""the arrays of a captured episode (all or none)"""


@dataclass
class BehaviourRun:
    """One episode as the simulator's states (T agent steps, A action dims), and its frames where it was captured.

    Attributes:
        seed: the task's reset seed. layout: the layout vector after the reset.
        obs: ``[T + 1, S]`` float64 flat states (MetaWorld's: S = 39). action: ``[T, A]`` float32.
        reward: ``[T]`` float32. success: ``[T]`` bool. behaviour: ``[T]`` int8 who acted
            (:class:`~gwm_gym.data.episode.Behaviour`).
        latents: ``[T + 1, M, C]`` float32 normalised latents of every frame, encoded with ``anchors``
            ``[M, 3]``, the episode's token anchors; rgb: ``[T + 1, H, W, 3]`` uint8 policy-camera frames. All
            three or none (None: a capture-free episode).
        target: ``[T + 1, 3]`` float64 the hand's target at each frame (:class:`~gwm_gym.capture.HandTarget`),
            None for a family without one (or a run recorded before it was kept).

    Raises:
        ValueError: the arrays do not fit each other (the message names the first that does not).
    """

    seed: int
    layout: np.ndarray
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    success: np.ndarray
    behaviour: np.ndarray
    latents: np.ndarray | None = None
    anchors: np.ndarray | None = None
    rgb: np.ndarray | None = None
    target: np.ndarray | None = None

    def __post_init__(self) -> None:
        T = self.action.shape[0]
        S = self.obs.shape[-1] if self.obs.ndim == 2 else 0
        expected = {"obs": (T + 1, max(S, 1)), "reward": (T,), "success": (T,), "behaviour": (T,)}
        if self.target is not None:
            expected["target"] = (T + 1, 3)
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"BehaviourRun.{name} must have shape {shape} for {T} actions, got "
                                 f"{getattr(self, name).shape}")
        if T < 1 or self.action.ndim != 2:
            raise ValueError(f"BehaviourRun.action must be [T >= 1, A], got {self.action.shape}")
        given = [name for name in FRAME_KEYS if getattr(self, name) is not None]
        if given and len(given) < len(FRAME_KEYS):
            raise ValueError(f"BehaviourRun frames need all of {FRAME_KEYS}, got only {tuple(given)}")
        if given:
            M = self.anchors.shape[0]
            if self.anchors.shape != (M, 3) or self.latents.ndim != 3 or self.latents.shape[:2] != (T + 1, M):
                raise ValueError(f"BehaviourRun.latents must be [T + 1, M, C] and anchors [M, 3] for {T} actions, "
                                 f"got {self.latents.shape} and {self.anchors.shape}")
            if self.rgb.ndim != 4 or self.rgb.shape[0] != T + 1 or self.rgb.shape[-1] != 3:
                raise ValueError(f"BehaviourRun.rgb must be [T + 1, H, W, 3] for {T} actions, got {self.rgb.shape}")

    @property
    def captured(self) -> bool:
        """Whether the run holds its frames."""
        return self.latents is not None


def run_path(root: str | Path, task: str, index: int) -> Path:
    """The file of run ``index`` of ``task`` under ``root``."""
    return Path(root) / task / f"{index:06d}.npz"


def save_run(root: str | Path, task: str, index: int, run: BehaviourRun) -> Path:
    """Write ``run`` as run ``index`` of ``task`` under ``root`` (atomically; an existing file is replaced)."""
    path = run_path(root, task, index)
    meta = {"format_version": RUN_FORMAT_VERSION, "task": task, "index": index, "seed": int(run.seed),
            "steps": int(run.action.shape[0])}
    arrays = {"obs": run.obs.astype(np.float64), "action": run.action.astype(np.float32),
              "reward": run.reward.astype(np.float32), "success": run.success.astype(bool),
              "behaviour": run.behaviour.astype(np.int8), "layout": np.asarray(run.layout, np.float64)}
    if run.captured:
        arrays.update(latents=run.latents.astype(np.float32), anchors=run.anchors.astype(np.float32),
                      rgb=run.rgb.astype(np.uint8))
    if run.target is not None:
        arrays["target"] = run.target.astype(np.float64)
    write_arrays(path, {**arrays, "meta": np.array(json.dumps(meta, sort_keys=True))})
    return path


def load_run(path: str | Path) -> BehaviourRun:
    """Read one run file.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is corrupt, of another format version, or its arrays do not fit (names the file).
    """
    arrays = read_arrays(path)
    try:
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("format_version") != RUN_FORMAT_VERSION:
            raise ValueError(f"format version {meta.get('format_version')}; this gwm_gym reads {RUN_FORMAT_VERSION}")
        return BehaviourRun(seed=int(meta["seed"]), **{k: arrays[k] for k in (*RUN_KEYS, *FRAME_KEYS, *OPTIONAL_KEYS)
                                                         if k in arrays})
    except (json.JSONDecodeError, AttributeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"run file {path} is corrupt or unreadable: {exc}") from exc


def load_runs(root: str | Path, task: str) -> list[tuple[int, BehaviourRun]]:
    """``(index, run)`` of every run of ``task`` under ``root``, in index order.

    Raises:
        FileNotFoundError: ``root`` holds no runs of ``task``.
        ValueError: a file is corrupt (see :func:`load_run`).
    """
    paths = sorted(p for p in (Path(root) / task).glob("*.npz") if p.stem.isdigit())
    if not paths:
        raise FileNotFoundError(f"{root} holds no runs of {task} (no {Path(root) / task}/*.npz)")
    return [(int(p.stem), load_run(p)) for p in paths]
