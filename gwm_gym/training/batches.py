"""The batches of the training stages and of their fine-tuning: episodes as tensors, the windows each network
trains on and the inputs it is conditioned on.

Dimensions: B batch, L transitions (or frames) of an episode, K transition rollout steps, A action history,
D action dimension, S state dims, M tokens, C latent channels, T context frames, N windows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from gwm_gym.data.runs import BehaviourRun
from gwm_gym.data.scenes import EpisodeScenes
from gwm_gym.distributed import BatchDraw
from gwm_gym.models.noise import Generators, normal
from gwm_gym.models.reward import RewardOutput
from gwm_gym.models.rollout import context_window, dynamics_windows
from gwm_gym.models.transition import StateTransition
from gwm_gym.models.world_model import GaussianWorldModel


@dataclass
class StateRun:
    """One capture-free state episode as tensors: ``obs [T + 1, S]`` float32, ``action [T, D]``, ``reward [T]``,
    ``success [T]`` bool, ``task``, the index of its task among the model's, and ``target [T + 1, 3]`` float32, the
    hand's target at each frame (:class:`~gwm_gym.capture.HandTarget`; None where the run has none)."""

    obs: Tensor
    action: Tensor
    reward: Tensor
    success: Tensor
    task: int = 0
    target: Tensor | None = None

    @classmethod
    def of(cls, run: BehaviourRun, task: int = 0) -> StateRun:
        """``run``'s arrays as tensors (of the model's task ``task``)."""
        return cls(*(torch.from_numpy(a) for a in (run.obs.astype("float32"), run.action, run.reward, run.success)),
                   task=task, target=None if run.target is None else torch.from_numpy(run.target).float())

    def to(self, device: torch.device | str) -> StateRun:
        """The episode on ``device``."""
        return StateRun(*(t.to(device) for t in (self.obs, self.action, self.reward, self.success)), task=self.task,
                        target=None if self.target is None else self.target.to(device))


def action_histories(action: Tensor, action_history: int) -> Tensor:
    """``[L, A, D]``: the actions a_{t-A+1..t} each transition t of an episode's ``action [L, D]`` is conditioned
    on, zero actions before its start (the alignment of :func:`~gwm_gym.models.rollout.context_window`)."""
    t = torch.arange(action.shape[0])
    _, past = context_window(torch.arange(action.shape[0] + 1), action, t, 1, action_history)
    return torch.cat([past, action[:, None]], dim=1)


class TransitionBatches:
    """Batches of ``horizon``-step open-loop windows of state episodes for the transition's rollout loss.

    Args:
        runs: the episodes.
        action_history: A, the actions each transition is conditioned on.
        horizon: K.
    """

    def __init__(self, runs: Sequence[StateRun], action_history: int, horizon: int) -> None:
        self.action_history, self.horizon = action_history, horizon
        self.runs: list[StateRun] = []
        self.histories: list[Tensor] = []
        self.windows: list[tuple[int, int]] = []
        for run in runs:
            self.add(run)

    def add(self, run: StateRun) -> None:
        """Draw windows from ``run`` as well."""
        self.windows += [(len(self.runs), t) for t in range(run.action.shape[0] - self.horizon + 1)]
        self.runs.append(run)
        self.histories.append(action_histories(run.action, self.action_history))

    def loss(self, transition: StateTransition, batch: int, draw: BatchDraw) -> Tensor:
        """:meth:`~gwm_gym.models.transition.StateTransition.rollout_loss` of this process's rows of ``batch``
        windows drawn by ``draw``.

        Raises:
            ValueError: no episode has ``horizon`` steps.
        """
        K = self.horizon
        if not self.windows:
            raise ValueError(f"no training episode has transition_horizon={K} steps; lower --transition-horizon")
        pick = draw.indices(len(self.windows), batch).tolist()
        obs, histories, targets, tasks, hand_targets = [], [], [], [], []
        for i in pick:
            index, t = self.windows[i]
            o = self.runs[index].obs
            obs.append(o[t])
            histories.append(self.histories[index][t : t + K])
            targets.append(o[t + 1 : t + K + 1])
            tasks.append(self.runs[index].task)
            if transition.config.hand_target:
                hand_targets.append(run_target(self.runs[index])[t])
        task = torch.tensor(tasks, device=obs[0].device)
        return transition.rollout_loss(torch.stack(obs), torch.stack(histories), torch.stack(targets), task,
                                       torch.stack(hand_targets) if hand_targets else None)


