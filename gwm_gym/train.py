"""``gwm-gym train``: collect (or reuse) a dataset, then train the VAE, the state head, the state transition, the
latent dynamics and the reward head.

Dimensions: E episodes, F frames per episode, N Gaussians, M tokens, C latent channels, T context frames,
A action history, D action dimension, V cameras, H x W pixels.

This module orchestrates; the run's settings are :mod:`gwm_gym.training.config` (re-exported here), the stages
:mod:`gwm_gym.training.stages`, their shared loop :mod:`gwm_gym.training.loop`, and the batches, losses and
validations that fine-tuning shares :mod:`gwm_gym.training.batches`, :mod:`~gwm_gym.training.losses` and
:mod:`~gwm_gym.training.validation`.

Stages run in order and each is resumable: every ``checkpoint_every`` steps the stage's weights, optimiser
and generator state go to ``<out>/train_state.pt`` (written atomically, loaded with ``weights_only=True``),
and a restarted run continues from there, ending with exactly the weights of an uninterrupted run; a stop request
(:mod:`gwm_gym.interrupts`: the command's SIGINT or SIGTERM) saves the state at the next step and stops. The state
records the run's settings and episodes (:mod:`gwm_gym.train_state`); a resume whose settings differ is refused
with the list of differences, and so is a resume on other episodes (a dataset that gained agent episodes, say). The
finished model is ``<out>`` as a checkpoint directory. Every stage's losses, learning rate, steps per second and
validation metrics also go to TensorBoard event files in ``<out>/tensorboard`` (``tensorboard --logdir <out>``).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from gwm_gym.camera import Camera
from gwm_gym.data import CollectConfig, ProtocolConfig, collect, episode_split, open_dataset
from gwm_gym.data.collection import state_episodes
from gwm_gym.data.scenes import EpisodeScenes, TaskScenes, build_task_scenes
from gwm_gym.distributed import Processes
from gwm_gym.interrupts import StopRequest
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.models.world_model_config import WorldModelConfig
from gwm_gym.train_state import STATE_FILE, Checkpoint, check_resume, load_state, run_record, start_over
from gwm_gym.training.batches import StateRun
from gwm_gym.training.config import PRESETS, STAGES, SizePreset, StageConfig, TrainConfig, world_model_config
from gwm_gym.training.loop import TENSORBOARD_DIR
from gwm_gym.training.stages import (
    Split,
    dynamics_stage,
    encode_all,
    fill_bank,
    reward_stage,
    state_stage,
    transition_stage,
    vae_stage,
)

__all__ = ["PRESETS", "STAGES", "STATE_FILE", "TENSORBOARD_DIR", "SizePreset", "StageConfig", "TrainConfig",
           "episode_record", "train", "world_model_config"]


def train(config: TrainConfig, stop: StopRequest | None = None) -> GaussianWorldModel:
    """Run every stage (resuming a previous run in ``config.out``) and save the model there; under torchrun, on
    each of its processes (see :mod:`gwm_gym.distributed`).

    Args:
        config: the run.
        stop: once set, the current stage saves the state at its next step and raises
            :class:`~gwm_gym.interrupts.Interrupted` (on every process at the same step).
    """
    processes = Processes.from_environment(config.device)
    device = processes.device
    if not processes.main:  # the main process alone shows progress
        config = replace(config, progress=False)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / STATE_FILE
    state = load_state(path)  # checked before the collection, which may take long
    if state is not None:
        check_resume(state, config, path, STAGES)
    protocol = ProtocolConfig(max_episode_steps=config.max_episode_steps).resolved(config.task)
    model_config = world_model_config(config, protocol)
    source = _init_source(model_config, config) if config.init is not None and state is None else None
    timings: dict[str, float] = {}
    start = time.perf_counter()
    if processes.main:
        collect(config.data, CollectConfig(tasks=config.run_tasks, episodes=config.episodes, seed=config.seed,
                                           workers=config.workers, capture=protocol, exploration=config.exploration),
                progress=config.progress)
    processes.barrier()
    timings["collect_s"] = time.perf_counter() - start

    start = time.perf_counter()
    scenes, split = _scenes(config, device)
    episodes = {part: episode_record(getattr(split, part), config.run_tasks) for part in ("train", "val")}
    if state is not None and state.get("episodes") != episodes:
        raise ValueError(f"{path} was trained on other episodes of {config.data} (stored vs requested): "
                         f"{state.get('episodes')} vs {episodes}; {start_over(out)}")
    checkpoint = Checkpoint(path, run_record(config), episodes, state, processes, stop or StopRequest())
    timings["scenes_s"] = time.perf_counter() - start

    torch.manual_seed(config.seed)
    camera, background = scenes[0].camera, torch.stack([s.background for s in scenes])  # [K, V, H, W, 3]
    model = GaussianWorldModel(model_config, camera, background, bank_size=0).to(device)
    if state is not None:
        try:
            model.load_state_dict(state["model"])
        except RuntimeError as exc:  # same settings, other code: the weights no longer fit the model
            raise ValueError(f"{path} does not fit this model ({exc}); {start_over(out)}") from exc
    anchors = {(e.task, e.index): model.episode_anchors(e.foreground, e.obs) for e in split.train + split.val}

    history: dict[str, Any] = state["history"] if state else {}
    if source is not None:
        _init_stages(model, source, config.init_stages)
        history["init"] = {"path": str(config.init), "weights_sha256": source.weights_sha256,
                           "stages": list(config.init_stages), "continued": list(config.init_continue)}
        history["done"] = [s for s in config.init_stages if s not in config.init_continue]
    runs = functools.cache(lambda: [run.to(device) for run in _state_runs(config, protocol)])  # made once, if needed
    _run_stages(model, scenes, split, anchors, runs, config, history, checkpoint)

    final = _final_model(model, model_config, camera, background, split.train, anchors, config.bank_size)
    extra = {"training": {"config": asdict(config), "history": history, **timings,
                          "train_episodes": episodes["train"], "val_episodes": episodes["val"]}}
    if processes.main:
        final.save(out, extra=extra)
    processes.barrier()
    return final


def episode_record(episodes: Sequence[EpisodeScenes], tasks: Sequence[str]) -> list[int] | dict[str, list[int]]:
    """The episodes' indices as a run records them: a list for a single-task run, else one list per task."""
    if len(tasks) == 1:
        return [e.index for e in episodes]
    return {task: [e.index for e in episodes if e.task == task] for task in tasks}


