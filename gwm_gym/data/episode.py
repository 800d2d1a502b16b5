"""Episode files: the on-disk format of one episode, its writer and its readers.

Dimensions: T agent steps, F = T + 1 frames (frame 0 follows the reset, frame t + 1 follows action t),
C cameras, H x W pixels, A action dims, D layout dims.

An episode lives at ``episodes/<task>/<index:06d>.npz`` of its dataset (agent episodes in
``episodes/<task>/agent/``; see :mod:`gwm_gym.data.dataset` for the dataset's layout, manifest and locking).

Arrays in an episode file, format version 1:

============== ================== ========= ==========================================================
key            shape              dtype     meaning
============== ================== ========= ==========================================================
rgb            [F, C, H, W, 3]    uint8     upright colour image of each view
depth          [F, C, H, W]       float32   metric z-depth in metres (background at the far plane)
action         [T, A]             float32   the action applied at step t, already clipped to [-1, 1]
reward         [T]                float32   task reward of step t
success        [T]                bool      ``info["success"]`` after step t
obs            [F, S]             float64   the task's flat state with the goal (MetaWorld: 39 dims)
behaviour      [T]                int8      who chose action t (:class:`Behaviour`)
state.<name>   [F, ...]           as given  one array of ``SimState.to_arrays()`` stacked over frames
meta           []                 str       JSON: format_version, task, index, seed, kind, steps,
                                            layout (D floats), camera (``Camera.to_dict()``)
============== ================== ========= ==========================================================

Depth stays float32: float16 spacing is 0.98 mm between 1 and 2 m, where the table sits from the
cameras, so rounding would reach 0.5 mm, not well under 1 mm. Zip entries carry a fixed timestamp, so an
episode collected twice gives byte-identical files.
"""

from __future__ import annotations

import enum
import hashlib
import io
import json
import re
import zipfile
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gwm_gym.atomic import write_atomic
from gwm_gym.camera import Camera

FORMAT_VERSION = 1
EPISODES_DIR = "episodes"
AGENT_DIR = "agent"
EPISODE_KINDS = ("expert", "random", "agent")
AGENT_INDEX_START = 1_000_000
"""First index of a task's agent episodes; collected episodes stay below it (see the module docstring)."""
STATE_PREFIX = "state."
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
_SHA256 = re.compile("[0-9a-f]{64}")
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError, ValueError)


class Behaviour(enum.IntEnum):
    """Who chose an action: the scripted expert (plus small noise), uniform random, a perturbed expert, or an
    agent (real transitions recorded while an agent trains, see ``gwm_gym.wrappers.RealDreamSwitch``)."""

    EXPERT = 0
    RANDOM = 1
    PERTURBED = 2
    AGENT = 3


def episode_path(task: str, index: int) -> str:
    """Path of an episode file relative to the dataset root (agent episodes in their own directory)."""
    if index >= AGENT_INDEX_START:
        return f"{EPISODES_DIR}/{task}/{AGENT_DIR}/{index:06d}.npz"
    return f"{EPISODES_DIR}/{task}/{index:06d}.npz"


def _check_identity(task: str, index: int, kind: str, what: str) -> None:
    """Raise ValueError unless ``kind`` is known and ``index`` lies in the range of its kind."""
    if kind not in EPISODE_KINDS:
        raise ValueError(f"{what}: kind must be one of {EPISODE_KINDS}, got {kind!r}")
    if index < 0 or (kind == "agent") != (index >= AGENT_INDEX_START):
        raise ValueError(
            f"{what}: index {index} is outside the range of kind {kind!r}; agent episodes take indices "
            f">= {AGENT_INDEX_START}, collected ones 0 .. {AGENT_INDEX_START - 1} (agent episodes recorded by an "
            "older gwm_gym at collected indices must be recorded again)"
        )


