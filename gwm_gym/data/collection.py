"""Collect episode datasets from the real tasks in parallel worker processes, with resume and append.

Dimensions: T agent steps, A action dims.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
import traceback
import warnings
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from gwm_gym.atomic import TEMP_SUFFIX
from gwm_gym.capture import CaptureConfig, CapturedTask, all_tasks, family_of, one_family
from gwm_gym.config_json import setting_differences
from gwm_gym.data.dataset import MANIFEST_NAME, Manifest, check_episode, dataset_lock, quarantine_episode
from gwm_gym.data.episode import (
    AGENT_INDEX_START,
    Episode,
    EpisodeRecord,
    episode_path,
    file_sha256,
    load_episode,
    save_episode,
)
from gwm_gym.data.exploration import LEGACY_EXPLORATION, ExplorationConfig, choose_action, plan_behaviour
from gwm_gym.data.runs import BehaviourRun

_VERSIONED_PACKAGES = ("gwm-gym", "mujoco", "metaworld", "numpy", "torch")


def _capture_default(name: str) -> Callable[[], Any]:
    """Default factory that reads one field's default from :class:`CaptureConfig`, its single source."""
    spec = next(f for f in fields(CaptureConfig) if f.name == name)
    return lambda: spec.default


@dataclass
class ProtocolConfig:
    """Capture settings shared by every task of a dataset: :class:`CaptureConfig` without the task.

    Attributes:
        width: image width in pixels.
        height: image height in pixels.
        cameras: camera names, the policy camera first; None: the tasks' family's.
        action_repeat: simulator steps per agent step; None: the family's.
        max_episode_steps: agent steps per episode (T); None: the family's.
        supersample: anti-aliasing samples per pixel edge (odd).
        hide_goal: hide the goal site in images.
    """

    width: int = field(default_factory=_capture_default("width"))
    height: int = field(default_factory=_capture_default("height"))
    cameras: tuple[str, ...] | None = field(default_factory=_capture_default("cameras"))
    action_repeat: int | None = field(default_factory=_capture_default("action_repeat"))
    max_episode_steps: int | None = field(default_factory=_capture_default("max_episode_steps"))
    supersample: int = field(default_factory=_capture_default("supersample"))
    hide_goal: bool = field(default_factory=_capture_default("hide_goal"))

    def __post_init__(self) -> None:
        self.cameras = None if self.cameras is None else tuple(self.cameras)
        self.for_task(all_tasks()[0])  # CaptureConfig validates every setting

    def for_task(self, task: str) -> CaptureConfig:
        """The capture config of one task under this protocol."""
        return CaptureConfig(task=task, **asdict(self))

    def resolved(self, task: str) -> ProtocolConfig:
        """This protocol with every setting left to the family (None) set to ``task``'s family's."""
        config = self.for_task(task)
        return ProtocolConfig(**{f.name: getattr(config, f.name) for f in fields(self)})


