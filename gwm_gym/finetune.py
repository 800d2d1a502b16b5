"""``gwm-gym finetune`` and the model updates of ``gwm-gym mbpo``: a world model's state dream fine-tuned on real
episodes.

Dimensions: K transition rollout steps, L reward window.

A frame-free state dream (see :func:`~gwm_gym.envs.dream_batch.frames_optional`) runs on the state transition and
the reward head over the state alone, and these are what real episodes without frames can teach: the
:class:`ModelUpdater` trains them with the losses of their ``gwm-gym train`` stages (the transition through its own
predictions over K steps, the reward head on windows of L transitions). The VAE, the state head and the DiT stay as
they are: they learn from frames, which capture-free episodes do not hold. The transition's normalising statistics
stay too (its inputs keep their meaning); only its clamp range widens to the real states seen.

``gwm-gym finetune --model M --data D`` does this offline on a dataset (the collection format's states, or the run
files an MBPO run writes, :mod:`gwm_gym.data.runs`), resumable from ``<out>/finetune_state.pt``, and writes the
fine-tuned model in the checkpoint format to ``<out>``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

import gwm_gym
from gwm_gym.atomic import write_atomic
from gwm_gym.config_json import check_same_run, json_record
from gwm_gym.data import episode_split, load_runs, open_dataset
from gwm_gym.data.dataset import MANIFEST_NAME
from gwm_gym.data.episode import read_arrays
from gwm_gym.device import resolve_device
from gwm_gym.distributed import BatchDraw, Processes
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.train import (
    StateRun,
    TransitionBatches,
    optimizer_step,
    reward_batch_loss,
    reward_validation,
    state_source,
    transition_validation,
)
from gwm_gym.train_state import load_state

STATE_FILE = "finetune_state.pt"
RESUME_FREE = ("out", "threads", "progress", "checkpoint_every", "steps", "device")
"""settings a resume may change (a larger ``steps`` extends the run)"""


@dataclass
class UpdateConfig:
    """One model update: a gradient step of the state transition and one of the reward head."""

    lr: float = 1e-4
    """AdamW learning rate of both (constant; a tenth of their training peak, as they start trained)"""
    batch: int = 32
    """transition windows, and reward windows, per step"""
    horizon: int = 8
    """K, open-loop steps of each transition window (``gwm-gym train``'s transition_horizon)"""
    window: int = 32
    """L, transitions of each reward window (``gwm-gym train``'s reward_window)"""

    def __post_init__(self) -> None:
        if min(self.batch, self.horizon, self.window) < 1 or not self.lr > 0:
            raise ValueError(f"need lr > 0 and batch, horizon and window >= 1: {self}")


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
    """Fine-tunes ``model``'s state transition and state reward head on real state episodes, in place.

    Args:
        model: a model that passes :func:`check_updatable`.
        config: the update settings.
        seed: seed of the window draws.
    """

    def __init__(self, model: GaussianWorldModel, config: UpdateConfig, seed: int = 0) -> None:
        check_updatable(model, repr(model.config.task))
        self.model, self.config = model, config
        self.modules = {"transition": model.transition, "reward": model.reward_head}
        self.optimizers = {name: torch.optim.AdamW(m.parameters(), lr=config.lr, weight_decay=1e-4)
                           for name, m in self.modules.items()}
        self.generator = torch.Generator().manual_seed(seed)
        self.batches = TransitionBatches([], model.config.dit.action_history, config.horizon)
        self.sources: list = []

    def add(self, runs: Sequence[StateRun]) -> None:
        """Train on ``runs`` from now on as well (the transition's clamp range widens to hold their states)."""
        for run in runs:
            run = run.to(self.model.device)
            self.model.transition.cover(run.obs)
            self.batches.add(run)
            self.sources.append(state_source(run))

    def step(self) -> dict[str, float]:
        """One gradient step of each module on windows of the runs added so far; returns their losses
        (``transition``: the scaled rollout MSE, ``reward``: symlog MSE plus success BCE).

        Raises:
            ValueError: no run has been added, or none has ``horizon`` steps.
        """
        if not self.sources:
            raise ValueError("no episodes to update the model on; add() some first")
        draw = BatchDraw(self.generator, Processes())
        losses = {"transition": self.batches.loss(self.model.transition, self.config.batch, draw),
                  "reward": reward_batch_loss(self.model, self.sources, self.config.window, self.config.batch,
                                              draw)[0]}
        for name, loss in losses.items():
            optimizer_step(self.optimizers[name], loss, list(self.modules[name].parameters()))
        return {name: loss.item() for name, loss in losses.items()}

    def state_dict(self) -> dict[str, Any]:
        """The optimisers and the generator (the weights are the model's)."""
        return {"optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name, optimizer in self.optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
        self.generator.set_state(state["generator"])


def validation(model: GaussianWorldModel, runs: Sequence[StateRun]) -> dict[str, float]:
    """The transition's open-loop position errors and the reward head's errors on whole episodes ``runs`` (the
    validations of their ``gwm-gym train`` stages)."""
    runs = [r.to(model.device) for r in runs]
    return {**transition_validation(model.transition, runs, model.config.dit.action_history),
            **reward_validation(model, [state_source(r) for r in runs])}


def task_runs(data: Path, task: str) -> list[tuple[int, StateRun]]:
    """``(index, episode)`` of every episode of ``task`` in ``data``: a dataset of the collection format (its
    states, actions, rewards and successes; frames are not read) or a root of run files."""
    if (data / MANIFEST_NAME).is_file():
        dataset = open_dataset(data)
        out = []
        for i, record in enumerate(dataset.records):
            if record.task == task:
                a = read_arrays(dataset.path(i), ("obs", "action", "reward", "success"))
                out.append((record.index, StateRun(torch.from_numpy(a["obs"]).float(),
                                                   *(torch.from_numpy(a[k]) for k in ("action", "reward", "success")))))
        if not out:
            raise FileNotFoundError(f"dataset {data} holds no episodes of {task}")
        return out
    return [(index, StateRun.of(run)) for index, run in load_runs(data, task)]


@dataclass
class FinetuneConfig:
    """Fine-tune a model's state transition and state reward head on a dataset's real episodes (resumable)."""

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


def finetune(config: FinetuneConfig) -> dict[str, Any]:
    """Fine-tune ``config.model`` on ``config.data`` (resuming a run in ``out``) and save it to ``out``.

    Returns:
        ``before`` and ``after`` (the :func:`validation` of the held-out episodes), ``history`` (every
        checkpoint's step, losses and validation), the episode ``split`` and ``out``.

    Raises:
        ValueError: the model cannot be updated (:func:`check_updatable`), ``out`` holds a run with other settings,
            or the data have no held-out or no training episode.
        FileNotFoundError: the data hold no episodes of the model's task.
    """
    torch.set_num_threads(config.threads)
    model = gwm_gym.load(config.model, device=resolve_device(config.device))
    check_updatable(model, repr(config.model))
    task = model.config.task
    out = Path(config.out) if config.out is not None else Path("runs/models") / f"{task}-finetuned"
    record = json_record(config)
    runs = task_runs(Path(config.data), task)
    split = {"train": [], "val": []}
    for index, run in runs:
        split[episode_split(task, index, config.val_fraction, config.seed)].append((index, run))
    if not split["train"] or not split["val"]:
        raise ValueError(f"{len(split['train'])} training and {len(split['val'])} held-out episodes of {task} in "
                         f"{config.data}; need at least one of each")
    val = [r for _, r in split["val"]]
    source_sha = model.weights_sha256
    before = validation(model, val)
    updater = ModelUpdater(model, config.update, config.seed)
    updater.add([r for _, r in split["train"]])
    step, history = 0, []
    state = load_state(out / STATE_FILE)  # tensors on the CPU, copied into the model and optimisers where they are
    if state is not None:
        check_same_run(state["config"], record, RESUME_FREE, out / STATE_FILE)
    if state is not None:
        model.load_state_dict(state["model"])
        updater.load_state_dict(state["updater"])
        step, history, before = state["step"], state["history"], state["before"]
    bar = tqdm(total=config.steps, initial=step, desc="finetune", disable=not config.progress)
    losses: list[dict[str, float]] = []
    while step < config.steps:
        losses.append(updater.step())
        step += 1
        bar.update(1)
        if step % config.checkpoint_every == 0 or step == config.steps:
            mean = {k: sum(d[k] for d in losses) / len(losses) for k in losses[0]}
            history.append({"step": step, **mean, **validation(model, val)})
            losses.clear()
            bar.write(f"finetune step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in history[-1].items()
                                                            if k != "step"))
            state = {"config": record, "step": step, "model": model.state_dict(), "updater": updater.state_dict(),
                     "history": history, "before": before}
            write_atomic(out / STATE_FILE, lambda f, state=state: torch.save(state, f))
    bar.close()
    split_indices = {k: [i for i, _ in v] for k, v in split.items()}
    result = {"before": before, "after": history[-1] if history else validation(model, val), "history": history,
              "split": split_indices, "out": str(out)}
    model.save(out, extra={"finetune": {"config": record, "from_weights_sha256": source_sha, **result}})
    return result
