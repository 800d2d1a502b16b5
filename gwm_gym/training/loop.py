"""The optimisation loop every training stage shares (:func:`run_stage`): AdamW with a warm-up and cosine schedule,
clipped gradients, progress, TensorBoard scalars, validation and resumable saves, over one process or several.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import torch
from torch import Tensor
from torch.utils.tensorboard import SummaryWriter
from tqdm.auto import tqdm

from gwm_gym.device import autocast
from gwm_gym.distributed import BatchDraw
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.train_state import Checkpoint
from gwm_gym.training.config import StageConfig, TrainConfig

TENSORBOARD_DIR = "tensorboard"
"""the folder of ``<out>`` that holds the run's TensorBoard event files"""
LOG_EVERY = 10
"""training steps between TensorBoard points of the losses, learning rate and steps per second"""


def _schedule(optimizer: torch.optim.Optimizer, stage: StageConfig, step: int) -> None:
    """Set ``optimizer``'s learning rate for ``step`` of ``stage``: a linear warm-up over the first 5 % of its steps,
    then a cosine decay to a tenth of ``stage.lr``."""
    warm = max(1, stage.steps // 20)
    if step < warm:
        factor = (step + 1) / warm
    else:
        factor = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, stage.steps - warm)))
    for group in optimizer.param_groups:
        group["lr"] = stage.lr * factor


def optimizer_step(optimizer: torch.optim.Optimizer, loss: Tensor, params: Sequence[torch.nn.Parameter]) -> None:
    """One step of ``optimizer`` on ``loss``, its gradients clipped to norm 1 over ``params``."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    optimizer.step()


class _StageLoss(torch.nn.Module):
    """A stage's loss as the forward of a module holding what it trains, so DistributedDataParallel can wrap it."""

    def __init__(self, trained: torch.nn.Module, loss_fn: Callable[[BatchDraw], tuple[Tensor, dict]]) -> None:
        super().__init__()
        self.trained = trained
        self.loss_fn = loss_fn

    def forward(self, draw: BatchDraw) -> tuple[Tensor, dict]:
        return self.loss_fn(draw)


def run_stage(
    name: str, model: GaussianWorldModel, trained: torch.nn.Module, stage: StageConfig,
    config: TrainConfig, history: dict, loss_fn: Callable[[BatchDraw], tuple[Tensor, dict]],
    validate: Callable[[], dict[str, float]], checkpoint: Checkpoint,
) -> None:
    """The loop shared by all stages: AdamW, schedule, clipping, progress, validation, resumable saves, a stop at a
    step boundary on request; over several processes (:mod:`gwm_gym.distributed`), each step's gradient is averaged
    over them, the main one alone validates, logs and saves, and all stop at the step that any was asked to."""
    processes = checkpoint.processes
    params = list(trained.parameters())
    optimizer = torch.optim.AdamW(params, lr=stage.lr, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(config.seed * 1000 + len(name))
    step = 0
    resume = checkpoint.resume(name)
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        generator.set_state(resume["generator"])
        step = resume["step"]
    stage_loss = processes.wrap(_StageLoss(trained, loss_fn))
    log = history.setdefault(name, [])
    seconds = history.setdefault("seconds", {})
    before, start = seconds.get(name, 0.0), time.perf_counter()  # time of earlier, interrupted runs included
    main = processes.main
    bar = tqdm(total=stage.steps, initial=step, desc=f"train {name}", disable=not (config.progress and main))
    writer = SummaryWriter(str(checkpoint.path.parent / TENSORBOARD_DIR)) if config.tensorboard and main else None
    since, last = step, time.perf_counter()
    while step < stage.steps:
        if processes.any(checkpoint.stop.requested):  # a boundary: the last step is logged, nothing is pending
            seconds[name] = before + time.perf_counter() - start
            checkpoint.save(model, optimizer, name, step, generator, history)
            raise checkpoint.stop.interrupted(checkpoint.path)
        _schedule(optimizer, stage, step)
        with autocast(processes.device, config.precision):
            loss, terms = stage_loss(BatchDraw(generator, processes, step))
        optimizer_step(optimizer, loss, params)
        step += 1
        bar.update(1)
        logged = step % LOG_EVERY == 0 or step == stage.steps
        saved = step % config.checkpoint_every == 0 or step == stage.steps
        if not (logged or saved):
            continue
        terms = processes.mean({"loss": loss.item(), **terms})  # the whole batch's (every process takes this step)
        loss_value = terms.pop("loss")
        bar.set_postfix({k: f"{v:.4g}" for k, v in terms.items()})
        if writer is not None and logged:
            now = time.perf_counter()
            scalars = {"loss": loss_value, **terms, "lr": optimizer.param_groups[0]["lr"],
                       "steps_per_s": (step - since) / (now - last)}
            for key, value in scalars.items():
                writer.add_scalar(f"{name}/{key}", value, step)
            since, last = step, now
        if saved:
            seconds[name] = before + time.perf_counter() - start
            metrics = validate() if main else {}
            log.append({"step": step, **terms, **metrics})
            if main:
                bar.write(f"{name} step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in log[-1].items()
                                                           if k != "step"))
            if writer is not None:
                for key, value in metrics.items():
                    writer.add_scalar(f"{name}/{key}", value, step)
                writer.flush()
            checkpoint.save(model, optimizer, name, step, generator, history)
    bar.close()
    if writer is not None:
        writer.close()
