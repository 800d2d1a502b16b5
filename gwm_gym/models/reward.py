"""The reward and success head: an LSTM over latent transitions (x_t, a_t, x_t+1), warmed up on the context.

Dimensions: B batch, L transitions, M tokens, C latent channels, D action dimension, W width.

Tokens are pooled without regard to their order (mean and max of a per-token MLP over the token and the
Fourier embedding of its anchor), because anchors differ from episode to episode. The previous step's reward
is an input too: goals are hidden in the images, and the rewards of the context transitions are what tells
the head how far from the goal the scene is. A head with ``state_dim > 0`` also takes each frame's state
observation (the task's flat state, goal included, e.g. MetaWorld's 39 dims: in the dream the state transition's
or state head's predictions and the episode's real goal), through a per-frame MLP over it and the offsets its
family's layout relates (:meth:`~gwm_gym.capture.StateLayout.relations`: hand to goal and, with an object, object to
goal and hand to object; :func:`~gwm_gym.models.state.relation_features`), so rewards that are functions of the
hand-to-goal distance (reach-v3's) become predictable; ``state_dim`` 0 is the head of checkpoints trained before
state heads existed. A head with ``latent_input`` False reads the state observations alone (and no previous reward:
the goal is in the observation): MetaWorld's rewards are functions of the simulator state, and a head that also
reads the latents pays for whatever a frame looks like, which an agent trained in the dream finds and exploits
(measured on reach-v3: docs/results/2026-12-16-state-dream.md). Rewards are regressed in symlog space (DreamerV3).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gwm_gym.capture.protocol import StateLayout
from gwm_gym.models.state import relation_dim, relation_features
from gwm_gym.models.task_input import task_one_hot, task_told
from gwm_gym.models.vae import fourier_embedding


def symlog(x: Tensor) -> Tensor:
    """sign(x) log(1 + |x|)."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: Tensor) -> Tensor:
    """Inverse of :func:`symlog`."""
    return torch.sign(x) * torch.expm1(x.abs())


@dataclass(frozen=True)
class RewardHeadConfig:
    """Size of the reward head.

    Attributes:
        token_dim: C. action_dim: D, the task family's (:attr:`~gwm_gym.capture.protocol.TaskFamily.action_dim`),
            always given.
        width: W, per-token MLP and LSTM width.
        fourier_frequencies: of the anchor embedding.
        success_weight: weight of the success cross-entropy against the symlog reward MSE.
        state_dim: S, dims of the per-frame observation input: 0 (none) or the task's flat state (its layout's
            ``dim``; MetaWorld's 39), which the head extends by the layout's relation offsets
            (:func:`~gwm_gym.models.state.relation_features`).
        latent_input: read the frames' latents and the previous reward; False (``state_dim`` S needed): the state
            observations and the action alone.
        num_tasks: K, the tasks told apart by a one-hot input to every step (0: none; see
            :mod:`gwm_gym.models.task_input`).
    """

    token_dim: int
    action_dim: int
    width: int = 128
    fourier_frequencies: int = 4
    success_weight: float = 1.0
    state_dim: int = 0
    latent_input: bool = True
    num_tasks: int = 0

    def __post_init__(self) -> None:
        if min(self.token_dim, self.action_dim, self.width) < 1 or min(self.fourier_frequencies, self.num_tasks) < 0:
            raise ValueError(f"token_dim, action_dim and width must be >= 1, fourier_frequencies and num_tasks >= 0: "
                             f"{self}")
        if self.state_dim < 0:
            raise ValueError(f"state_dim must be 0 or the task's state dims, got {self.state_dim}")
        if not self.latent_input and not self.state_dim:
            raise ValueError("a reward head without latent_input reads the state observation: state_dim must be "
                             "the task's state dims, got 0")
        if self.success_weight < 0:
            raise ValueError(f"success_weight must be >= 0, got {self.success_weight}")


def reward_reads_latents(asked: bool, *, transition: bool, state: bool, tasks: tuple[str, ...],
                         task_input: str) -> bool:
    """Whether a world model's reward head reads the frames' latents (``RewardHeadConfig.latent_input``): when asked
    to, and wherever the state observation alone cannot stand in for them: in a model without a state transition
    (``transition``) or without a state input (``state``), or in a model of several ``tasks`` whose ``task_input``
    does not tell them apart (only the scene shows which task pays; see
    :func:`~gwm_gym.models.task_input.task_told`)."""
    return asked or not transition or not state or not task_told(tasks, task_input)


@dataclass
class RewardOutput:
    """Predictions for L transitions: ``reward [B, L]`` (task units), ``success_logit [B, L]``, LSTM ``state``."""

    reward: Tensor
    success_logit: Tensor
    state: tuple[Tensor, Tensor]


