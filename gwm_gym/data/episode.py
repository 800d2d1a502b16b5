"""Episode files and the dataset manifest: the on-disk format, its writers and its readers.

Dimensions: T agent steps, F = T + 1 frames (frame 0 follows the reset, frame t + 1 follows action t),
C cameras, H x W pixels, A action dims, D layout dims.

A dataset root holds ``manifest.json`` and one ``.npz`` (zip, deflate) per episode at
``episodes/<task>/<index:06d>.npz``. Arrays in an episode file, format version 1:

============== ================== ========= ==========================================================
key            shape              dtype     meaning
============== ================== ========= ==========================================================
rgb            [F, C, H, W, 3]    uint8     upright colour image of each view
depth          [F, C, H, W]       float32   metric z-depth in metres (background at the far plane)
action         [T, A]             float32   the action applied at step t, already clipped to [-1, 1]
reward         [T]                float32   task reward of step t
success        [T]                bool      ``info["success"]`` after step t
obs            [F, 39]            float64   the task's state observation with the goal
behaviour      [T]                int8      who chose action t (:class:`Behaviour`)
state.<name>   [F, ...]           as given  one array of ``SimState.to_arrays()`` stacked over frames
meta           []                 str       JSON: format_version, task, index, seed, kind, steps,
                                            layout (D floats), camera (``Camera.to_dict()``)
============== ================== ========= ==========================================================

Depth stays float32: float16 spacing is 0.98 mm between 1 and 2 m, where the table sits from the
cameras, so rounding would reach 0.5 mm, not well under 1 mm. Zip entries carry a fixed timestamp, so an
episode collected twice gives byte-identical files. ``manifest.json`` holds ``format_version``, the
capture ``protocol``, the ``exploration`` settings, package ``versions`` and the ``episodes`` list of
:class:`EpisodeRecord`. Every file is written to a temporary name and moved into place with ``os.replace``.
"""

from __future__ import annotations

import enum
import io
import json
import os
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from gwm_gym.camera import Camera

FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
EPISODES_DIR = "episodes"
TEMP_SUFFIX = ".tmp"
EPISODE_KINDS = ("expert", "random", "agent")
STATE_PREFIX = "state."
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError, ValueError)


class Behaviour(enum.IntEnum):
    """Who chose an action: the scripted expert (plus small noise), uniform random, a perturbed expert, or an
    agent (real transitions recorded while an agent trains, see ``gwm_gym.wrappers.RealDreamSwitch``)."""

    EXPERT = 0
    RANDOM = 1
    PERTURBED = 2
    AGENT = 3


def episode_path(task: str, index: int) -> str:
    """Path of an episode file relative to the dataset root."""
    return f"{EPISODES_DIR}/{task}/{index:06d}.npz"


@dataclass
class Episode:
    """One recorded episode; see the module docstring for the meaning of each array.

    Attributes:
        task: MetaWorld task name, e.g. ``"reach-v3"``.
        index: episode number within its task.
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
        obs: ``[F, 39]`` float64.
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
        if self.kind not in EPISODE_KINDS:
            raise ValueError(f"Episode.kind must be one of {EPISODE_KINDS}, got {self.kind!r}")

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
        index: episode number within its task.
        seed: the seed the task was reset with.
        file: episode file path relative to the dataset root.
        steps: T, the number of actions.
        kind: ``"expert"`` or ``"random"``.
        off_expert_steps: how many actions were uniform random or perturbed.
        success: whether ``info["success"]`` was true at any step.
    """

    task: str
    index: int
    seed: int
    file: str
    steps: int
    kind: str
    off_expert_steps: int
    success: bool

    @classmethod
    def of(cls, episode: Episode) -> EpisodeRecord:
        return cls(
            task=episode.task,
            index=episode.index,
            seed=episode.seed,
            file=episode_path(episode.task, episode.index),
            steps=episode.num_steps,
            kind=episode.kind,
            off_expert_steps=int((episode.behaviour != Behaviour.EXPERT).sum()),
            success=bool(episode.success.any()),
        )