@dataclass
class Episode:
    """One recorded episode; see the module docstring for the meaning of each array.

    Attributes:
        task: task name of any family, e.g. ``"reach-v3"``.
        index: episode number within its task, below ``AGENT_INDEX_START`` exactly when ``kind`` is not
            ``"agent"``.
        seed: the seed the task was reset with.
        kind: ``"expert"`` (expert with off-expert segments), ``"random"`` (uniform random actions) or
            ``"agent"`` (a learning agent's episode).
        layout: ``[D]`` float64 task vector (object and goal positions) the task drew.
        camera: the C cameras of every frame.
        rgb: ``[F, C, H, W, 3]`` uint8.
        depth: ``[F, C, H, W]`` float32 metres.
        action: ``[T, A]`` float32 in [-1, 1].
        reward: ``[T]`` float32.
        success: ``[T]`` bool.
        obs: ``[F, S]`` float64, the task's flat state (MetaWorld: S = 39).
        behaviour: ``[T]`` int8 :class:`Behaviour` values.
        state: name -> ``[F, ...]`` simulator state arrays.
    """

    task: str
    index: int
    seed: int
    kind: str
    layout: np.ndarray
    camera: Camera
    rgb: np.ndarray
    depth: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    success: np.ndarray
    obs: np.ndarray
    behaviour: np.ndarray
    state: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        T = self.action.shape[0]
        F = T + 1
        C, H, W = len(self.camera), self.camera.height, self.camera.width
        expected = {
            "rgb": ((F, C, H, W, 3), np.uint8),
            "depth": ((F, C, H, W), np.float32),
            "reward": ((T,), np.float32),
            "success": ((T,), np.bool_),
            "behaviour": ((T,), np.int8),
        }
        for name, (shape, dtype) in expected.items():
            value = getattr(self, name)
            if value.shape != shape or value.dtype != dtype:
                raise ValueError(f"Episode.{name} must be {shape} {np.dtype(dtype)}, got {value.shape} {value.dtype}")
        if self.action.ndim != 2 or self.action.dtype != np.float32:
            raise ValueError(f"Episode.action must be [T, A] float32, got {self.action.shape} {self.action.dtype}")
        if self.obs.ndim != 2 or self.obs.shape[0] != F:
            raise ValueError(f"Episode.obs must be [{F}, obs_dim], got {self.obs.shape}")
        for name, value in self.state.items():
            if value.shape[:1] != (F,):
                raise ValueError(f"Episode.state[{name!r}] must have {F} frames first, got {value.shape}")
        _check_identity(self.task, self.index, self.kind, "Episode.kind")

    @property
    def num_steps(self) -> int:
        """T, the number of actions."""
        return self.action.shape[0]

    @property
    def num_frames(self) -> int:
        """F = T + 1, the number of observations."""
        return self.num_steps + 1

    def meta(self) -> dict[str, Any]:
        """JSON-ready per-episode metadata, stored in the file as ``meta``."""
        return {
            "format_version": FORMAT_VERSION,
            "task": self.task,
            "index": self.index,
            "seed": self.seed,
            "kind": self.kind,
            "steps": self.num_steps,
            "layout": [float(x) for x in self.layout],
            "camera": self.camera.to_dict(),
        }

    def to_arrays(self) -> dict[str, np.ndarray]:
        """All arrays under their file keys (``meta`` as a 0-d string array)."""
        arrays = {name: getattr(self, name) for name in ("rgb", "depth", "action", "reward", "success", "obs")}
        arrays["behaviour"] = self.behaviour
        arrays.update({STATE_PREFIX + name: value for name, value in self.state.items()})
        arrays["meta"] = np.array(json.dumps(self.meta(), sort_keys=True))
        return arrays