@dataclass
class CollectConfig:
    """A collection: which tasks, how many episodes, the capture protocol and the behaviour policy.

    Episode ``index`` of ``task`` is seeded from ``(seed, task, index)`` alone, so a dataset does not
    depend on the number of workers or on how often the collection was interrupted.

    Attributes:
        tasks: task names of one family (see :func:`gwm_gym.capture.all_tasks`).
        episodes: episodes per task; the dataset then holds indices 0 .. episodes - 1 of each task (at most
            ``AGENT_INDEX_START``: higher indices belong to agent episodes).
        seed: collection seed.
        workers: worker processes, >= 1 (each renders with its own GL context).
        capture: the capture protocol (settings left to the family, None, are the tasks' family's).
        exploration: the behaviour policy around the scripted expert.
    """

    tasks: tuple[str, ...] = ("reach-v3",)
    episodes: int = 10
    seed: int = 0
    workers: int = 1
    capture: ProtocolConfig = field(default_factory=ProtocolConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)

    def __post_init__(self) -> None:
        self.tasks = tuple(self.tasks)
        if not self.tasks:
            raise ValueError("CollectConfig.tasks is empty; name at least one task")
        available = all_tasks()
        unknown = [t for t in self.tasks if t not in available]
        if unknown:
            raise ValueError(f"unknown task(s) {unknown}; available: {', '.join(available)}")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"CollectConfig.tasks has duplicates: {self.tasks}")
        one_family(self.tasks)
        if not 0 <= self.episodes <= AGENT_INDEX_START:
            raise ValueError(f"CollectConfig.episodes must be in [0, {AGENT_INDEX_START}], got {self.episodes}")
        if self.workers < 1:
            raise ValueError(f"CollectConfig.workers must be >= 1, got {self.workers}")
        if self.seed < 0:
            raise ValueError(f"CollectConfig.seed must be >= 0, got {self.seed}")

    def protocol(self) -> dict[str, Any]:
        """What the manifest records as ``protocol`` (every setting left to the family resolved); appending
        requires it to match."""
        return asdict(self.capture.resolved(self.tasks[0]))

    def exploration_settings(self) -> dict[str, Any]:
        """What the manifest records as ``exploration``; appending requires it to match."""
        return {"seed": self.seed, **asdict(self.exploration)}


STATE_STREAM = 1
"""the seed stream of capture-free state episodes (:func:`state_episodes`); datasets use stream 0"""


def episode_seeds(seed: int, task: str, index: int, stream: int = 0) -> tuple[int, np.random.Generator]:
    """The task's reset seed and the behaviour generator of one episode, from ``(seed, task, index)``; another
    ``stream`` gives layouts and actions disjoint from the dataset's for the same seed."""
    entropy = [seed, zlib.crc32(task.encode()), index] + ([stream] if stream else [])
    env_seq, action_seq = np.random.SeedSequence(entropy).spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(action_seq)


def run_behaviour(
    env: CapturedTask, config: CollectConfig, task: str, index: int, on_state: Callable[[], None] = lambda: None,
    stream: int = 0,
) -> BehaviourRun:
    """Run episode ``index`` of ``task`` with the behaviour policy of ``config`` (seeded by
    :func:`episode_seeds`), calling ``on_state`` after the reset and after every step (T + 1 times)."""
    seed, rng = episode_seeds(config.seed, task, index, stream)
    family = family_of(task)
    expert = family.expert(task)
    _, info = env.reset(seed=seed)
    layout = np.asarray(env.layout, dtype=np.float64)
    steps = config.capture.for_task(task).max_episode_steps
    plan = plan_behaviour(config.exploration, index, steps, env.action_space.shape[0], rng)
    obs = [np.asarray(info["state"])]
    targets = [family.target_of(env.get_state().to_arrays())]
    on_state()
    actions, rewards, successes = [], [], []
    for t in range(steps):
        action = choose_action(plan, t, expert(obs[-1]), config.exploration, rng)
        _, reward, terminated, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(reward)
        successes.append(bool(info["success"]))
        obs.append(np.asarray(info["state"]))
        targets.append(family.target_of(env.get_state().to_arrays()))
        on_state()
        if terminated or truncated:
            break
    return BehaviourRun(seed, layout, np.stack(obs).astype(np.float64), np.stack(actions),
                        np.asarray(rewards, dtype=np.float32), np.asarray(successes, dtype=bool),
                        plan.behaviour[: len(actions)], target=None if targets[0] is None else np.stack(targets))


def state_episodes(task: str, config: CollectConfig, progress: bool = True) -> list[BehaviourRun]:
    """``config.episodes`` capture-free episodes of ``task`` (no frames: about as fast as MetaWorld itself) from
    the :data:`STATE_STREAM` seeds, so none shares a layout or actions with a dataset of the same seed."""
    env = family_of(task).make(config.capture.for_task(task))
    try:
        return [run_behaviour(env, config, task, index, stream=STATE_STREAM)
                for index in tqdm(range(config.episodes), desc=f"state episodes {task}", disable=not progress)]
    finally:
        env.close()


