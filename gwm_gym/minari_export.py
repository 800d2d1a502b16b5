"""Datasets exported to Minari, Farama's offline-RL format: lossless, with the spaces of the tasks' real twins.

Dimensions: T agent steps, F = T + 1 frames, H x W pixels, S flat state dims, A action dims.

:func:`export_minari` writes the selected episodes of a dataset (:func:`gwm_gym.data.open_dataset`) under ``out``,
which Minari takes as its datasets root, so ``MINARI_DATASETS_PATH=<out>`` and ``minari.load_dataset(dataset_id)``
open them; Minari's other tools (``minari list local``, ``minari show``) read them the same way:

- ``<out>/<namespace>/namespace_metadata.json`` for each level of the id's namespace (``gwm-gym``, ``gwm-gym/reach-v3``
  for ``gwm-gym/reach-v3/expert-v0``), ``{}`` unless one is there, as Minari's own ``create_namespace`` writes them;
- ``<out>/<dataset_id>/data/metadata.json``: Minari's metadata (spaces, totals, ``dataset_id``, ``author``, ...) and
  under ``gwm_gym`` the source's capture protocol, exploration settings, package versions and the real twin;
- ``<out>/<dataset_id>/data/main_data.hdf5``: Minari's HDF5 storage (``minari[hdf5]``), one group per episode.

Minari episode i is the i-th selected episode in manifest order (by task, then index):

======================== ============ ======= ===========================================================
Minari key               shape        dtype   source (:class:`gwm_gym.data.Episode`)
======================== ============ ======= ===========================================================
observations["rgb"]      [F, H, W, 3] uint8   ``rgb[:, 0]``, the policy camera
observations["rgb_<c>"]  [F, H, W, 3] uint8   ``rgb[:, i]``, camera ``c`` of the protocol (``cameras="all"``)
observations["state"]    [F, S]       float64 ``obs``; without the goal in a goal-conditioned task (Fetch)
observations[goals]      [F, 3]       float64 goal-conditioned tasks: ``achieved_goal``, ``desired_goal``
actions                  [T, A]       float32 ``action``
rewards                  [T]          float32 ``reward``
terminations             [T]          bool    all False: no task of the capture protocol terminates
truncations              [T]          bool    True at the last step only
infos["success"]         [F]          bool    False, the reset's (the capture protocol's), then ``success``
infos["behaviour"]       [F]          int8    :data:`NO_BEHAVIOUR` at the reset, then ``behaviour``
episode metadata                              ``seed`` (the real task's reset seed), ``task``, ``index``, ``kind``
======================== ============ ======= ===========================================================

Infos are frame-aligned as Minari's ``DataCollector`` records them (the reset's info first, then each step's), so
``infos[k][t + 1]`` belongs to action t. The observation and action spaces are those ``GWMReal-<family>-v0`` with
``obs_mode=("rgb", "state")`` declares for the dataset's protocol (built by its own space functions), extended by
the extra cameras' keys. Images are stored raw: Minari JPEG-encodes image spaces (lossy) unless told not to, which
0.5.4 is the first to allow. No env spec is stored: the twin of a shipped task captures with its model's protocol,
which need not be the dataset's.

Minari writes its files itself; the dataset is written into a hidden temporary directory beside its target and
renamed into place once complete, so ``<out>/<dataset_id>`` is either absent, the old dataset or the whole new one.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import gymnasium as gym
import numpy as np

from gwm_gym.atomic import write_json_atomic
from gwm_gym.capture import StateLayout, all_tasks, family_of
from gwm_gym.data.collection import ProtocolConfig
from gwm_gym.data.dataset import Dataset, check_episode, open_dataset
from gwm_gym.data.episode import EPISODE_KINDS, Episode, EpisodeRecord, load_episode
from gwm_gym.envs import env_ids
from gwm_gym.envs.observations import combine, goal_observation, goal_space, observation_space

if TYPE_CHECKING:
    import minari
    from minari.data_collector import EpisodeBuffer

OBS_MODE = ("rgb", "state")
"""the real twin's ``obs_mode`` whose observation space the export declares"""
NO_BEHAVIOUR = -1
"""``infos["behaviour"]`` of the reset frame, which no action led to"""
CAMERA_CHOICES = ("policy", "all")
_NAMESPACE_METADATA = "namespace_metadata.json"


