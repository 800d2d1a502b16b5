"""The training stages of a world model, in the order they run: each fits its normalisers, builds its batches and
validation from the run's episodes and trains its network in :func:`~gwm_gym.training.loop.run_stage`; then the
start bank of the finished model (:func:`fill_bank`).

Dimensions: E episodes, F frames per episode, N Gaussians, M tokens, C latent channels, T context frames,
A action history, V cameras, H x W pixels.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from gwm_gym.capture import family_of
from gwm_gym.data.scenes import EpisodeScenes, TaskScenes
from gwm_gym.distributed import BatchDraw
from gwm_gym.metrics import psnr
from gwm_gym.models.state import position_errors
from gwm_gym.models.vae import VAELossConfig, vae_loss
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.render import RenderOutput
from gwm_gym.splats import Gaussians
from gwm_gym.train_state import Checkpoint
from gwm_gym.training.batches import (
    RewardSource,
    StateRun,
    TransitionBatches,
    dynamics_condition,
    episode_windows,
    padded_windows,
    state_source,
)
from gwm_gym.training.config import TrainConfig
from gwm_gym.training.loop import run_stage
from gwm_gym.training.losses import dynamics_loss, reward_batch_loss
from gwm_gym.training.validation import dynamics_validation, reward_validation, transition_validation


@dataclass
class Split:
    """Training and validation episodes of the run's scenes (of every task)."""

    train: list[EpisodeScenes]
    val: list[EpisodeScenes]


_GAP = object()
"""what :func:`in_turn` fills the shorter groups with"""


def in_turn(groups: Sequence[Sequence[Any]]) -> list[Any]:
    """The groups' items taken one from each group in turn (the first of every group, then the second, ...)."""
    return [item for turn in itertools.zip_longest(*groups, fillvalue=_GAP) for item in turn if item is not _GAP]