def run_target(run: StateRun) -> Tensor:
    """``run``'s hand targets, refused where it has none (a run recorded before they were, or of a family without
    them) and a transition that tracks them needs them."""
    if run.target is None:
        raise ValueError("this state transition tracks the hand's target (hand_target), and a training or held-out "
                         "episode has none recorded: collect its data again with this gwm_gym, or train without "
                         "--transition-hand-target")
    return run.target


RewardSource = tuple[Tensor | None, Tensor | None, Tensor | None, Tensor, Tensor, Tensor, int]
"""``(latents, anchors, observations, actions, rewards, successes, task)`` of one episode, None where the head reads
nothing (``task``: the index of its task among the model's)"""


def state_source(run: StateRun) -> RewardSource:
    """A state episode as the source of a reward head over the state alone."""
    return None, None, run.obs, run.action, run.reward, run.success, run.task


def reward_windows(model: GaussianWorldModel, sources: Sequence[RewardSource], starts: Sequence[int],
                   length: int) -> tuple[RewardOutput, Tensor, Tensor]:
    """The reward head over ``length`` transitions of each source from its start (the LSTM starting afresh), with
    the true rewards and successes ``[B, length]``."""
    columns: list[list] = [[] for _ in range(7)]
    for (x, pos, obs, action, reward, success, _), t in zip(sources, starts):
        frames, steps = slice(t, t + length + 1), slice(t, t + length)
        previous = torch.cat([reward.new_zeros(1), reward[:-1]])[steps]
        row = (None if x is None else x[frames], pos, None if obs is None else obs[frames], action[steps],
               previous, reward[steps], success[steps])
        for column, value in zip(columns, row):
            column.append(value)
    x, pos, obs, action, previous, reward, success = (None if c[0] is None else torch.stack(c) for c in columns)
    task = torch.tensor([src[6] for src in sources], device=action.device)
    return model.reward_head(x, action, previous, pos, observation=obs, task=task), reward, success


def padded_windows(model: GaussianWorldModel, episode: EpisodeScenes) -> tuple[Tensor, Tensor, Tensor]:
    """Dynamics windows of one episode, including its start: frame 0 repeated and zero actions before it,
    exactly the context a dream gets after a reset (see :func:`~gwm_gym.models.rollout.context_window`)."""
    cfg = model.config.dit
    x = model.normalizer.normalize(episode.latents)
    return dynamics_windows(x[None], episode.action[None], cfg.context_frames, cfg.action_history, padded=True)


def episode_windows(model: GaussianWorldModel, windows: tuple[Tensor, Tensor, Tensor], anchors: Tensor, obs: Tensor,
                    task: str) -> tuple[Tensor, ...]:
    """The DiT's training windows of one episode of ``task``: its padded ``windows`` (context, actions and target,
    :func:`padded_windows`), its token ``anchors [1, M, 3]`` and its real states ``obs [L + 1, S]``, as ``(context,
    actions, target, positions [N, M, 3], states [N, 2, S], task [N], frame [N])``; window t's states are
    observations t and t + 1, and its frame is t, the last context frame's index."""
    ctx, act, target = windows
    n = len(ctx)
    return (ctx, act, target, anchors.expand(n, -1, -1), torch.stack([obs[:-1], obs[1:]], dim=1),
            torch.full((n,), model.task_index(task), device=ctx.device), torch.arange(n, device=ctx.device))


def dynamics_condition(model: GaussianWorldModel, states: Tensor, task: Tensor, noise: float = 0.0,
                       generator: Generators | None = None) -> dict[str, Tensor]:
    """The DiT's conditioning of windows of tasks ``task [N]``: with a state transition, on the states ``[N, 2, S]``
    of the last context frame and the target frame, with ``noise`` (a standard deviation) added."""
    cond = {"task": task} if model.config.dit.num_tasks > 0 else {}
    if model.transition is None:
        return cond
    if noise:
        states = states + noise * normal(states.shape, generator).to(states)
    cond["states"] = model.dynamics_states(states[:, 0], states[:, 1])
    points = model.dynamics_points(states[:, 0], states[:, 1])
    if points is not None:
        cond["points"] = points
    return cond