def record_episode(
    env: CapturedTask, config: CollectConfig, task: str, index: int, on_frame: Callable[[], None] = lambda: None
) -> Episode:
    """Run one episode of ``task`` with the behaviour policy and record everything.

    Args:
        env: the task, made with ``config.capture.for_task(task)``.
        config: the collection.
        task: task name.
        index: episode number within the task.
        on_frame: called after every captured frame (T + 1 times).

    Returns:
        The recorded :class:`Episode`.
    """
    frames, states = [], []

    def on_state() -> None:
        frames.append(env.capture())
        states.append(env.get_state().to_arrays())
        on_frame()

    run = run_behaviour(env, config, task, index, on_state)
    return Episode(
        task=task,
        index=index,
        seed=run.seed,
        kind="random" if config.exploration.is_random_episode(index) else "expert",
        layout=run.layout,
        camera=frames[0].camera,
        rgb=np.stack([f.rgb for f in frames]),
        depth=np.stack([f.depth for f in frames]).astype(np.float32),
        action=run.action,
        reward=run.reward,
        success=run.success,
        obs=run.obs,
        behaviour=run.behaviour,
        state={k: np.stack([s[k] for s in states]) for k in states[0]},
    )


class _CollectorGone(Exception):
    """The collecting process died (killed, or ended by a signal that skips its cleanup)."""


def _worker(root: str, config: CollectConfig, jobs: mp.Queue, results: mp.Queue) -> None:
    """Worker process: record the (task, index) jobs until the ``None`` sentinel, reporting every frame.

    It stops at its next frame once the collecting process is gone, so that no orphan records on."""
    import torch

    torch.set_num_threads(1)  # this spawned process's own setup, no library call: the workers share the cores
    parent = mp.parent_process()

    def report_frame() -> None:
        if not parent.is_alive():
            raise _CollectorGone
        results.put(("frame", None))

    envs: dict[str, CapturedTask] = {}
    try:
        while (job := jobs.get()) is not None:
            task, index = job
            if task not in envs:
                envs[task] = family_of(task).make(config.capture.for_task(task))
            episode = record_episode(envs[task], config, task, index, report_frame)
            with dataset_lock(root, shared=True):
                record = save_episode(root, episode)
            results.put(("done", asdict(record)))
    except _CollectorGone:
        results.cancel_join_thread()  # nobody reads the results any more: exit without flushing them
    except BaseException:
        results.put(("error", traceback.format_exc()))
        raise
    finally:
        for env in envs.values():
            env.close()


def package_versions() -> dict[str, str]:
    """Installed versions of the packages that shape the data."""
    versions = {}
    for name in _VERSIONED_PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _record_from_file(root: Path, config: CollectConfig, task: str, index: int) -> EpisodeRecord | None:
    """The record of an episode file that is on disk but not in the manifest (written before an interruption),
    or None if it is missing, unreadable or not this collection's episode."""
    path = root / episode_path(task, index)
    try:
        episode = load_episode(path)
    except (FileNotFoundError, ValueError):
        return None
    if (episode.task, episode.index, episode.seed) != (task, index, episode_seeds(config.seed, task, index)[0]):
        return None
    return EpisodeRecord.of(episode, file_sha256(path))