def vae_stage(model: GaussianWorldModel, scenes: list[TaskScenes], split: Split, anchors: dict,
              config: TrainConfig, history: dict, checkpoint: Checkpoint) -> None:
    """Train the VAE on training frames (with ``vae_temporal``, frames and their successors, paired), validated by
    the Chamfer distance and PSNR of up to 16 held-out frames; then encode every frame (:func:`encode_all`)."""
    loss_config = VAELossConfig(temporal_weight=config.vae_temporal, foreground_weight=config.vae_foreground,
                                render=config.scenes.render)
    frames = [(e, t) for e in split.train for t in range(e.foreground.shape[0])]
    firsts = [(e, t) for e in split.train for t in range(e.foreground.shape[0] - 1)]  # frames with a successor
    # up to 16 frames, every 20th of the held-out episodes taken task by task in turn
    val_frames = in_turn([[(e, t) for e in split.val if e.task == s.task for t in range(0, e.foreground.shape[0], 20)]
                          for s in scenes])[:16]
    camera, background = scenes[0].camera, {s.task: s.background for s in scenes}

    def batch(items: list[tuple[EpisodeScenes, int]]) -> tuple[Gaussians, Tensor, Tensor, RenderOutput]:
        g = Gaussians.unpack(torch.stack([e.foreground[t] for e, t in items]))
        # with hand tokens, their anchors at each frame's hand
        a = torch.stack([model.frame_anchors(anchors[e.task, e.index], e.obs[t].float()) for e, t in items])
        rgb = torch.stack([e.rgb[t] for e, t in items]).float() / 255
        depth = torch.stack([e.depth[t] for e, t in items])
        bg = torch.stack([background[e.task] for e, _ in items])
        return g, a, bg, RenderOutput(rgb=rgb, depth=depth, alpha=torch.ones_like(depth))

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        size, pairs = config.vae_stage.batch, None
        if config.vae_temporal > 0:
            half = draw.indices(len(firsts), size // 2).tolist()
            items = [firsts[i] for i in half]
            items += [(e, t + 1) for e, t in items]
            rows = torch.arange(len(half))
            pairs = torch.stack([rows, rows + len(half)], dim=1)  # row i and its successor, len(half) rows later
            noise = draw.generators(size // 2) + draw.generators(size // 2)
        else:
            items = [frames[i] for i in draw.indices(len(frames), size).tolist()]
            noise = draw.generators(size)
        g, a, bg, target = batch(items)
        out = vae_loss(model.vae, g, camera, noise, loss_config, anchors=a, background=bg, target=target, pairs=pairs)
        logs = {"chamfer": out.chamfer.item(), "l1": out.render.item(), "kl": out.kl.item()}
        return out.total, logs | ({"temporal": out.temporal.item()} if pairs is not None else {})

    @torch.no_grad()
    def validate() -> dict[str, float]:
        g, a, bg, target = batch(val_frames)
        out = vae_loss(model.vae, g, camera, None, loss_config, anchors=a, background=bg, target=target)
        val_psnr = psnr(out.prediction.rgb.clamp(0, 1), target.rgb).mean().item()
        return {"val_chamfer": out.chamfer.item(), "val_psnr": val_psnr}

    run_stage("vae", model, model.vae, config.vae_stage, config, history, loss_fn, validate, checkpoint)
    encode_all(model, split, anchors)


@torch.no_grad()
def encode_all(model: GaussianWorldModel, split: Split, anchors: dict, fit: bool = True) -> None:
    """Posterior means of every frame (``episode.latents``, raw), and the normaliser fitted on training ones
    (``fit``)."""
    model.eval()
    for episode in split.train + split.val:
        episode.latents = model.encode_frames(episode.foreground, anchors[episode.task, episode.index],
                                              obs=episode.obs.float())
    if fit:
        model.normalizer.fit(torch.cat([e.latents for e in split.train]))
    model.train()


def state_stage(model: GaussianWorldModel, split: Split, anchors: dict, config: TrainConfig,
                history: dict, checkpoint: Checkpoint) -> None:
    """Regress each frame's current state (``obs[:, :18]``) from its latents, the VAE frozen; validated by the
    hand and object position errors (cm) on held-out episodes, beside those of the constant training mean."""
    head = model.state_head
    if head is None:  # state_stage.steps == 0: a model without a state head
        return

    def frames(episodes: list[EpisodeScenes]) -> tuple[Tensor, Tensor, Tensor]:
        x = torch.cat([model.normalizer.normalize(e.latents) for e in episodes])
        pos = torch.cat([anchors[e.task, e.index].expand(len(e.latents), -1, -1) for e in episodes])
        return x, pos, torch.cat([e.obs[:, model.layout.current] for e in episodes])

    train_f, val_f = frames(split.train), frames(split.val)
    head.fit(train_f[2])

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        pick = draw.indices(len(train_f[0]), config.state_stage.batch)
        loss = head.loss(*(f[pick] for f in train_f))
        return loss, {"state_mse": loss.item()}

    @torch.no_grad()
    def validate() -> dict[str, float]:
        x, pos, real = val_f
        hand, obj = position_errors(head(x, pos), real, model.layout)
        const_hand, const_obj = position_errors(head.mean.expand_as(real), real, model.layout)
        return {"val_hand_cm": hand.mean().item(), "val_object_cm": obj.mean().item(),
                "const_hand_cm": const_hand.mean().item(), "const_object_cm": const_obj.mean().item()}

    run_stage("state", model, head, config.state_stage, config, history, loss_fn, validate, checkpoint)


def transition_stage(model: GaussianWorldModel, split: Split, runs: list[StateRun], config: TrainConfig,
                     history: dict, checkpoint: Checkpoint) -> None:
    """Train the state transition on the real training episodes and the capture-free state episodes ``runs``
    through its own predictions over ``transition_horizon`` steps; validated by the
    hand and object position errors (cm) of open-loop rollouts of held-out episodes from their first frame, at 1,
    10 and 25 steps, beside those of the start state held constant."""
    transition = model.transition
    if transition is None:  # transition_stage.steps == 0
        return
    A, K = model.config.dit.action_history, config.transition_horizon
    if transition.config.hand_target:
        repeat = int(model.config.protocol["action_repeat"])
        transition.set_hand_target([family_of(task).hand_target(task, repeat) for task in model.config.tasks])
    training = [StateRun(e.obs.float(), e.action, e.reward, e.success, model.task_index(e.task), e.target)
                for e in split.train] + list(runs)
    transition.fit(torch.cat([r.obs[:-1] for r in training]), torch.cat([r.obs[1:] for r in training]))
    batches = TransitionBatches(training, A, K)

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        loss = batches.loss(transition, config.transition_stage.batch, draw)
        return loss, {"rollout_mse": loss.item()}

    val = [StateRun(e.obs.float(), e.action, e.reward, e.success, model.task_index(e.task), e.target)
           for e in split.val]

    def validate() -> dict[str, float]:
        return transition_validation(transition, val, A)

    run_stage("transition", model, transition, config.transition_stage, config, history,
              loss_fn, validate, checkpoint)


def dynamics_stage(model: GaussianWorldModel, split: Split, anchors: dict, config: TrainConfig,
                   history: dict, checkpoint: Checkpoint) -> None:
    """Train the DiT on every (padded) window of the training episodes; with a state transition it is conditioned on
    the real states of the last context frame and the target frame (window t: observations t and t + 1), with
    ``state_noise`` added, and validated on the real ones."""

    def windows(episodes: list[EpisodeScenes]) -> tuple[Tensor, ...]:
        parts = [episode_windows(model, padded_windows(model, e), anchors[e.task, e.index], e.obs.float(), e.task)
                 for e in episodes]
        return tuple(torch.cat(field) for field in zip(*parts))

    with torch.no_grad():
        train_w, val_w = windows(split.train), windows(split.val)
        model.delta_normalizer.fit(train_w[2] - train_w[0][:, -1])
    rollout = config.dynamics_rollout

    @torch.no_grad()
    def own_context(first: Tensor, generators: list[torch.Generator]) -> Tensor:
        """The context of windows ``first + R`` as the DiT's own R-step rollout from window ``first`` draws it."""
        ctx = train_w[0][first]
        for k in range(rollout):
            _, act, _, pos, states, task, _ = (w[first + k] for w in train_w)
            cond = dynamics_condition(model, states, task, config.state_noise, generators)
            frame = model.predict(ctx, act, pos, generators, cond.get("states"), task=task, points=cond.get("points"))
            ctx = torch.cat([ctx[:, 1:], frame[:, None]], dim=1)
        return ctx

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        batch = config.dynamics_stage.batch
        pick = draw.indices(len(train_w[0]), batch)
        generators = draw.generators(batch)
        ctx, act, target, pos, states, task, frame = (w[pick] for w in train_w)
        if rollout and 2 * draw.step >= config.dynamics_stage.steps:
            # the even rows of the global batch that lie far enough into their episode
            row = torch.arange(batch, device=pick.device)[draw.processes.rows(batch)]
            own = ((row % 2 == 0) & (frame >= rollout)).nonzero().flatten().tolist()
            if own:
                ctx = ctx.clone()
                ctx[own] = own_context(pick[own] - rollout, [generators[i] for i in own])
        loss = dynamics_loss(model, (ctx, act, target, pos, states, task), generators, config.state_noise)
        return loss, {"edm": loss.item()}

    def validate() -> dict[str, float]:
        return dynamics_validation(model, [w[::7][:256] for w in val_w])

    run_stage("dynamics", model, model.denoiser, config.dynamics_stage, config, history,
              loss_fn, validate, checkpoint)


def reward_stage(model: GaussianWorldModel, split: Split, anchors: dict, runs: list[StateRun], config: TrainConfig,
                 history: dict, checkpoint: Checkpoint) -> None:
    """Train the reward head on windows of real transitions; a head that takes the state observation gets it as
    the dream gives it: with a state transition the real observations (which the transition predicts), without
    one the state head's predictions from the true latents and the episode's real goal. A head that reads the
    observations alone (no ``latent_input``) trains on the state episodes ``runs`` as well."""
    L, latent_input = config.reward_window, model.config.reward.latent_input
    observed: dict[tuple[str, int], Tensor] = {}
    if model.config.reward.state_dim:
        with torch.no_grad():
            for e in split.train + split.val:
                x = model.normalizer.normalize(e.latents)
                key = e.task, e.index
                observed[key] = e.obs.float() if model.transition is not None else model.observations(
                    x[None], anchors[key][None], e.obs[:1, model.layout.goal])[0]

    def source(e: EpisodeScenes) -> RewardSource:
        """The episode as a :data:`RewardSource`."""
        key = e.task, e.index
        x = model.normalizer.normalize(e.latents) if latent_input else None
        return (x, anchors[key] if latent_input else None, observed.get(key), e.action, e.reward, e.success,
                model.task_index(e.task))

    train_sources, val_sources = [source(e) for e in split.train], [source(e) for e in split.val]
    if not latent_input:
        train_sources += [state_source(r) for r in runs]

    def loss_fn(draw: BatchDraw) -> tuple[Tensor, dict]:
        total, mse, bce = reward_batch_loss(model, train_sources, L, config.reward_stage.batch, draw)
        return total, {"symlog_mse": mse.item(), "bce": bce.item()}

    def validate() -> dict[str, float]:
        return reward_validation(model, val_sources)

    run_stage("reward", model, model.reward_head, config.reward_stage, config, history,
              loss_fn, validate, checkpoint)


@torch.no_grad()
def fill_bank(model: GaussianWorldModel, episodes: list[EpisodeScenes], anchors: dict) -> None:
    """Start contexts: each episode's first frame repeated T times, no past actions, and its real observation
    (with a state head) and task (with several), the tasks taken in turn.

    ``bank_rewards`` is the dream's first previous-reward input r_-1 of the reward head; a frame-0 start has had
    no step, and training feeds 0 there (see :func:`reward_stage`), so 0 is the right value, not a missing one.
    """
    T = model.config.dit.context_frames
    turns = in_turn([[e for e in episodes if e.task == task] for task in model.config.tasks])
    for k, episode in enumerate(turns[: model.bank_latents.shape[0]]):
        x0 = model.normalizer.normalize(episode.latents[0])
        model.bank_latents[k] = x0.expand(T, -1, -1)
        model.bank_anchors[k] = anchors[episode.task, episode.index]
        model.bank_actions[k] = 0  # the zero actions before a start that training's padded windows use
        model.bank_rewards[k] = 0
        model.bank_rgb[k] = episode.rgb[0, 0]
        if model.state_head is not None:
            model.bank_obs[k] = episode.obs[0]
        if len(model.config.tasks) > 1:
            model.bank_tasks[k] = model.task_index(episode.task)
        if model.config.carry_hand:
            model.bank_carried[k] = model.carried_splats(episode.foreground[:1], episode.obs[:1].float())[0]
        if model.hand_target:
            model.bank_targets[k] = episode.target[0]