@dataclass
class EpisodeRecord:
    """One entry of the manifest's episode list.

    Attributes:
        task: task name.
        index: episode number within its task (agent episodes from ``AGENT_INDEX_START`` up).
        seed: the seed the task was reset with.
        file: episode file path relative to the dataset root: ``episode_path(task, index)``.
        steps: T, the number of actions.
        kind: ``"expert"``, ``"random"`` or ``"agent"``.
        off_expert_steps: how many actions were not the expert's (all of an agent episode's).
        success: whether ``info["success"]`` was true at any step.
        sha256: hex SHA-256 of the file's bytes as written; None in manifests written before checksums (the
            next :func:`gwm_gym.data.collect` records it).

    Raises:
        ValueError: the kind is unknown or its index out of its range, ``file`` is not the format's path
            (such as ``../outside.npz`` or an absolute path: a manifest never points outside its dataset), or
            ``sha256`` is not 64 lowercase hex digits.
    """

    task: str
    index: int
    seed: int
    file: str
    steps: int
    kind: str
    off_expert_steps: int
    success: bool
    sha256: str | None = None

    def __post_init__(self) -> None:
        what = f"manifest entry of {self.task} episode {self.index}"
        _check_identity(self.task, self.index, self.kind, what)
        if self.file != episode_path(self.task, self.index):
            raise ValueError(
                f"{what}: file {self.file!r} is not {episode_path(self.task, self.index)!r}; refusing a path that "
                "may lead outside the dataset"
            )
        if self.sha256 is not None and not (isinstance(self.sha256, str) and _SHA256.fullmatch(self.sha256)):
            raise ValueError(f"{what}: sha256 must be 64 lowercase hex digits or null, got {self.sha256!r}")

    @classmethod
    def of(cls, episode: Episode, sha256: str | None = None) -> EpisodeRecord:
        """The record of ``episode``, whose file has the checksum ``sha256`` (see :func:`file_sha256`)."""
        return cls(
            task=episode.task,
            index=episode.index,
            seed=episode.seed,
            file=episode_path(episode.task, episode.index),
            steps=episode.num_steps,
            kind=episode.kind,
            off_expert_steps=int((episode.behaviour != Behaviour.EXPERT).sum()),
            success=bool(episode.success.any()),
            sha256=sha256,
        )


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks (``hashlib.file_digest`` needs Python 3.11)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def write_arrays(path: str | Path, arrays: dict[str, np.ndarray], compresslevel: int = 6) -> None:
    """Write arrays as an ``np.load``-readable ``.npz`` atomically, with fixed zip timestamps.

    Args:
        path: destination file.
        arrays: key -> array; no object arrays.
        compresslevel: zlib level 0-9.
    """

    def write(f: io.BufferedWriter) -> None:
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel) as zf:
            for key, value in arrays.items():
                info = zipfile.ZipInfo(key + ".npy", date_time=_ZIP_TIME)
                info.compress_type = zipfile.ZIP_DEFLATED
                with zf.open(info, "w", force_zip64=True) as entry:
                    np.lib.format.write_array(entry, np.asanyarray(value), allow_pickle=False)

    write_atomic(path, write)


def read_arrays(path: str | Path, keys: Iterable[str] | None = None, state: bool = False) -> dict[str, np.ndarray]:
    """Read some or all arrays of an episode file, decompressing only those asked for.

    Args:
        path: an episode ``.npz``.
        keys: file keys to read (see the module docstring); None reads all.
        state: also read every simulator state array (``state.<name>``; see :func:`state_arrays`).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is corrupt or truncated, or lacks a requested key (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode file {path} is missing")
    try:  # np.load leaves a file it opened itself open when the zip is unreadable
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as npz:
            wanted = list(npz.files if keys is None else keys)
            wanted += [k for k in npz.files if state and k.startswith(STATE_PREFIX) and k not in wanted]
            return {key: npz[key] for key in wanted}
    except _READ_ERRORS as exc:
        raise ValueError(f"episode file {path} is corrupt or incomplete: {exc!r}") from exc


def state_arrays(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The simulator state arrays among an episode file's ``arrays``, keyed by their names without ``state.``."""
    return {k[len(STATE_PREFIX) :]: v for k, v in arrays.items() if k.startswith(STATE_PREFIX)}


def read_meta(path: str | Path) -> dict[str, Any]:
    """The ``meta`` JSON of an episode file, checked for the format version.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is corrupt or of another format version.
    """
    try:
        meta = json.loads(str(read_arrays(path, ["meta"])["meta"]))
    except json.JSONDecodeError as exc:
        raise ValueError(f"episode file {path} has a corrupt meta: {exc}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"episode file {path} has a corrupt meta: {type(meta).__name__}, not a JSON object")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"episode file {path} has format version {meta.get('format_version')}; "
            f"this gwm_gym reads version {FORMAT_VERSION}"
        )
    return meta


def save_episode(root: str | Path, episode: Episode) -> EpisodeRecord:
    """Write an episode file under ``root`` atomically and return its manifest record with the checksum of
    the bytes on disk (the manifest is left as it is); the caller holds :func:`dataset_lock` where other
    writers may run."""
    path = Path(root) / episode_path(episode.task, episode.index)
    write_arrays(path, episode.to_arrays())
    return EpisodeRecord.of(episode, sha256=file_sha256(path))


def load_episode(path: str | Path) -> Episode:
    """Read a whole episode file.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is corrupt, truncated, inconsistent, or of another format version.
    """
    meta = read_meta(path)
    arrays = read_arrays(path)
    try:
        return Episode(
            task=meta["task"],
            index=int(meta["index"]),
            seed=int(meta["seed"]),
            kind=meta["kind"],
            layout=np.asarray(meta["layout"], dtype=np.float64),
            camera=Camera.from_dict(meta["camera"]),
            state=state_arrays(arrays),
            **{k: arrays[k] for k in ("rgb", "depth", "action", "reward", "success", "obs", "behaviour")},
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"episode file {path} is corrupt or incomplete: {exc!r}") from exc