@dataclass
class Manifest:
    """Contents of ``manifest.json``.

    Attributes:
        protocol: capture settings shared by every episode (image size, cameras, action repeat, ...).
        exploration: seed and behaviour settings of the collection.
        versions: package name -> version of the collection that created the dataset.
        episodes: records sorted by (task, index).
        format_version: the episode file format.
    """

    protocol: dict[str, Any]
    exploration: dict[str, Any]
    versions: dict[str, str]
    episodes: list[EpisodeRecord] = field(default_factory=list)
    format_version: int = FORMAT_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": self.format_version,
            "protocol": self.protocol,
            "exploration": self.exploration,
            "versions": self.versions,
            "episodes": [asdict(r) for r in sorted(self.episodes, key=lambda r: (r.task, r.index))],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Manifest:
        return cls(
            protocol=d["protocol"],
            exploration=d["exploration"],
            versions=d["versions"],
            episodes=[EpisodeRecord(**r) for r in d["episodes"]],
            format_version=int(d["format_version"]),
        )

    def write(self, root: str | Path) -> None:
        """Write ``root/manifest.json`` atomically."""
        data = json.dumps(self.to_dict(), indent=1, sort_keys=True).encode()
        _write_atomic(Path(root) / MANIFEST_NAME, lambda f: f.write(data))

    @classmethod
    def read(cls, root: str | Path) -> Manifest:
        """Read ``root/manifest.json``.

        Raises:
            FileNotFoundError: the root or its manifest does not exist.
            ValueError: the manifest is not valid JSON of this layout, or has another format version.
        """
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"no dataset at {root}: the directory does not exist")
        path = root / MANIFEST_NAME
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: {root} is not a dataset (or its collection never started)")
        try:
            raw = json.loads(path.read_text())
            version = raw["format_version"]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"{path} is corrupt: {exc!r}") from exc
        if version != FORMAT_VERSION:
            raise ValueError(f"{path} has format version {version}; this gwm_gym reads version {FORMAT_VERSION}")
        try:
            return cls.from_dict(raw)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path} is corrupt: {exc!r}") from exc


def settings_differences(stored: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """Human-readable differences between two settings dicts, compared in their JSON form."""
    stored, wanted = json.loads(json.dumps(stored)), json.loads(json.dumps(wanted))
    return [
        f"{key}: dataset has {stored.get(key, '<unset>')!r}, requested {wanted.get(key, '<unset>')!r}"
        for key in sorted(set(stored) | set(wanted))
        if stored.get(key) != wanted.get(key)
    ]


def _write_atomic(path: Path, write: Any) -> None:
    """Call ``write(file)`` on a temporary sibling of ``path``, sync it, then move it onto ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(path.name + TEMP_SUFFIX)
    with open(temp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temp, path)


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

    _write_atomic(Path(path), write)


def read_arrays(path: str | Path, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Read some or all arrays of an episode file, decompressing only those asked for.

    Args:
        path: an episode ``.npz``.
        keys: file keys to read (see the module docstring); None reads all.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is corrupt or truncated, or lacks a requested key (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode file {path} is missing")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in (npz.files if keys is None else keys)}
    except _READ_ERRORS as exc:
        raise ValueError(f"episode file {path} is corrupt or incomplete: {exc!r}") from exc


def read_meta(path: str | Path) -> dict[str, Any]:
    """The ``meta`` JSON of an episode file, checked for the format version.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is corrupt or of another format version.
    """
    meta = json.loads(str(read_arrays(path, ["meta"])["meta"]))
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"episode file {path} has format version {meta.get('format_version')}; "
            f"this gwm_gym reads version {FORMAT_VERSION}"
        )
    return meta


def save_episode(root: str | Path, episode: Episode) -> EpisodeRecord:
    """Write an episode file under ``root`` atomically and return its manifest record."""
    record = EpisodeRecord.of(episode)
    write_arrays(Path(root) / record.file, episode.to_arrays())
    return record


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
            state={k[len(STATE_PREFIX) :]: v for k, v in arrays.items() if k.startswith(STATE_PREFIX)},
            **{k: arrays[k] for k in ("rgb", "depth", "action", "reward", "success", "obs", "behaviour")},
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"episode file {path} is corrupt or incomplete: {exc!r}") from exc


@dataclass
class Dataset:
    """An opened dataset: its manifest and lazy access to its episodes.

    Attributes:
        root: the dataset directory.
        manifest: its parsed ``manifest.json``.
    """

    root: Path
    manifest: Manifest

    def __len__(self) -> int:
        return len(self.manifest.episodes)

    def __getitem__(self, i: int) -> Episode:
        return load_episode(self.path(i))

    @property
    def records(self) -> list[EpisodeRecord]:
        return self.manifest.episodes

    @property
    def tasks(self) -> list[str]:
        """Distinct task names, sorted."""
        return sorted({r.task for r in self.records})

    def path(self, i: int) -> Path:
        """Absolute path of episode ``i``'s file."""
        return self.root / self.records[i].file


def open_dataset(root: str | Path) -> Dataset:
    """Open a dataset written by :func:`gwm_gym.data.collect`.

    Raises:
        FileNotFoundError: the root, its manifest, or an episode file the manifest lists is missing.
        ValueError: the manifest is corrupt or of another format version.
    """
    root = Path(root)
    manifest = Manifest.read(root)
    missing = [r.file for r in manifest.episodes if not (root / r.file).is_file()]
    if missing:
        raise FileNotFoundError(
            f"dataset {root}: {len(missing)} episode file(s) listed in {MANIFEST_NAME} are missing, e.g. {missing[:3]}; "
            "run collect() again on this root to redo them"
        )
    return Dataset(root, manifest)