def _scenes(config: TrainConfig, device: torch.device) -> tuple[list[TaskScenes], Split]:
    """The scenes of every task of the run on ``device`` (the collected episodes 0 .. episodes - 1 plus every
    recorded agent episode of each), and their training and validation episodes.

    Raises:
        ValueError: the tasks were captured with other cameras, or the split leaves no training or no validation
            episode.
    """
    dataset = open_dataset(config.data)
    scenes = [build_task_scenes(dataset, task, config.scenes, config.progress, collected=config.episodes).to(device)
              for task in config.run_tasks]
    for other in scenes[1:]:
        if other.camera.to_dict() != scenes[0].camera.to_dict():
            raise ValueError(f"{other.task} was captured with other cameras than {config.task}; one model needs one "
                             "set of cameras")
    split = Split([], [])
    for episode in (e for s in scenes for e in s.episodes):
        getattr(split, episode_split(episode.task, episode.index, config.val_fraction, config.seed)).append(episode)
    if not split.train or not split.val:
        raise ValueError(f"{len(split.train)} training and {len(split.val)} validation episodes; collect more")
    return scenes, split


def _run_stages(model: GaussianWorldModel, scenes: list[TaskScenes], split: Split, anchors: dict,
                runs: Callable[[], list[StateRun]], config: TrainConfig, history: dict,
                checkpoint: Checkpoint) -> None:
    """Train every stage of :data:`STAGES` that ``history`` does not record as done, in order, saving the state
    after each; a done VAE stage's latents are encoded again (its normaliser came with the weights)."""
    stages: dict[str, Callable[[], None]] = {
        "vae": lambda: vae_stage(model, scenes, split, anchors, config, history, checkpoint),
        "state": lambda: state_stage(model, split, anchors, config, history, checkpoint),
        "transition": lambda: transition_stage(model, split, runs(), config, history, checkpoint),
        "dynamics": lambda: dynamics_stage(model, split, anchors, config, history, checkpoint),
        "reward": lambda: reward_stage(model, split, anchors, runs(), config, history, checkpoint),
    }
    with checkpoint.stop.at_boundaries():
        for name in STAGES:
            if name in history.get("done", []):
                if name == "vae":  # the normaliser came with the weights (a resumed or an init run)
                    encode_all(model, split, anchors, fit=False)
                continue
            stages[name]()
            history.setdefault("done", []).append(name)
            checkpoint.save(model, None, name, 0, None, history)