def _check_listed(root: Path, manifest: Manifest) -> list[EpisodeRecord]:
    """Check every listed episode file (:func:`check_episode`) and return the damaged collected ones, which the
    caller records again from their seeds; the manifest is updated in place.

    A readable file without a checksum gets its bytes' checksum. A damaged collected episode keeps its record and
    checksum until its new file is in, so an interrupted repair is redone. A damaged agent episode cannot be
    recorded again: its record is dropped and its file, if any, moved to ``quarantine/``. Each is named in a warning.
    """
    kept, repairs, lost = [], [], []
    for check in (check_episode(root, record) for record in manifest.episodes):
        if not check.damaged:
            kept.append(replace(check.record, sha256=check.sha256))
        elif check.record.kind == "agent":
            moved = "" if check.state == "missing" else f"; moved to {quarantine_episode(root, check)}"
            lost.append(f"{check.record.file} ({check.state}: {check.reason}{moved})")
        else:
            kept.append(check.record)
            repairs.append(check)
    if lost:
        warnings.warn(
            f"{root}: agent episodes cannot be collected again, so these damaged ones were dropped from the "
            "manifest: " + "; ".join(lost),
            stacklevel=4,
        )
    if repairs:
        warnings.warn(
            f"{root}: collecting {len(repairs)} damaged episode(s) again from their recorded seeds: "
            + "; ".join(f"{c.record.file} ({c.state}: {c.reason})" for c in repairs),
            stacklevel=4,
        )
    manifest.episodes = kept
    return [c.record for c in repairs]


def _prepare(root: Path, config: CollectConfig) -> tuple[Manifest, list[EpisodeRecord], list[tuple[str, int]]]:
    """Load or start the manifest, check it against the files on disk, and list the episodes to record.

    The caller holds the exclusive :func:`dataset_lock`, so every temporary file is a dead writer's.

    Returns:
        The manifest to write, the records of the damaged collected episodes, and the (task, index) of every
        episode to record: those damaged ones first, then the requested ones that are neither listed nor on disk.
    """
    if (root / MANIFEST_NAME).exists():
        manifest = Manifest.read(root)
        if not manifest.exploration:  # only agent episodes so far: this collection sets the exploration
            manifest.exploration = config.exploration_settings()
        for section, stored, wanted in (
            ("protocol", manifest.protocol, config.protocol()),
            ("exploration", {**LEGACY_EXPLORATION, **manifest.exploration}, config.exploration_settings()),
        ):
            differences = setting_differences(stored, wanted)
            if differences:
                raise ValueError(
                    f"cannot add to {root}: its {section} differs from this collection's (dataset vs requested): "
                    + "; ".join(differences)
                )
        if manifest.versions != package_versions():
            warnings.warn(
                f"{root} was collected with {manifest.versions}, now running {package_versions()}", stacklevel=3
            )
    else:
        manifest = Manifest(config.protocol(), config.exploration_settings(), package_versions())
    for temp in root.rglob("*" + TEMP_SUFFIX):
        temp.unlink()  # an interrupted write; its episode is recorded again
    repairs = _check_listed(root, manifest)
    todo = [(r.task, r.index) for r in repairs]
    listed = {(r.task, r.index) for r in manifest.episodes}
    for task in config.tasks:
        for index in range(config.episodes):
            if (task, index) in listed:
                continue
            record = _record_from_file(root, config, task, index)
            if record is None:
                todo.append((task, index))
            else:
                manifest.add([record])
    return manifest, repairs, todo


def _workers(root: Path, config: CollectConfig, todo: list) -> tuple[list, Any, Any]:
    """Spawned (not yet started) worker processes, each taking jobs of ``todo`` until a None, with their jobs and
    results queues (the caller holds the jobs queue until the workers have started: they unpickle it then)."""
    context = mp.get_context("spawn")
    jobs, results = context.Queue(), context.Queue()
    num_workers = min(config.workers, len(todo))
    for job in todo:
        jobs.put(job)
    for _ in range(num_workers):
        jobs.put(None)
    workers = [context.Process(target=_worker, args=(str(root), config, jobs, results), daemon=True)
               for _ in range(num_workers)]
    return workers, jobs, results


def _record_episode(root: Path, record: EpisodeRecord, first_sha256: dict, versions: dict) -> Manifest:
    """Merge a finished episode into the manifest as it is now (other writers may have added to it), warning when
    an episode collected again from its seed differs from its first recording; returns the manifest written."""
    first = first_sha256.get((record.task, record.index))
    if first is not None and first != record.sha256:
        now = package_versions()
        warnings.warn(
            f"{root}: {record.file} was collected again from its seed but its bytes differ from the first "
            f"recording's (sha256 {record.sha256}, was {first}), "
            + ("under the dataset's package versions" if now == versions else
               f"under {now} where the dataset was collected with {versions}"),
            stacklevel=3,
        )
    with dataset_lock(root):
        manifest = Manifest.read(root)
        manifest.add([record])
        manifest.write(root)
    return manifest


