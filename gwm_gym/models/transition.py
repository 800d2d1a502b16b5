"""The state transition: a task's next flat state (MetaWorld's 39-dim observation, Fetch's observation and goal)
from the current one and the actions.

Dimensions: B batch, K rollout steps, A action history, D action dimension, S flat state dims, P advanced dims
(the current part of the state and, where the layout has one, its previous-frame copy: MetaWorld's 36).

The dream advances its robot and object state with this model first, then draws the next frame's latents
conditioned on it (see :meth:`gwm_gym.models.world_model.GaussianWorldModel.dream_step`), so the arm in the
picture goes where the state says. A deterministic MLP over the normalised advanced dims (for MetaWorld the
current and previous halves and their difference) and the action history predicts the advanced dims of the next
state as normalised offsets from the current state (MetaWorld's previous half is its state one simulator step
before the frame, so with ``action_repeat`` > 1 it is not the last frame's current half); the goal is carried
unchanged. The difference is the arm's motion within the last step, which says how far its mocap target leads it:
fed only the two halves, the MLP did not learn to subtract them finely enough, and under independent random
actions (an agent's early exploration) its one-step hand error exceeded the hand's own motion. Trained through
its own predictions over several steps (:meth:`StateTransition.rollout_loss`), so that its errors do not compound
over a dream episode.

Predictions are clamped to the range the training states span: the real hand stops at MetaWorld's mocap
bounds however hard an action pushes, and an agent trained in the dream finds every place where the model would
otherwise let the hand drift through them (measured on reach-v3: under a real-trained SAC policy that pushes
against the y bound, the unclamped dream's hand drifted 20 cm past the real one in 100 steps).

With ``hand_target`` the transition also tracks the point the hand is driven to (the family's
:class:`~gwm_gym.capture.HandTarget`, MetaWorld's mocap target): simulator state the observation lacks, which each
action moves by a known rule and which the hand follows with a lag, so that after a run of actions in one direction
the flat state alone does not say how far the hand will still travel. The caller holds the target at the current
frame (from the real simulator at a start) and advances it with :meth:`StateTransition.next_target`; the network
reads the offset from the hand to the target after the step's action.

With ``ensemble`` > 1 the change network is an ensemble of independently initialised members (E), each trained
through its own rollouts; the dream steps by their mean, and :meth:`StateTransition.disagreement` (how far the
members' predictions spread) tells where the model is guessing, which is where an agent that learns in the dream
would exploit it (the model-based loop cuts imagined rollouts there).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gwm_gym.capture.protocol import HandTarget, StateLayout
from gwm_gym.models.task_input import task_one_hot

VELOCITY_SCALE_MIN = 1e-3
"""floor of the per-dim scale of the velocity input (metres, or gripper units per half step)"""
LOSS_SCALE_MIN = 0.01
"""floor of the per-dim scale the rollout loss divides errors by under ``loss_scale="state"`` (metres, or gripper
units): a dim that barely varies in the data (a task's missing second object) must not dominate the loss"""
STILL_TOLERANCE = 0.05
"""a dim counts as changed in a step, for the still gate's targets, where its change exceeds this share of the spread
of its changes (``delta_std``)"""
LOSS_SCALES = ("state", "change")
TARGET_SCALE = 0.05
"""metres: the unit of the hand-to-target offset input of a ``hand_target`` transition"""


@dataclass(frozen=True)
class TransitionConfig:
    """Size of the state transition.

    Attributes:
        action_dim: D, the task family's (:attr:`~gwm_gym.capture.protocol.TaskFamily.action_dim`), always given.
        action_history: A, the actions seen (the last one is taken at the current frame), as the DiT's.
        width: hidden width of the MLP.
        depth: hidden layers.
        velocity_input: also feed the current part minus the previous part, in units of its change's spread (the
            arm's motion within the last step, which tells where its mocap target leads it); only for a layout with
            a previous part (``layout.previous is not None``: MetaWorld's, not Fetch's), so always given; False in
            checkpoints written before the field.
        still_gate: a second MLP of the same inputs gives each advanced dim's probability that it changes at all in
            the step, and the predicted change is scaled by it, so that what nothing touches stays put (Fetch's
            block: without it, the change the MLP predicted for a block at rest, 4 of every 5 steps of the data,
            was noise that moved it 2-3 mm a step); trained by :meth:`StateTransition.rollout_loss` on whether the
            real dim changed (by more than :data:`STILL_TOLERANCE` of its spread); False in checkpoints written
            before the field.
        loss_scale: what :meth:`StateTransition.rollout_loss` divides each dim's error by: ``"state"``, the spread
            of its values (floored at :data:`LOSS_SCALE_MIN`), or ``"change"``, the spread of its change in one step
            (``delta_std``), so that a few millimetres of a block's drift weigh as much as the hand's error of the
            same share of its motion; ``"state"`` in checkpoints written before the field.
        num_tasks: K, the tasks told apart by a one-hot input (0: none; see :mod:`gwm_gym.models.task_input`).
        ensemble: E, members of the change network (1: a single MLP, as in checkpoints written before the field).
        hand_target: also read the offset from the hand to its target (:class:`~gwm_gym.capture.HandTarget`)
            after the step's action; the family must have one, set by :meth:`StateTransition.set_hand_target`.
            False in checkpoints written before the field.
    """

    action_dim: int
    action_history: int = 2
    width: int = 256
    depth: int = 3
    velocity_input: bool = field(kw_only=True)
    still_gate: bool = False
    loss_scale: str = "state"
    num_tasks: int = 0
    ensemble: int = 1
    hand_target: bool = False

    def __post_init__(self) -> None:
        if min(self.action_dim, self.action_history, self.width, self.depth, self.ensemble) < 1 or self.num_tasks < 0:
            raise ValueError(f"action_dim, action_history, width, depth and ensemble must be >= 1 and num_tasks >= 0: "
                             f"{self}")
        if self.loss_scale not in LOSS_SCALES:
            raise ValueError(f"loss_scale must be one of {LOSS_SCALES}, got {self.loss_scale!r}")


class StateTransition(nn.Module):
    """o_{t+1} = f(o_t, a_{t-A+1..t}) over flat states ``[B, S]`` laid out by ``layout``.

    Buffers (set by :meth:`fit`): ``mean``, ``std``, ``low`` and ``high`` ``[P]`` of the training states' advanced
    dims, and ``delta_mean`` and ``delta_std`` ``[P]`` of their change from the current state to the next state;
    with ``hand_target`` (set by :meth:`set_hand_target`) ``target_step [K]``, ``target_low`` and ``target_high``
    ``[K, 3]`` of each task's :class:`~gwm_gym.capture.HandTarget` (K = max(num_tasks, 1)).

    Args:
        config: the network's size.
        layout: the task family's state layout (:meth:`~gwm_gym.capture.protocol.TaskFamily.state_layout`).

    Raises:
        ValueError: ``velocity_input`` with a layout that has no previous part.
    """

    def __init__(self, config: TransitionConfig, layout: StateLayout) -> None:
        super().__init__()
        if config.velocity_input and layout.previous is None:
            raise ValueError("velocity_input needs a state layout with a previous part (MetaWorld's); this one has "
                             "velocities in its current state")
        self.config = config
        self.layout = layout
        self.register_buffer("advanced", torch.tensor(layout.advanced), persistent=False)
        self.register_buffer("base", torch.tensor(layout.base), persistent=False)
        P, W = len(layout.advanced), config.width
        inputs = (P + (layout.current_dim if config.velocity_input else 0) + config.action_history * config.action_dim
                  + config.num_tasks + (3 if config.hand_target else 0))
        self.net = _mlp(inputs, W, config.depth, P)  # the first member (its name as before the ensemble)
        self.others = nn.ModuleList(_mlp(inputs, W, config.depth, P) for _ in range(config.ensemble - 1))
        if config.ensemble == 1:  # starts as "the state moves by its mean change"; members must differ from the start
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)
        self.gate = _mlp(inputs, W, config.depth, P) if config.still_gate else None
        if self.gate is not None:  # starts open: every dim changes
            nn.init.zeros_(self.gate[-1].weight)
            nn.init.constant_(self.gate[-1].bias, 3.0)
        for name in ("mean", "delta_mean"):
            self.register_buffer(name, torch.zeros(P))
        for name in ("std", "delta_std"):
            self.register_buffer(name, torch.ones(P))
        self.register_buffer("low", torch.full((P,), -torch.inf))
        self.register_buffer("high", torch.full((P,), torch.inf))
        if config.hand_target:  # NaN until set_hand_target
            K = max(config.num_tasks, 1)
            self.register_buffer("target_step", torch.full((K,), torch.nan))
            self.register_buffer("target_low", torch.full((K, 3), torch.nan))
            self.register_buffer("target_high", torch.full((K, 3), torch.nan))

    @torch.no_grad()
    def set_hand_target(self, targets: Sequence[HandTarget]) -> None:
        """Set each task's :class:`~gwm_gym.capture.HandTarget` (one per task of the model, in its order).

        Raises:
            ValueError: the transition has no ``hand_target``, or ``targets`` are not one per task.
        """
        if not self.config.hand_target:
            raise ValueError("this transition does not track a hand target (hand_target False)")
        if len(targets) != len(self.target_step) or any(t is None for t in targets):
            raise ValueError(f"need a HandTarget for each of the {len(self.target_step)} tasks, got {targets}")
        self.target_step.copy_(torch.tensor([t.step for t in targets]))
        self.target_low.copy_(torch.tensor([t.low for t in targets]))
        self.target_high.copy_(torch.tensor([t.high for t in targets]))

    def next_target(self, target: Tensor, action: Tensor, task: Tensor | None = None) -> Tensor:
        """``[B, 3]`` the hand's target after ``action [B, D]`` from ``target [B, 3]`` (same dtype as ``target``);
        ``task`` as :meth:`forward`'s.

        Raises:
            ValueError: the transition tracks no hand target, its targets were never set, or ``target`` is not
                ``[B, 3]``.
        """
        if not self.config.hand_target:
            raise ValueError("this transition does not track a hand target (hand_target False)")
        if torch.isnan(self.target_step).any():
            raise ValueError("this transition's hand targets were never set: call set_hand_target (training does)")
        if target.ndim != 2 or target.shape != (action.shape[0], 3):
            raise ValueError(f"need target [B={action.shape[0]}, 3], got {list(target.shape)}")
        k = task if self.config.num_tasks and task is not None else torch.zeros(len(target), dtype=torch.long,
                                                                                 device=target.device)
        step = self.target_step[k, None] * action[:, :3].to(self.target_low)
        moved = torch.minimum(torch.maximum(target.to(self.target_low) + step, self.target_low[k]), self.target_high[k])
        return moved.to(target.dtype)

    def _checked_target(self, target: Tensor | None, batch: int) -> Tensor | None:
        """``target``, refused where this transition needs one and got none, or got one it cannot read."""
        if self.config.hand_target and target is None:
            raise ValueError("this state transition tracks the hand's target (hand_target): pass target [B, 3], "
                             "the target at the current frame (a real start's, e.g. RealEnv.hand_target())")
        if not self.config.hand_target and target is not None:
            raise ValueError("this state transition tracks no hand target (hand_target False): pass target=None")
        if target is not None and target.shape != (batch, 3):
            raise ValueError(f"need target [B={batch}, 3], got {list(target.shape)}")
        return target

    def _change(self, obs: Tensor, next_obs: Tensor) -> Tensor:
        """``next_obs``'s advanced dims minus the current state of ``obs`` they are offsets from, ``[..., P]``."""
        return next_obs[..., self.advanced] - obs[..., self.base]

    def _check(self, obs: Tensor) -> None:
        S = self.layout.dim
        if obs.ndim != 2 or obs.shape[1] != S:
            raise ValueError(f"need states [N, {S}], got {list(obs.shape)}")

    @torch.no_grad()
    def fit(self, obs: Tensor, next_obs: Tensor, min_std: float = 1e-3) -> StateTransition:
        """Set the statistics from training transitions ``obs [N, S]`` -> ``next_obs [N, S]``; returns self.

        Raises:
            ValueError: the shapes differ or are not ``[N >= 2, S]``, or a value is not finite.
        """
        S = self.layout.dim
        if obs.shape != next_obs.shape or obs.ndim != 2 or obs.shape[1] != S or obs.shape[0] < 2:
            raise ValueError(f"need obs and next_obs [N >= 2, {S}], got {list(obs.shape)} and "
                             f"{list(next_obs.shape)}")
        if not (torch.isfinite(obs).all() and torch.isfinite(next_obs).all()):
            raise ValueError("transitions to fit hold NaN or inf")
        obs, next_obs = obs.to(self.mean), next_obs.to(self.mean)
        change = self._change(obs, next_obs)
        advanced, following = obs[:, self.advanced], next_obs[:, self.advanced]
        self.mean.copy_(advanced.mean(0))
        self.low.copy_(torch.minimum(advanced.amin(0), following.amin(0)))
        self.high.copy_(torch.maximum(advanced.amax(0), following.amax(0)))
        self.std.copy_(advanced.std(0).clamp_min(min_std))
        self.delta_mean.copy_(change.mean(0))
        self.delta_std.copy_(change.std(0).clamp_min(min_std))
        return self

    @torch.no_grad()
    def cover(self, obs: Tensor) -> None:
        """Widen the clamp range to hold states ``obs [N, S]`` too (real states seen after :meth:`fit`, e.g. an
        agent's; the normalising statistics stay, as the network's inputs must keep their meaning)."""
        self._check(obs)
        advanced = obs[:, self.advanced].to(self.low)
        self.low.copy_(torch.minimum(self.low, advanced.amin(0)))
        self.high.copy_(torch.maximum(self.high, advanced.amax(0)))

    def forward(self, obs: Tensor, history: Tensor, task: Tensor | None = None, target: Tensor | None = None) -> Tensor:
        """The next state (with an ensemble, the members' mean change).

        Args:
            obs: ``[B, S]`` the current state (any float dtype; the result has the same).
            history: ``[B, A, D]`` actions a_{t-A+1..t}, oldest first.
            task: ``[B]`` task indices for a transition with ``num_tasks`` > 0 (not read otherwise).
            target: ``[B, 3]`` the hand's target at the current frame, for a ``hand_target`` transition (its caller
                advances its own copy with :meth:`next_target`); None otherwise.

        Returns:
            ``[B, S]``: the predicted advanced dims, within ``[low, high]``, and ``obs``'s goal, copied exactly.

        Raises:
            ValueError: the shapes do not fit the config, or ``target`` is missing (or given) where the config
                needs one (or none).
        """
        return self._step(obs, history, task, target=target)[0]

    def disagreement(self, obs: Tensor, history: Tensor, task: Tensor | None = None,
                     target: Tensor | None = None) -> Tensor:
        """``[B]`` how far the ensemble's members disagree on the next state: the largest, over the advanced dims,
        of the standard deviation of their predicted changes, in the state's units (metres for positions); zeros
        for a single member. Arguments as :meth:`forward`'s."""
        changes = self._member_changes(self._features(obs, history, task, target))
        if len(changes) == 1:
            return torch.zeros(obs.shape[0], dtype=obs.dtype, device=obs.device)
        return torch.stack(changes).std(0).amax(1).to(obs.dtype)

    def _features(self, obs: Tensor, history: Tensor, task: Tensor | None, target: Tensor | None) -> Tensor:
        A, D, S = self.config.action_history, self.config.action_dim, self.layout.dim
        B = obs.shape[0]
        if obs.shape != (B, S) or history.shape != (B, A, D):
            raise ValueError(f"need obs [B, {S}] and history [B, A={A}, D={D}], got {list(obs.shape)} and "
                             f"{list(history.shape)}")
        x = obs.to(self.mean)
        parts = [(x[:, self.advanced] - self.mean) / self.std]
        if self.config.velocity_input:  # the previous half's change is the motion within a step
            current, previous = self.layout.current, self.layout.previous
            scale = self.delta_std[current.stop - current.start:].clamp_min(VELOCITY_SCALE_MIN)
            parts.append((x[:, current] - x[:, previous]) / scale)
        if self._checked_target(target, B) is not None:  # where the step's action moves the hand's target
            parts.append((self.next_target(target, history[:, -1], task).to(x) - x[:, self.layout.hand]) / TARGET_SCALE)
        return torch.cat([*parts, history.to(x).flatten(1), *task_one_hot(task, self.config.num_tasks, B, x.dtype)],
                         dim=1)

    def _member_changes(self, features: Tensor, member: int | None = None) -> list[Tensor]:
        """Each member's ``[B, P]`` change (only ``member``'s where given)."""
        members = [self.net, *self.others]
        members = members if member is None else [members[member]]
        return [self.delta_mean + self.delta_std * net(features) for net in members]

    def _step(self, obs: Tensor, history: Tensor, task: Tensor | None, member: int | None = None,
              target: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """:meth:`forward` (by ``member`` alone where given) and the still gate's logits ``[B, P]`` (None without a
        gate)."""
        features = self._features(obs, history, task, target)
        change = torch.stack(self._member_changes(features, member)).mean(0)
        logits = None
        if self.gate is not None:
            logits = self.gate(features)
            change = torch.sigmoid(logits) * change
        x = obs.to(self.mean)
        advanced = torch.minimum(torch.maximum(x[:, self.base] + change, self.low), self.high).to(obs.dtype)
        return obs.clone().index_copy_(1, self.advanced, advanced), logits

    def rollout(self, obs: Tensor, histories: Tensor, task: Tensor | None = None,
                target: Tensor | None = None) -> Tensor:
        """Open loop ``[B, K, S]`` from ``obs [B, S]`` under ``histories [B, K, A, D]`` (step k's history);
        ``task`` and ``target`` (the hand's target at ``obs``, advanced here by each step's action) as
        :meth:`forward`'s."""
        return self._rollout(obs, histories, task, target=target)[0]

    def _rollout(self, obs: Tensor, histories: Tensor, task: Tensor | None, member: int | None = None,
                 target: Tensor | None = None) -> tuple[Tensor, list[Tensor | None]]:
        out, logits = [], []
        for k in range(histories.shape[1]):
            obs_k, step_logits = self._step(obs, histories[:, k], task, member, target)
            if target is not None:
                target = self.next_target(target, histories[:, k, -1], task)
            obs = obs_k
            out.append(obs)
            logits.append(step_logits)
        return torch.stack(out, dim=1), logits

    def rollout_loss(self, obs: Tensor, histories: Tensor, targets: Tensor, task: Tensor | None = None,
                     target: Tensor | None = None) -> Tensor:
        """Mean squared error of :meth:`rollout` (the hand's ``target`` as there) against the real next states
        ``targets [B, K, S]``, each advanced dim divided by its scale (``config.loss_scale``), averaged over the K
        steps and the advanced dims; with a still gate plus the binary cross-entropy of its logits against whether
        each real dim changed in each step. An ensemble's members each roll out on their own predictions, and their
        losses are averaged."""
        if self.config.loss_scale == "change":
            scale = self.delta_std
        else:
            scale = self.std.clamp_min(LOSS_SCALE_MIN)
        targets = targets.to(self.mean)
        if self.gate is not None:  # the gate's targets: whether each real dim changed in each step
            before = torch.cat([obs.to(self.mean)[:, None], targets[:, :-1]], dim=1)
            changed = (targets[..., self.advanced] - before[..., self.base]).abs() > STILL_TOLERANCE * self.delta_std
        losses = []
        for member in range(self.config.ensemble):
            predicted, logits = self._rollout(obs, histories, task, member, target)
            loss = ((predicted[..., self.advanced] - targets[..., self.advanced]) / scale).square().mean()
            if self.gate is not None:
                loss = loss + F.binary_cross_entropy_with_logits(torch.stack(logits, dim=1), changed.float())
            losses.append(loss)
        return torch.stack(losses).mean()


def _mlp(inputs: int, width: int, depth: int, outputs: int) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Linear(inputs, width), nn.SiLU()]
    for _ in range(depth - 1):
        layers += [nn.Linear(width, width), nn.SiLU()]
    layers.append(nn.Linear(width, outputs))
    return nn.Sequential(*layers)
