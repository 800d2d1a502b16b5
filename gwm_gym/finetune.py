"""``gwm-gym finetune`` and the model updates of ``gwm-gym mbpo``: a world model's dream fine-tuned on real
episodes.

Dimensions: K transition rollout steps, L reward window.

A frame-free state dream (see :func:`~gwm_gym.envs.dream_batch.frames_optional`) runs on the state transition and
the reward head over the state alone, and these are what real episodes without frames can teach: the
:class:`ModelUpdater` trains them with the losses of their ``gwm-gym train`` stages (the transition through its own
predictions over K steps, the reward head on windows of L transitions). Episodes captured with their frames'
latents (an MBPO run in a frame mode) also train the DiT, with its training stage's loss on their windows (teacher
forced, real states as its conditioning). The VAE and the state head stay as they are: a new VAE would change the
meaning of every latent the DiT, the agent's buffers and the dreams hold, and the state head maps those latents to
states that the real episodes already give. Normalising statistics stay too (the transition's, the latents' and the
DiT's target scale: their inputs keep their meaning); only the transition's clamp range widens to the real states
seen.

``gwm-gym finetune --model M --data D`` does this offline on a dataset (the collection format's states, or the run
files an MBPO run writes, :mod:`gwm_gym.data.runs`, whose frames, where they hold them, train the DiT), resumable
from ``<out>/finetune_state.pt`` (saved every ``checkpoint_every`` steps, and at the next step on a stop request:
the command's SIGINT or SIGTERM), and writes the fine-tuned model in the checkpoint format to ``<out>``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

import gwm_gym
from gwm_gym.capture import family_of
from gwm_gym.config_json import check_same_run, json_record, with_defaults
from gwm_gym.data import episode_split, load_runs, open_dataset
from gwm_gym.data.dataset import MANIFEST_NAME
from gwm_gym.data.episode import read_arrays, state_arrays
from gwm_gym.data.runs import BehaviourRun
from gwm_gym.device import resolve_device
from gwm_gym.distributed import BatchDraw, Processes
from gwm_gym.interrupts import StopRequest
from gwm_gym.models.rollout import dynamics_windows
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.resume import resume_free, resume_free_fields
from gwm_gym.train_state import load_state, save_state
from gwm_gym.training.batches import StateRun, TransitionBatches, episode_windows, state_source
from gwm_gym.training.config import TrainConfig
from gwm_gym.training.loop import optimizer_step
from gwm_gym.training.losses import dynamics_loss, reward_batch_loss
from gwm_gym.training.validation import dynamics_validation, reward_validation, transition_validation

STATE_FILE = "finetune_state.pt"


@dataclass
class UpdateConfig:
    """One model update: a gradient step of the state transition, one of the reward head and, once captured episodes
    are given, one of the DiT."""

    lr: float = 1e-4
    """AdamW learning rate of both (constant; a tenth of their training peak, as they start trained)"""
    batch: int = 32
    """transition windows, and reward windows, per step"""
    horizon: int = 8
    """K, open-loop steps of each transition window (``gwm-gym train``'s transition_horizon)"""
    window: int = 32
    """L, transitions of each reward window (``gwm-gym train``'s reward_window)"""
    dynamics_batch: int = 16
    """DiT windows per step, from the captured episodes (0: the DiT stays as it is)"""
    state_noise: float = TrainConfig.state_noise
    """standard deviation of the noise on the DiT's state conditioning (``gwm-gym train``'s)"""

    def __post_init__(self) -> None:
        if min(self.batch, self.horizon, self.window) < 1 or not self.lr > 0:
            raise ValueError(f"need lr > 0 and batch, horizon and window >= 1: {self}")
        if self.dynamics_batch < 0 or self.state_noise < 0:
            raise ValueError(f"need dynamics_batch >= 0 and state_noise >= 0: {self}")


def check_updatable(model: GaussianWorldModel, name: Any) -> None:
    """Raise a ValueError unless ``model`` (shown as ``name``) is a single-task model with a state transition and a
    reward head over the state alone, the parts a frame-free state dream runs on."""
    if len(model.config.tasks) > 1:
        raise ValueError(f"model {name} covers {list(model.config.tasks)}; fine-tuning and the model-based loop update "
                         "single-task models only (train one with `gwm-gym train --task ...`)")
    if model.transition is None or model.config.reward.latent_input:
        raise ValueError(f"model {name} has no state transition with a reward head over the state alone (heads "
                         f"{model.heads}, reward latent_input {model.config.reward.latent_input}); train one with "
                         "`gwm-gym train` (its defaults include both)")


class ModelUpdater:
    """Fine-tunes ``model``'s state transition and state reward head on real state episodes, and its DiT on captured
    ones, in place.

    Args:
        model: a model that passes :func:`check_updatable`.
        config: the update settings.
        seed: seed of the window draws.
    """

    def __init__(self, model: GaussianWorldModel, config: UpdateConfig, seed: int = 0) -> None:
        check_updatable(model, repr(model.config.task))
        self.model, self.config = model, config
        self.modules = {"transition": model.transition, "reward": model.reward_head}
        if config.dynamics_batch:
            self.modules["dynamics"] = model.denoiser
        self.optimizers = {name: torch.optim.AdamW(m.parameters(), lr=config.lr, weight_decay=1e-4)
                           for name, m in self.modules.items()}
        self.generator = torch.Generator().manual_seed(seed)
        self.batches = TransitionBatches([], model.config.dit.action_history, config.horizon)
        self.sources: list = []
        self.windows: list[tuple[Tensor, ...]] = []  # the DiT's windows of each captured episode

    def add(self, runs: Sequence[StateRun]) -> None:
        """Train on ``runs`` from now on as well (the transition's clamp range widens to hold their states)."""
        for run in runs:
            run = run.to(self.model.device)
            self.model.transition.cover(run.obs)
            self.batches.add(run)
            self.sources.append(state_source(run))

    @torch.no_grad()
    def add_frames(self, runs: Sequence[BehaviourRun]) -> None:
        """Train the DiT on the windows of the captured ``runs`` (their latents, start padded as a dream's context)
        from now on as well (nothing without ``dynamics_batch``).

        Raises:
            ValueError: a run holds no frames.
        """
        if self.config.dynamics_batch:
            self.windows += [frame_windows(self.model, run) for run in runs]

    def forget(self, count: int) -> None:
        """Train no more on the ``count`` oldest runs given to :meth:`add`, nor on the ``count`` oldest given to
        :meth:`add_frames` (a loop that keeps its newest episodes alone)."""
        self.batches = TransitionBatches(self.batches.runs[count:], self.model.config.dit.action_history,
                                         self.config.horizon)
        del self.sources[:count], self.windows[:count]

    def step(self) -> dict[str, float]:
        """One gradient step of each module on windows of the runs added so far; returns their losses
        (``transition``: the scaled rollout MSE, ``reward``: symlog MSE plus success BCE, and once captured runs are
        added, ``dynamics``: the DiT's EDM loss).

        Raises:
            ValueError: no run has been added, or none has ``horizon`` steps.
        """
        if not self.sources:
            raise ValueError("no episodes to update the model on; add() some first")
        draw = BatchDraw(self.generator, Processes())
        losses = {"transition": self.batches.loss(self.model.transition, self.config.batch, draw),
                  "reward": reward_batch_loss(self.model, self.sources, self.config.window, self.config.batch,
                                              draw)[0]}
        if self.windows:  # windows drawn uniformly over those of all captured episodes
            batch, ends = self.config.dynamics_batch, np.cumsum([len(w[0]) for w in self.windows])
            pick = draw.indices(int(ends[-1]), batch).numpy()
            episode = np.searchsorted(ends, pick, side="right")
            rows = [(self.windows[e], i - (ends[e] - len(self.windows[e][0]))) for e, i in zip(episode, pick)]
            fields = [torch.stack([w[f][i] for w, i in rows]) for f in range(6)]
            losses["dynamics"] = dynamics_loss(self.model, fields, draw.generators(batch), self.config.state_noise)
        for name, loss in losses.items():
            optimizer_step(self.optimizers[name], loss, list(self.modules[name].parameters()))
        return {name: loss.item() for name, loss in losses.items()}

    def state_dict(self) -> dict[str, Any]:
        """The optimisers and the generator (the weights are the model's)."""
        return {"optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """The optimisers and generator of :meth:`state_dict` (a state saved before the DiT was updated leaves its
        optimiser fresh)."""
        for name, optimizer in self.optimizers.items():
            if name in state["optimizers"]:
                optimizer.load_state_dict(state["optimizers"][name])
        self.generator.set_state(state["generator"])


@torch.no_grad()
def frame_windows(model: GaussianWorldModel, run: BehaviourRun) -> tuple[Tensor, ...]:
    """The DiT's training windows (:func:`~gwm_gym.training.batches.episode_windows`) of a captured episode of the
    model's task, on the model's device.

    Raises:
        ValueError: the run holds no frames.
    """
    if not run.captured:
        raise ValueError("the DiT trains on captured episodes (BehaviourRun.latents); this one holds no frames")
    cfg, device = model.config.dit, model.device
    latents, action = (torch.from_numpy(a).to(device) for a in (run.latents, run.action))
    windows = dynamics_windows(latents[None], action[None], cfg.context_frames, cfg.action_history, padded=True)
    return episode_windows(model, windows, torch.from_numpy(run.anchors).to(device)[None],
                           torch.from_numpy(run.obs).float().to(device), model.config.task)


def captured_windows(model: GaussianWorldModel, runs: Sequence[BehaviourRun]) -> tuple[Tensor, ...]:
    """:func:`frame_windows` of every run, concatenated."""
    return tuple(torch.cat(field) for field in zip(*(frame_windows(model, r) for r in runs)))


@torch.no_grad()
def validation(model: GaussianWorldModel, runs: Sequence[StateRun],
               frames: Sequence[BehaviourRun] = ()) -> dict[str, float]:
    """The transition's open-loop position errors and the reward head's errors on whole episodes ``runs`` (the
    validations of their ``gwm-gym train`` stages), and given captured episodes ``frames``, the DiT's one-step
    latent MSE on their windows (``val_dit_mse``) beside copying the last frame's (``copy_last_mse``)."""
    runs = [r.to(model.device) for r in runs]
    out = {**transition_validation(model.transition, runs, model.config.dit.action_history),
           **reward_validation(model, [state_source(r) for r in runs])}
    if frames:
        dit = dynamics_validation(model, captured_windows(model, frames))
        out.update(val_dit_mse=dit["val_mse"], copy_last_mse=dit["copy_last_mse"])
    return out


def task_runs(data: Path, task: str) -> list[tuple[int, StateRun, BehaviourRun | None]]:
    """``(index, episode, captured)`` of every episode of ``task`` in ``data``: a dataset of the collection format (its
    states, actions, rewards and successes; frames are not read) or a root of run files, where ``captured`` is the
    run with its frames if its file holds them (else None)."""
    if (data / MANIFEST_NAME).is_file():
        dataset = open_dataset(data)
        out = []
        for i, record in enumerate(dataset.records):
            if record.task == task:
                a = read_arrays(dataset.path(i), ("obs", "action", "reward", "success"), state=True)
                target = family_of(task).target_of(state_arrays(a))
                out.append((record.index, StateRun(torch.from_numpy(a["obs"]).float(),
                                                   *(torch.from_numpy(a[k]) for k in ("action", "reward", "success")),
                                                   target=None if target is None else torch.from_numpy(target).float()),
                            None))
        if not out:
            raise FileNotFoundError(f"dataset {data} holds no episodes of {task}")
        return out
    return [(index, StateRun.of(run), run if run.captured else None) for index, run in load_runs(data, task)]


# a resume may change these (a larger ``steps`` extends the run)
@resume_free("out", "threads", "progress", "checkpoint_every", "steps", "device")
@dataclass
class FinetuneConfig:
    """Fine-tune a model's state transition and state reward head on a dataset's real episodes, and its DiT on those
    captured with their frames (resumable)."""

    model: str = "reach-v3"
    """world-model checkpoint path or shipped name"""
    data: Path = Path("runs/data")
    """a dataset root (``gwm-gym collect``) or a root of run files (``<mbpo out>/episodes``)"""
    out: Path | None = None
    """where the fine-tuned model goes (and the resumable state); default runs/models/<task>-finetuned"""
    steps: int = 1000
    """model updates"""
    update: UpdateConfig = field(default_factory=UpdateConfig)
    val_fraction: float = 0.1
    """share of the episodes held out to validate on (by gwm_gym.data.episode_split)"""
    seed: int = 0
    """seed of the split and the window draws"""
    checkpoint_every: int = 250
    """steps between resumable saves (and validations)"""
    threads: int = 1
    """torch CPU threads"""
    device: str = "auto"
    """where the model and the episodes live: auto, cpu, cuda or cuda:N"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self) -> None:
        if self.steps < 1 or self.checkpoint_every < 1 or not 0 < self.val_fraction < 1:
            raise ValueError(f"need steps and checkpoint_every >= 1 and 0 < val_fraction < 1: steps {self.steps}, "
                             f"checkpoint_every {self.checkpoint_every}, val_fraction {self.val_fraction}")


def finetune(config: FinetuneConfig, stop: StopRequest | None = None) -> dict[str, Any]:
    """Fine-tune ``config.model`` on ``config.data`` (resuming a run in ``out``) and save it to ``out``.

    Args:
        config: the run.
        stop: once set, the run saves its state at the next step and raises
            :class:`~gwm_gym.interrupts.Interrupted`.

    Returns:
        ``before`` and ``after`` (the :func:`validation` of the held-out episodes), ``history`` (every
        checkpoint's step, losses and validation), the episode ``split`` and ``out``.

    Raises:
        ValueError: the model cannot be updated (:func:`check_updatable`), ``out`` holds a run with other settings,
            or the data have no held-out or no training episode.
        FileNotFoundError: the data hold no episodes of the model's task.
    """
    model = gwm_gym.load(config.model, device=resolve_device(config.device))
    check_updatable(model, repr(config.model))
    task = model.config.task
    out = Path(config.out) if config.out is not None else Path("runs/models") / f"{task}-finetuned"
    record = json_record(config)
    split = {"train": [], "val": []}
    for index, run, captured in task_runs(Path(config.data), task):
        split[episode_split(task, index, config.val_fraction, config.seed)].append((index, run, captured))
    if not split["train"] or not split["val"]:
        raise ValueError(f"{len(split['train'])} training and {len(split['val'])} held-out episodes of {task} in "
                         f"{config.data}; need at least one of each")
    val = ([r for _, r, _ in split["val"]], [c for _, _, c in split["val"] if c is not None])
    source_sha = model.weights_sha256
    before = validation(model, *val)
    updater = ModelUpdater(model, config.update, config.seed)
    updater.add([r for _, r, _ in split["train"]])
    updater.add_frames([c for _, _, c in split["train"] if c is not None])
    step, history = 0, []
    state = load_state(out / STATE_FILE)  # tensors on the CPU, copied into the model and optimisers where they are
    if state is not None:
        # a setting added after the state was written was at its default then
        check_same_run(with_defaults(state["config"], json_record(FinetuneConfig())), record,
                       resume_free_fields(config), out / STATE_FILE)
    if state is not None:
        model.load_state_dict(state["model"])
        updater.load_state_dict(state["updater"])
        step, history, before = state["step"], state["history"], state["before"]
    # the losses since the last history entry (an interrupted run saved them; a periodic save has none)
    losses: list[dict[str, float]] = state.get("losses", []) if state is not None else []

    def save() -> Path:
        save_state(out / STATE_FILE, {"config": record, "step": step, "model": model.state_dict(),
                                      "updater": updater.state_dict(), "history": history, "before": before,
                                      "losses": losses})
        return out / STATE_FILE

    stop = stop or StopRequest()
    bar = tqdm(total=config.steps, initial=step, desc="finetune", disable=not config.progress)
    with stop.at_boundaries():
        while step < config.steps:
            if stop.requested:
                raise stop.interrupted(save())
            losses.append(updater.step())
            step += 1
            bar.update(1)
            if step % config.checkpoint_every == 0 or step == config.steps:
                mean = {k: sum(d[k] for d in losses) / len(losses) for k in losses[0]}
                history.append({"step": step, **mean, **validation(model, *val)})
                losses.clear()
                bar.write(f"finetune step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in history[-1].items()
                                                                if k != "step"))
                save()
    bar.close()
    split_indices = {k: [i for i, *_ in v] for k, v in split.items()}
    result = {"before": before, "after": history[-1] if history else validation(model, *val), "history": history,
              "split": split_indices, "out": str(out)}
    model.save(out, extra={"finetune": {"config": record, "from_weights_sha256": source_sha, **result}})
    return result