@dataclass
class MinariExportConfig:
    """Export a dataset's episodes as a Minari dataset (Farama's offline-RL format), lossless."""

    dataset_id: str
    """Minari id (namespace/)name-v<version>, e.g. gwm-gym/reach-v3/expert-v0"""
    out: Path
    """Minari datasets root to write under (open it with MINARI_DATASETS_PATH=<out>)"""
    root: Path = Path("runs/dataset")
    """the gwm-gym dataset to export"""
    tasks: tuple[str, ...] | None = None
    """tasks to export; None: every task of the dataset (their spaces must agree)"""
    kinds: tuple[str, ...] = ("expert",)
    """episode kinds to export: expert, random, agent"""
    cameras: Literal["policy", "all"] = "policy"
    """policy: the policy camera as rgb (the twin's space); all: every other camera too, as rgb_<camera>"""
    overwrite: bool = False
    """replace a Minari dataset of this id under --out"""
    author: str | None = None
    """author recorded in Minari's metadata"""
    author_email: str | None = None
    """author's contact recorded in Minari's metadata"""
    code_permalink: str | None = None
    """link to the code that made the data, recorded in Minari's metadata"""

    def __post_init__(self) -> None:
        _require_minari()
        from minari.dataset.minari_dataset import parse_dataset_id

        try:
            parse_dataset_id(self.dataset_id)
        except (ValueError, TypeError) as exc:  # TypeError: an id without its version
            raise ValueError(f"dataset_id must be (namespace/)name-v<version>, e.g. gwm-gym/reach-v3/expert-v0, "
                             f"got {self.dataset_id!r}") from exc
        self.out, self.root = Path(self.out), Path(self.root)
        self.kinds = tuple(self.kinds)
        unknown = [k for k in self.kinds if k not in EPISODE_KINDS]
        if not self.kinds or unknown or len(set(self.kinds)) != len(self.kinds):
            raise ValueError(f"kinds must be distinct kinds from {EPISODE_KINDS}, got {self.kinds}")
        if self.tasks is not None:
            self.tasks = tuple(self.tasks)
            if not self.tasks:
                raise ValueError("tasks is empty; name at least one task, or None for all of the dataset's")
        if self.cameras not in CAMERA_CHOICES:
            raise ValueError(f"cameras must be one of {CAMERA_CHOICES}, got {self.cameras!r}")

    @property
    def target(self) -> Path:
        """The Minari dataset's directory, ``<out>/<dataset_id>``."""
        return self.out / self.dataset_id


def _require_minari() -> None:
    """Raise an ImportError that says how to install Minari where it is missing."""
    if importlib.util.find_spec("minari") is None or importlib.util.find_spec("h5py") is None:
        raise ImportError("the Minari export needs minari with its HDF5 storage: pip install 'minari[hdf5]>=0.5.4' "
                          "(Python >= 3.11)")