def collect(root: str | Path, config: CollectConfig, progress: bool = True, stall_timeout_s: float = 300.0) -> Manifest:
    """Collect (or resume, or extend) the dataset at ``root``.

    Every listed episode file is checked against its manifest record (:func:`check_episode`): one that
    matches is kept (one without a checksum, from an older manifest, gets it); a missing, truncated or altered
    collected episode is recorded again from its seed, the same bytes as the first time (a warning names it,
    and another if the new bytes differ); a damaged agent episode is dropped from the manifest and its file moved
    to ``quarantine/`` (a warning names it). An episode file written before an interruption but not yet in the
    manifest is adopted if it loads; missing episodes and interrupted writes are recorded again. A root that
    already holds a dataset must have the same protocol and exploration settings (a dataset of agent
    episodes alone has no exploration yet and takes this collection's). Agent episodes are kept and never
    counted. Other collectors and recorders may write the same root meanwhile (see
    :func:`gwm_gym.data.dataset.dataset_lock`).

    Args:
        root: dataset directory (created if needed).
        config: the collection.
        progress: show a tqdm bar of frames with frames/s.
        stall_timeout_s: give up when no worker reports a frame for this long, seconds (> 0).

    Returns:
        The manifest as written to ``root/manifest.json``, with other writers' records merged in.

    Raises:
        ValueError: the dataset at ``root`` has another protocol or exploration (names the settings), or
            ``stall_timeout_s`` is not positive.
        RuntimeError: a worker failed (carries its traceback), died, or stalled (the workers are terminated).
    """
    if not stall_timeout_s > 0:
        raise ValueError(f"stall_timeout_s must be > 0, got {stall_timeout_s}")
    root = Path(root)
    with dataset_lock(root):
        manifest, repairs, todo = _prepare(root, config)
        manifest.write(root)
    first_sha256 = {(r.task, r.index): r.sha256 for r in repairs}
    if not todo:
        return manifest
    frames_per_episode = config.capture.for_task(config.tasks[0]).max_episode_steps + 1
    workers, jobs, results = _workers(root, config, todo)
    bar = tqdm(total=len(todo) * frames_per_episode, unit="frame", disable=not progress, desc=f"collect {root.name}")
    start, frames, remaining = time.perf_counter(), 0, len(todo)
    try:
        for worker in workers:
            worker.start()
        last_report = time.monotonic()
        while remaining:
            exit_codes = [w.exitcode for w in workers]  # read first: a worker's reports reach the queue before it exits
            try:
                kind, payload = results.get(timeout=min(1.0, stall_timeout_s))
            except queue.Empty:
                if any(code not in (None, 0) for code in exit_codes) or None not in exit_codes:
                    raise RuntimeError(f"collection worker died (exit codes {exit_codes})") from None
                if time.monotonic() - last_report > stall_timeout_s:
                    raise RuntimeError(
                        f"no frame arrived from the collection workers for {stall_timeout_s:g} s; a worker hangs, "
                        "so the workers were terminated"
                    ) from None
                continue
            last_report = time.monotonic()
            if kind == "error":
                raise RuntimeError(f"collection worker failed:\n{payload}")
            if kind == "frame":
                frames += 1
                bar.update(1)
            else:
                manifest = _record_episode(root, EpisodeRecord(**payload), first_sha256, manifest.versions)
                remaining -= 1
                bar.set_postfix(episodes=len(todo) - remaining, fps=f"{frames / (time.perf_counter() - start):.1f}")
        for worker in workers:
            worker.join()
    finally:
        bar.close()
        for worker in workers:
            if worker.is_alive():
                worker.terminate()
                worker.join()
    return manifest