class RewardHead(nn.Module):
    """r_t, success_t = head(x_t, a_t, x_t+1, r_t-1; LSTM state).

    Args:
        config: the head's size and inputs.
        layout: the task family's state layout (:meth:`~gwm_gym.capture.protocol.TaskFamily.state_layout`): the
            state observation it reads and the relations it adds to it.

    Raises:
        ValueError: ``state_dim`` is neither 0 nor the layout's.
    """

    def __init__(self, config: RewardHeadConfig, layout: StateLayout) -> None:
        super().__init__()
        if config.state_dim not in (0, layout.dim):
            raise ValueError(f"state_dim must be 0 or the layout's {layout.dim}, got {config.state_dim}")
        self.config = config
        self.layout = layout
        W = config.width
        position_dim = 3 + 6 * config.fourier_frequencies
        self.token_mlp = nn.Sequential(nn.Linear(config.token_dim + position_dim, W), nn.SiLU(),
                                       nn.Linear(W, W)) if config.latent_input else None
        S = config.state_dim
        self.observation_mlp = nn.Sequential(nn.Linear(S + relation_dim(layout), W), nn.SiLU(),
                                             nn.Linear(W, W)) if S else None
        observed = 2 * W if S else 0  # the embeddings of frames t and t+1
        latent = 4 * W + 1 if config.latent_input else 0  # pooled frames t and t+1, and the previous reward
        self.step_in = nn.Sequential(nn.Linear(latent + observed + config.action_dim + config.num_tasks, W), nn.SiLU())
        self.lstm = nn.LSTM(W, W, batch_first=True)
        self.out = nn.Linear(W, 2)

    def pool(self, latents: Tensor, anchors: Tensor) -> Tensor:
        """``latents [B, L, M, C]``, ``anchors [B, M, 3]`` -> ``[B, L, 2 W]`` mean and max over tokens."""
        position = fourier_embedding(anchors, self.config.fourier_frequencies)[:, None]  # [B, 1, M, P]
        h = self.token_mlp(torch.cat([latents, position.expand(*latents.shape[:3], -1)], dim=-1))
        return torch.cat([h.mean(dim=2), h.amax(dim=2)], dim=-1)

    def forward(
        self,
        latents: Tensor | None,
        actions: Tensor,
        previous_reward: Tensor | None,
        anchors: Tensor | None,
        state: tuple[Tensor, Tensor] | None = None,
        *,
        observation: Tensor | None = None,
        task: Tensor | None = None,
    ) -> RewardOutput:
        """Predict L transitions.

        Args:
            latents: ``[B, L + 1, M, C]`` frames x_t..x_t+L (normalised latents); ignored (may be None) by a head
                without ``latent_input``, as are ``previous_reward`` and ``anchors``.
            actions: ``[B, L, D]`` a_t..a_t+L-1.
            previous_reward: ``[B, L]`` r_t-1..r_t+L-2 in task units (0 before the first step).
            anchors: ``[B, M, 3]`` token anchors, metres.
            state: LSTM state carried from earlier transitions, or None to start afresh.
            observation: ``[B, L + 1, S]`` each frame's state observation (``config.state_dim`` S > 0 only).
            task: ``[B]`` task indices for a head with ``num_tasks`` > 0 (not read otherwise).

        Raises:
            ValueError: ``observation`` is missing for a head with ``state_dim > 0``, given to one without, or
                not ``[B, L + 1, S]``; ``latents``, ``previous_reward`` or ``anchors`` is missing for a head that
                reads them.
        """
        B, L = actions.shape[:2]
        parts = []
        if self.token_mlp is not None:
            if latents is None or previous_reward is None or anchors is None:
                raise ValueError("this reward head reads the latents, the previous reward and the anchors; got None")
            pooled = self.pool(latents, anchors)  # [B, L + 1, 2 W]
            parts += [pooled[:, :-1], pooled[:, 1:]]
        if self.observation_mlp is not None:
            S = self.config.state_dim
            if observation is None or observation.shape != (B, L + 1, S):
                got = None if observation is None else list(observation.shape)
                raise ValueError(f"this reward head needs observation [B, L + 1, S] = {[B, L + 1, S]}, got {got}")
            h = self.observation_mlp(relation_features(observation.to(actions.dtype), self.layout))  # [B, L + 1, W]
            parts += [h[:, :-1], h[:, 1:]]
        elif observation is not None:
            raise ValueError("this reward head takes no observation (its state_dim is 0)")
        parts.append(actions)
        if self.token_mlp is not None:
            parts.append(symlog(previous_reward)[..., None])
        parts += [t[:, None].expand(B, L, -1) for t in task_one_hot(task, self.config.num_tasks, B, actions.dtype)]
        x = torch.cat(parts, dim=-1)
        h, state = self.lstm(self.step_in(x), state)
        reward, success = self.out(h).unbind(-1)
        return RewardOutput(symexp(reward), success, state)

    def loss(self, output: RewardOutput, reward: Tensor, success: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(total, symlog MSE, success BCE)`` against ``reward [B, L]`` and ``success [B, L]`` bool."""
        mse = (symlog(output.reward) - symlog(reward)).square().mean()
        bce = F.binary_cross_entropy_with_logits(output.success_logit, success.float())
        return mse + self.config.success_weight * bce, mse, bce