def export_minari(config: MinariExportConfig) -> minari.MinariDataset:
    """Write the episodes of ``config.root`` that ``config`` selects as the Minari dataset ``config.dataset_id``
    under ``config.out`` (layout and keys in the module docstring).

    Returns:
        The written dataset, opened.

    Raises:
        FileNotFoundError: no dataset at ``config.root``, or one of its episode files is missing.
        ValueError: a Minari dataset of this id is at the target and ``overwrite`` is off; a task asked for that
            the dataset does not hold, or a task of the dataset the package does not know; no episode fits the
            selection; the selected tasks' spaces differ; a selected episode is damaged; an episode's cameras or
            state do not fit the protocol. Each message names the problem.
    """
    import minari
    from minari.dataset.minari_storage import MinariStorage

    target = config.target
    if target.exists() and not config.overwrite:
        raise ValueError(f"a Minari dataset {config.dataset_id!r} is already at {target}; pass overwrite=True "
                         "(--overwrite) to replace it, or another dataset_id")
    dataset = open_dataset(config.root)
    records = _selected(dataset, config)
    protocol = ProtocolConfig(**dataset.manifest.protocol)
    extra = protocol.cameras[1:] if config.cameras == "all" else ()
    spaces = {task: _twin_spaces(task, protocol, extra) for task in dict.fromkeys(r.task for r in records)}
    observation, action = next(iter(spaces.values()))
    if any(space != (observation, action) for space in spaces.values()):
        raise ValueError(f"the tasks {list(spaces)} have different spaces, which one Minari dataset cannot hold; "
                         "export them one at a time (tasks=...)")

    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        storage = MinariStorage.new(
            staging / "data", observation_space=observation, action_space=action, data_format="hdf5",
            jpeg_encoding=False,
        )
        storage.update_metadata(_metadata(config, dataset, records, extra, minari.__version__))
        storage.update_episodes(_buffers(dataset, records, protocol.cameras, extra))
        storage.update_episode_metadata([{"task": r.task, "index": r.index, "kind": r.kind} for r in records])
        _publish(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _write_namespaces(config.out, config.dataset_id)
    return minari.MinariDataset(target / "data")


def _selected(dataset: Dataset, config: MinariExportConfig) -> list[EpisodeRecord]:
    """The records of ``config``'s tasks and kinds in manifest order, each checked intact (or readable and
    unchecked)."""
    held = dataset.tasks
    unknown = [t for t in held if t not in all_tasks()]
    if unknown:
        raise ValueError(f"dataset {dataset.root} holds task(s) {unknown} that this gwm_gym does not know")
    tasks = held if config.tasks is None else config.tasks
    missing = [t for t in tasks if t not in held]
    if missing:
        raise ValueError(f"dataset {dataset.root} has no episodes of task(s) {missing}; it holds {held}")
    records = [r for r in dataset.records if r.task in tasks and r.kind in config.kinds]
    if not records:
        counts = {k: sum(r.kind == k and r.task in tasks for r in dataset.records) for k in EPISODE_KINDS}
        raise ValueError(f"no episode of {list(tasks)} in {dataset.root} is of kind {list(config.kinds)}; "
                         f"it holds {counts}")
    damaged = [c for c in (check_episode(dataset.root, r) for r in records) if c.damaged]
    if damaged:
        raise ValueError(f"dataset {dataset.root}: {len(damaged)} selected episode(s) are damaged, e.g. "
                         f"{damaged[0].record.file}: {damaged[0].reason}; `gwm-gym collect` on the root repairs "
                         "collected ones")
    return records


def _state_dim(layout: StateLayout) -> int:
    """S of the twin's ``state`` mode: the flat state, without the goal (last) in a goal-conditioned task."""
    return layout.goal.start if layout.goal_conditioned else layout.dim


def _twin_spaces(task: str, protocol: ProtocolConfig, extra: tuple[str, ...]) -> tuple[gym.spaces.Dict, gym.Space]:
    """The observation and action spaces of ``task``'s real twin with :data:`OBS_MODE` under ``protocol``, plus a
    policy-camera-sized ``rgb_<camera>`` key per ``extra`` camera."""
    family = family_of(task)
    layout = family.state_layout(task)
    inner = observation_space(None, OBS_MODE, _state_dim(layout), (protocol.width, protocol.height))
    inner = gym.spaces.Dict({**inner.spaces, **{f"rgb_{name}": inner["rgb"] for name in extra}})
    space = goal_space(layout, OBS_MODE, inner) if layout.goal_conditioned else inner
    real = family.make(protocol.for_task(task))  # renders nothing: its GL context is made on the first capture
    try:
        return space, real.action_space
    finally:
        real.close()


def _observations(episode: Episode, cameras: tuple[str, ...], extra: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The Minari observations ``{key: [F, ...]}`` of an episode, as the real twin observes each frame."""
    layout = family_of(episode.task).state_layout(episode.task)
    if episode.rgb.shape[1] != len(cameras) or episode.obs.shape[1] != layout.dim:
        raise ValueError(f"{episode.task} episode {episode.index} has {episode.rgb.shape[1]} cameras and "
                         f"{episode.obs.shape[1]} state dims; the protocol has {len(cameras)} cameras and the task's "
                         f"layout {layout.dim} dims")
    parts = combine(OBS_MODE, {"rgb": episode.rgb[:, 0], "state": episode.obs[:, : _state_dim(layout)]})
    parts.update({f"rgb_{name}": episode.rgb[:, cameras.index(name)] for name in extra})
    return goal_observation(layout, OBS_MODE, parts, episode.obs) if layout.goal_conditioned else parts


def _buffers(
    dataset: Dataset, records: list[EpisodeRecord], cameras: tuple[str, ...], extra: tuple[str, ...]
) -> Iterator[EpisodeBuffer]:
    """One Minari ``EpisodeBuffer`` per record, loading one episode at a time."""
    from minari.data_collector import EpisodeBuffer

    for i, record in enumerate(records):
        episode = load_episode(dataset.root / record.file)
        T = episode.num_steps
        yield EpisodeBuffer(
            id=i,
            seed=episode.seed,
            observations=_observations(episode, cameras, extra),
            actions=episode.action,
            rewards=episode.reward,
            terminations=np.zeros(T, dtype=bool),
            truncations=np.arange(T) == T - 1,
            infos={
                "success": np.concatenate([[False], episode.success]),
                "behaviour": np.concatenate([[NO_BEHAVIOUR], episode.behaviour]).astype(np.int8),
            },
        )


def _metadata(
    config: MinariExportConfig, dataset: Dataset, records: list[EpisodeRecord], extra: tuple[str, ...],
    minari_version: str,
) -> dict[str, Any]:
    """Minari's dataset metadata, with the source's settings under ``gwm_gym``."""
    tasks = list(dict.fromkeys(r.task for r in records))
    twins = sorted({env_ids(t)[1] for t in tasks})
    manifest = dataset.manifest
    metadata: dict[str, Any] = {
        "dataset_id": config.dataset_id,
        "minari_version": minari_version,
        "algorithm_name": f"gwm-gym {' + '.join(config.kinds)} episodes",
        "description": (
            f"{len(records)} {'/'.join(config.kinds)} episodes of {', '.join(tasks)} collected by gwm-gym, "
            f"observations as {' and '.join(twins)} gives them with obs_mode=('rgb', 'state')"
            + (f", plus the cameras {list(extra)}" if extra else "")
        ),
        "gwm_gym": {
            "twin": twins, "obs_mode": list(OBS_MODE), "tasks": tasks, "kinds": list(config.kinds),
            "cameras": ["policy", *extra], "protocol": manifest.protocol, "exploration": manifest.exploration,
            "versions": manifest.versions,
        },
    }
    optional = {"author": config.author, "author_email": config.author_email}
    metadata.update({key: {value} for key, value in optional.items() if value is not None})
    if config.code_permalink is not None:
        metadata["code_permalink"] = config.code_permalink
    return metadata


def _publish(staging: Path, target: Path) -> None:
    """Rename the complete ``staging`` directory onto ``target``; an existing target is first renamed aside and
    removed once the new one is in place."""
    old = staging.with_name(staging.name + ".old")
    replaced = target.exists()
    if replaced:
        os.replace(target, old)
    try:
        os.replace(staging, target)
    except BaseException:
        if replaced:
            os.replace(old, target)
        raise
    if replaced:
        shutil.rmtree(old)


def _write_namespaces(out: Path, dataset_id: str) -> None:
    """Write ``{}`` as the metadata of each namespace level of ``dataset_id`` under ``out`` that has none."""
    parts = dataset_id.split("/")[:-1]
    for depth in range(1, len(parts) + 1):
        path = out.joinpath(*parts[:depth], _NAMESPACE_METADATA)
        if not path.exists():
            write_json_atomic(path, {})


__all__ = ["CAMERA_CHOICES", "NO_BEHAVIOUR", "OBS_MODE", "MinariExportConfig", "export_minari"]
