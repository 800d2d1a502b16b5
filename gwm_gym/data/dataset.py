"""Datasets: a root of episode files with its ``manifest.json``, opened, appended to and locked.

A dataset root holds ``manifest.json``, the lock file ``.lock`` and one ``.npz`` (zip, deflate) per
episode. Each task has one index space with two disjoint ranges:

- collected episodes (kind ``"expert"`` or ``"random"``, written by :func:`gwm_gym.data.collect`) take
  indices ``0 .. AGENT_INDEX_START - 1`` and live at ``episodes/<task>/<index:06d>.npz``; ``collect`` counts,
  resumes and extends only these;
- agent episodes (kind ``"agent"``, real episodes recorded while an agent trains, see
  :func:`append_agent_episode` and ``gwm_gym.wrappers.RealDreamSwitch``) take indices from
  ``AGENT_INDEX_START`` up, in recording order, and live at ``episodes/<task>/agent/<index>.npz``;
  collection never counts nor overwrites them.

So ``(task, index)`` names one episode of either kind, and everything keyed by it (the train/val split of
:func:`gwm_gym.data.episode_split`, a model's list of training and held-out episodes) covers both. Training
(:func:`gwm_gym.data.scenes.build_task_scenes`, ``gwm-gym train``) uses the task's collected episodes
``0 .. episodes - 1`` plus all its agent episodes; each goes to train or val by its own (task, index), so the
split is deterministic and recording more agent episodes moves no episode between splits.

``manifest.json`` holds ``format_version``, the
capture ``protocol``, the ``exploration`` settings (empty while the dataset holds only agent episodes: the
first collection fills them in), package ``versions`` and the ``episodes`` list of :class:`EpisodeRecord`,
whose ``file`` must be the path above (never a path outside the dataset) and whose ``sha256`` is the checksum
of the file's bytes as written (null in manifests written before checksums).

:func:`check_episode` compares a listed file with its record; :func:`verify_dataset` checks them all and
writes nothing (``gwm-gym collect --verify``). :func:`gwm_gym.data.collect` checks them when it resumes or
extends: it records a damaged collected episode again from its seed (the same bytes), and moves a damaged
agent episode, which no seed reproduces, to ``quarantine/`` (:func:`quarantine_episode`) and off the manifest.

Every file is written through :func:`gwm_gym.atomic.write_atomic` (a unique temporary name, then
``os.replace``). Several processes may write one dataset at once (collectors, recorders): each manifest
update re-reads the manifest and merges its records while holding the exclusive ``flock`` of ``.lock``
(:func:`dataset_lock`), and every temporary file in the dataset is created while its writer holds that lock,
shared or exclusive. So a holder of the exclusive lock knows that every temporary file it sees was left by a
writer that died, and only it removes them.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from gwm_gym.atomic import write_json_atomic
from gwm_gym.config_json import setting_differences
from gwm_gym.data.episode import (
    AGENT_INDEX_START,
    FORMAT_VERSION,
    Episode,
    EpisodeRecord,
    file_sha256,
    load_episode,
    save_episode,
)

MANIFEST_NAME = "manifest.json"
LOCK_NAME = ".lock"
QUARANTINE_DIR = "quarantine"
"""Where :func:`quarantine_episode` keeps the bytes of damaged episodes that cannot be recorded again."""
EPISODE_STATES = ("intact", "unchecked", "missing", "corrupt", "altered")


@dataclass
class Manifest:
    """Contents of ``manifest.json``.

    Attributes:
        protocol: capture settings shared by every episode (image size, cameras, action repeat, ...).
        exploration: seed and behaviour settings of the collection; empty while no collection has run (a
            dataset begun by an agent recorder), and then taken from the first collection.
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

    def add(self, records: Iterable[EpisodeRecord]) -> None:
        """Merge ``records`` into the episode list (a record replaces one of the same task and index)."""
        merged = {(r.task, r.index): r for r in self.episodes}
        merged.update({(r.task, r.index): r for r in records})
        self.episodes = sorted(merged.values(), key=lambda r: (r.task, r.index))

    def write(self, root: str | Path) -> None:
        """Write ``root/manifest.json`` atomically; the caller holds :func:`dataset_lock` where other writers
        may run, and has re-read the manifest under that lock."""
        write_json_atomic(Path(root) / MANIFEST_NAME, self.to_dict(), indent=1, sort_keys=True)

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


