"""The state transition: the next 39-dim MetaWorld observation from the current one and the actions.

Dimensions: B batch, K rollout steps, A action history, D action dimension, S2 = 36 state dims (the current and
previous halves of the observation).

The dream advances its robot and object state with this model first, then draws the next frame's latents
conditioned on it (see :meth:`gwm_gym.models.world_model.GaussianWorldModel.dream_step`), so the arm in the
picture goes where the state says. A deterministic MLP over the normalised current and previous halves, their
difference and the action history predicts both halves of the next observation as normalised offsets from the
current state (the previous half is MetaWorld's state one simulator step before the frame, so with
``action_repeat`` > 1 it is not the last frame's current half); the goal is carried unchanged. The difference is
the arm's motion within the last step, which says how far its mocap target leads it: fed only the two halves, the
MLP did not learn to subtract them finely enough, and under independent random actions (an agent's early
exploration) its one-step hand error exceeded the hand's own motion. Trained through its own predictions over
several steps (:meth:`StateTransition.rollout_loss`), so that its errors do not compound over a dream episode.

Predictions are clamped to the range the training observations span: the real hand stops at MetaWorld's mocap
bounds however hard an action pushes, and an agent trained in the dream finds every place where the model would
otherwise let the hand drift through them (measured on reach-v3: under a real-trained SAC policy that pushes
against the y bound, the unclamped dream's hand drifted 20 cm past the real one in 100 steps).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gwm_gym.models.state import CURRENT, GOAL, OBS_DIM, PREVIOUS, STATE_DIM

STATE_HALVES = slice(0, 2 * STATE_DIM)
"""the current and previous halves of the observation, which the transition predicts"""
VELOCITY_SCALE_MIN = 1e-3
"""floor of the per-dim scale of the velocity input (metres, or gripper units per half step)"""
LOSS_SCALE_MIN = 0.01
"""floor of the per-dim scale the rollout loss divides errors by (metres, or gripper units): a dim that barely
varies in the data (a task's missing second object) must not dominate the loss"""


@dataclass(frozen=True)
class TransitionConfig:
    """Size of the state transition.

    Attributes:
        action_dim: D.
        action_history: A, the actions seen (the last one is taken at the current frame), as the DiT's.
        width: hidden width of the MLP.
        depth: hidden layers.
        velocity_input: also feed the current half minus the previous half, in units of its change's spread (the
            arm's motion within the last step, which tells where its mocap target leads it); False in checkpoints
            written before the field.
    """

    action_dim: int = 4
    action_history: int = 2
    width: int = 256
    depth: int = 3
    velocity_input: bool = True

    def __post_init__(self) -> None:
        if min(self.action_dim, self.action_history, self.width, self.depth) < 1:
            raise ValueError(f"action_dim, action_history, width and depth must be >= 1: {self}")


class StateTransition(nn.Module):
    """o_{t+1} = f(o_t, a_{t-A+1..t}) over MetaWorld observations ``[B, 39]``.

    Buffers (set by :meth:`fit`): ``mean``, ``std``, ``low`` and ``high`` ``[36]`` of the training observations' two
    halves, and ``delta_mean`` and ``delta_std`` ``[36]`` of the change from the current state to the next
    observation's halves.
    """

    def __init__(self, config: TransitionConfig) -> None:
        super().__init__()
        self.config = config
        S2, W = 2 * STATE_DIM, config.width
        inputs = S2 + (STATE_DIM if config.velocity_input else 0) + config.action_history * config.action_dim
        layers: list[nn.Module] = [nn.Linear(inputs, W), nn.SiLU()]
        for _ in range(config.depth - 1):
            layers += [nn.Linear(W, W), nn.SiLU()]
        layers.append(nn.Linear(W, S2))
        self.net = nn.Sequential(*layers)
        nn.init.zeros_(self.net[-1].weight)  # starts as "the state moves by its mean change"
        nn.init.zeros_(self.net[-1].bias)
        for name in ("mean", "delta_mean"):
            self.register_buffer(name, torch.zeros(S2))
        for name in ("std", "delta_std"):
            self.register_buffer(name, torch.ones(S2))
        self.register_buffer("low", torch.full((S2,), -torch.inf))
        self.register_buffer("high", torch.full((S2,), torch.inf))

    @staticmethod
    def _change(obs: Tensor, next_obs: Tensor) -> Tensor:
        """``next_obs``'s two halves minus the current state of ``obs``, ``[..., 36]``."""
        return next_obs[..., STATE_HALVES] - obs[..., CURRENT].repeat(*(1,) * (obs.ndim - 1), 2)

    @torch.no_grad()
    def fit(self, obs: Tensor, next_obs: Tensor, min_std: float = 1e-3) -> StateTransition:
        """Set the statistics from training transitions ``obs [N, 39]`` -> ``next_obs [N, 39]``; returns self.

        Raises:
            ValueError: the shapes differ or are not ``[N >= 2, 39]``, or a value is not finite.
        """
        if obs.shape != next_obs.shape or obs.ndim != 2 or obs.shape[1] != OBS_DIM or obs.shape[0] < 2:
            raise ValueError(f"need obs and next_obs [N >= 2, {OBS_DIM}], got {list(obs.shape)} and "
                             f"{list(next_obs.shape)}")
        if not (torch.isfinite(obs).all() and torch.isfinite(next_obs).all()):
            raise ValueError("transitions to fit hold NaN or inf")
        obs, next_obs = obs.to(self.mean), next_obs.to(self.mean)
        change = self._change(obs, next_obs)
        self.mean.copy_(obs[:, STATE_HALVES].mean(0))
        self.low.copy_(torch.minimum(obs[:, STATE_HALVES].amin(0), next_obs[:, STATE_HALVES].amin(0)))
        self.high.copy_(torch.maximum(obs[:, STATE_HALVES].amax(0), next_obs[:, STATE_HALVES].amax(0)))
        self.std.copy_(obs[:, STATE_HALVES].std(0).clamp_min(min_std))
        self.delta_mean.copy_(change.mean(0))
        self.delta_std.copy_(change.std(0).clamp_min(min_std))
        return self

    @torch.no_grad()
    def cover(self, obs: Tensor) -> None:
        """Widen the clamp range to hold observations ``obs [N, 39]`` too (real states seen after :meth:`fit`, e.g.
        an agent's; the normalising statistics stay, as the network's inputs must keep their meaning)."""
        halves = obs[:, STATE_HALVES].to(self.low)
        self.low.copy_(torch.minimum(self.low, halves.amin(0)))
        self.high.copy_(torch.maximum(self.high, halves.amax(0)))

    def forward(self, obs: Tensor, history: Tensor) -> Tensor:
        """The next observation.

        Args:
            obs: ``[B, 39]`` the current observation (any float dtype; the result has the same).
            history: ``[B, A, D]`` actions a_{t-A+1..t}, oldest first.

        Returns:
            ``[B, 39]``: both predicted halves, within ``[low, high]``, and ``obs``'s goal, copied exactly.

        Raises:
            ValueError: the shapes do not fit the config.
        """
        A, D = self.config.action_history, self.config.action_dim
        B = obs.shape[0]
        if obs.shape != (B, OBS_DIM) or history.shape != (B, A, D):
            raise ValueError(f"need obs [B, {OBS_DIM}] and history [B, A={A}, D={D}], got {list(obs.shape)} and "
                             f"{list(history.shape)}")
        x = obs.to(self.mean)
        parts = [(x[:, STATE_HALVES] - self.mean) / self.std]
        if self.config.velocity_input:  # the previous half's change is the motion within a step
            parts.append((x[:, CURRENT] - x[:, PREVIOUS]) / self.delta_std[PREVIOUS].clamp_min(VELOCITY_SCALE_MIN))
        features = torch.cat([*parts, history.to(x).flatten(1)], dim=1)
        change = self.delta_mean + self.delta_std * self.net(features)
        halves = torch.minimum(torch.maximum(x[:, CURRENT].repeat(1, 2) + change, self.low), self.high).to(obs.dtype)
        return torch.cat([halves, obs[:, GOAL]], dim=1)

    def rollout(self, obs: Tensor, histories: Tensor) -> Tensor:
        """Open loop ``[B, K, 39]`` from ``obs [B, 39]`` under ``histories [B, K, A, D]`` (step k's history)."""
        out = []
        for k in range(histories.shape[1]):
            obs = self(obs, histories[:, k])
            out.append(obs)
        return torch.stack(out, dim=1)

    def rollout_loss(self, obs: Tensor, histories: Tensor, targets: Tensor) -> Tensor:
        """Mean squared error of :meth:`rollout` against ``targets [B, K, 39]``, each dim divided by its data
        scale (``std``, floored at :data:`LOSS_SCALE_MIN`), averaged over the K steps and both halves."""
        scale = self.std.clamp_min(LOSS_SCALE_MIN)
        error = (self.rollout(obs, histories)[..., STATE_HALVES] - targets[..., STATE_HALVES].to(self.mean)) / scale
        return error.square().mean()