def _final_model(model: GaussianWorldModel, model_config: WorldModelConfig, camera: Camera, background: Tensor,
                 train_episodes: list[EpisodeScenes], anchors: dict, bank_size: int) -> GaussianWorldModel:
    """The trained ``model`` with a start bank of ``bank_size`` contexts (at most one per training episode)."""
    final = GaussianWorldModel(model_config, camera, background,
                               bank_size=min(bank_size, len(train_episodes))).to(model.device)
    trained = model.state_dict()  # everything but the start bank, which is filled below
    final.load_state_dict({k: v if k.startswith("bank_") else trained[k] for k, v in final.state_dict().items()})
    fill_bank(final, train_episodes, anchors)
    return final


def _state_runs(config: TrainConfig, protocol: ProtocolConfig) -> list[StateRun]:
    """The run's capture-free state episodes (``config.state_episodes`` of each task)."""
    out = []
    for index, task in enumerate(config.run_tasks if config.state_episodes else ()):
        collect_config = CollectConfig(tasks=(task,), episodes=config.state_episodes, seed=config.seed,
                                       capture=protocol, exploration=config.state_exploration)
        out += [StateRun.of(r, index) for r in state_episodes(task, collect_config, config.progress)]
    return out


# ------------------------------------------------------------------------------------------- init


STAGE_PARTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "vae": (("vae", "normalizer"), ("task", "tasks", "vae", "scenes")),
    "state": (("state_head",), ("state",)),
    "transition": (("transition",), ("tasks", "transition")),
    "dynamics": (("denoiser", "delta_normalizer"), ("tasks", "dit", "edm", "residual", "delta_context")),
    "reward": (("reward_head",), ("tasks", "reward")),
}
"""per stage: the model's modules it trains, and the ``WorldModelConfig`` fields that shape them"""


def _init_source(model_config: WorldModelConfig, config: TrainConfig) -> GaussianWorldModel:
    """Checkpoint ``config.init``, checked (before any collection or scene building) to hold the stages
    ``config.init_stages`` with the settings of this run's ``model_config``.

    Raises:
        ValueError: the checkpoint's settings of a stage to take differ from this run's (its weights would not fit
            or would mean something else); the message names the field.
    """
    source = GaussianWorldModel.load(config.init)
    for stage in config.init_stages:
        for name in STAGE_PARTS[stage][1]:
            if getattr(source.config, name) != getattr(model_config, name):
                raise ValueError(f"--init {config.init} has another {name} than this run, so its {stage} stage "
                                 f"cannot be taken: {getattr(source.config, name)} vs {getattr(model_config, name)}")
    return source


def _init_stages(model: GaussianWorldModel, source: GaussianWorldModel, stages: Sequence[str]) -> None:
    """Copy the modules of ``stages`` from ``source`` into ``model`` (see :func:`_init_source`)."""
    for stage in stages:
        for name in STAGE_PARTS[stage][0]:
            if getattr(model, name) is not None:
                getattr(model, name).load_state_dict(getattr(source, name).state_dict())