@contextmanager
def dataset_lock(root: str | Path, shared: bool = False) -> Iterator[None]:
    """Hold the ``flock`` of ``root/.lock``: exclusive for a manifest update or temporary-file cleanup, shared
    to write episode files beside other writers. Not reentrant: a process takes it once at a time.

    Args:
        root: the dataset directory (created if needed).
        shared: take the shared lock instead of the exclusive one.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / LOCK_NAME, "ab") as lock:  # the file only carries the lock; it stays empty
        fcntl.flock(lock, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        yield


def append_agent_episode(
    root: str | Path, task: str, build: Callable[[int], Episode], protocol: dict[str, Any], versions: dict[str, str]
) -> EpisodeRecord:
    """Add an agent episode of ``task`` to the dataset at ``root`` under the next free agent index.

    Safe beside other writers of the dataset: the index is chosen, the file written and the manifest
    updated under the exclusive :func:`dataset_lock`. A root without a manifest becomes a dataset with this
    protocol and no exploration settings yet (a later :func:`gwm_gym.data.collect` adopts its own).

    Args:
        root: the dataset directory (created if needed).
        task: the episode's task.
        build: makes the episode (kind ``"agent"``, of ``task``) given its index.
        protocol: the capture protocol the episode was recorded with (``ProtocolConfig`` as a dict).
        versions: package versions, recorded when the dataset is new.

    Returns:
        The episode's manifest record.

    Raises:
        ValueError: the dataset has another protocol (names the settings), or the manifest is corrupt, or
            ``build`` returned an episode of another task or index.
    """
    root = Path(root)
    with dataset_lock(root):
        if (root / MANIFEST_NAME).exists():
            manifest = Manifest.read(root)
            differences = setting_differences(manifest.protocol, protocol)
            if differences:
                raise ValueError(
                    f"cannot add agent episodes to {root}: its protocol differs from the recording's "
                    "(dataset vs requested): " + "; ".join(differences)
                )
        else:
            manifest = Manifest(protocol, {}, versions)
        index = 1 + max(
            (r.index for r in manifest.episodes if r.task == task and r.kind == "agent"), default=AGENT_INDEX_START - 1
        )
        episode = build(index)
        if (episode.task, episode.index) != (task, index):
            raise ValueError(f"build({index}) made episode {episode.index} of {episode.task}, not {index} of {task}")
        record = save_episode(root, episode)
        manifest.add([record])
        manifest.write(root)
    return record


@dataclass(frozen=True)
class EpisodeCheck:
    """What :func:`check_episode` found of one listed episode file.

    Attributes:
        record: the episode's manifest record.
        state: one of :data:`EPISODE_STATES`: ``"intact"`` (its bytes hash to the recorded checksum),
            ``"unchecked"`` (readable and matching its record, but the manifest records no checksum yet),
            ``"missing"``, ``"corrupt"`` (truncated or otherwise unreadable) or ``"altered"`` (readable, but
            other bytes than the checksum, or contents that contradict the record).
        reason: the state in words, naming what differs.
        sha256: the file's checksum now; None when it is missing.
    """

    record: EpisodeRecord
    state: str
    reason: str
    sha256: str | None

    def __post_init__(self) -> None:
        if self.state not in EPISODE_STATES:
            raise ValueError(f"EpisodeCheck.state must be one of {EPISODE_STATES}, got {self.state!r}")

    @property
    def damaged(self) -> bool:
        """Whether the file no longer holds the recorded episode (missing, corrupt or altered)."""
        return self.state in ("missing", "corrupt", "altered")


def check_episode(root: str | Path, record: EpisodeRecord) -> EpisodeCheck:
    """Compare the file of ``record`` under ``root`` with the record; reads it, writes nothing.

    A file whose bytes hash to ``record.sha256`` is intact without being parsed (it is the file as written);
    any other is loaded whole, so truncation and damage inside the zip are found.
    """
    path = Path(root) / record.file
    if not path.is_file():
        return EpisodeCheck(record, "missing", "missing", None)
    sha256 = file_sha256(path)
    if sha256 == record.sha256:
        return EpisodeCheck(record, "intact", "intact", sha256)
    try:
        episode = load_episode(path)
    except ValueError as exc:
        return EpisodeCheck(record, "corrupt", f"truncated or corrupt ({exc})", sha256)
    if record.sha256 is not None:
        return EpisodeCheck(
            record, "altered", f"checksum mismatch (sha256 {sha256}, the manifest records {record.sha256})", sha256
        )
    differences = setting_differences(asdict(record), asdict(EpisodeRecord.of(episode)), ignore=("file", "sha256"))
    if differences:
        return EpisodeCheck(
            record, "altered", "the file contradicts its manifest entry (manifest vs file): " + "; ".join(differences),
            sha256,
        )
    return EpisodeCheck(record, "unchecked", "no checksum recorded yet (the file is readable)", sha256)


def verify_dataset(root: str | Path) -> list[EpisodeCheck]:
    """Check every episode the manifest at ``root`` lists (:func:`check_episode`), writing nothing.

    Raises:
        FileNotFoundError: the root or its manifest does not exist.
        ValueError: the manifest is corrupt or of another format version.
    """
    root = Path(root)
    return [check_episode(root, record) for record in Manifest.read(root).episodes]


def quarantine_episode(root: str | Path, check: EpisodeCheck) -> Path:
    """Move the file of a damaged (corrupt or altered) episode out of the dataset, keeping it, to its path
    under ``root/quarantine/`` with its checksum's first 12 digits (``.../<index>.<sha256[:12]>.npz``); the
    caller holds the exclusive :func:`dataset_lock` and drops the record from the manifest.

    Returns:
        The quarantined file's path.
    """
    root = Path(root)
    target = root / QUARANTINE_DIR / Path(check.record.file).with_suffix(f".{check.sha256[:12]}.npz")
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(root / check.record.file, target)
    return target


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
            f"dataset {root}: {len(missing)} episode file(s) listed in {MANIFEST_NAME} are missing, e.g. "
            f"{missing[:3]}; run collect() again on this root to redo them"
        )
    return Dataset(root, manifest)
