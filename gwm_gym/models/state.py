"""The state head: a frame's robot and object state (the current part of a task's flat state) from its latent tokens.

Dimensions: B batch, M tokens, C latent channels, W width, Q pooling queries, S state dims predicted.

A task's flat state is laid out by its family's :class:`~gwm_gym.capture.StateLayout` (MetaWorld's 39-dim
observation is ``[current 18 | previous frame 18 | goal 3]``; Fetch's is its observation, then its goal), which the
functions here take as an argument (a model's is :attr:`~gwm_gym.models.world_model.WorldModelConfig.layout`). The
head predicts the current part of one frame; :meth:`~gwm_gym.capture.StateLayout.assemble` builds the full state
from it, the previous frame's and the goal (which the images do not show).

Tokens are pooled without regard to their order, because anchors differ from episode to episode: a per-token
MLP over the token and the Fourier embedding of its anchor, then attention pooling with Q learned queries (a
query can pick the few tokens that cover the hand, where a mean would dilute them). Targets are regressed
normalised by dataset statistics held as buffers, so the outputs are in the task's units (metres; MetaWorld's
quaternions raw, not renormalised).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from gwm_gym.capture.protocol import StateLayout
from gwm_gym.models.vae import fourier_embedding


def position_errors(predicted: Tensor, real: Tensor, layout: StateLayout) -> tuple[Tensor, Tensor]:
    """Hand and first-object position errors, centimetres, ``([...], [...])``, of states (the current part, or
    full flat states) against the real ones; the object's is zeros for a task without objects."""
    hand = (predicted[..., layout.hand] - real[..., layout.hand]).norm(dim=-1) * 100
    if layout.object is None:
        return hand, torch.zeros_like(hand)
    return hand, (predicted[..., layout.object] - real[..., layout.object]).norm(dim=-1) * 100


def relation_dim(layout: StateLayout) -> int:
    """Dims :func:`relation_features` adds: each of the layout's relation offsets and its length."""
    return 4 * len(layout.relations())


def relation_features(obs: Tensor, layout: StateLayout) -> Tensor:
    """``obs [..., S]`` followed by each of the layout's relation offsets (``a - b``, metres; see
    :meth:`~gwm_gym.capture.StateLayout.relations`) and its length: ``[..., S + relation_dim]``. A network would
    need many samples to learn a distance from raw coordinates."""
    parts = [obs]
    for a, b in layout.relations():
        offset = obs[..., a] - obs[..., b]
        parts += [offset, offset.norm(dim=-1, keepdim=True)]
    return torch.cat(parts, dim=-1)


@dataclass(frozen=True)
class StateHeadConfig:
    """Size of the state head.

    Attributes:
        token_dim: C.
        width: W, per-token MLP and output MLP width.
        depth: layers of the per-token MLP.
        fourier_frequencies: of the anchor embedding.
        queries: Q, learned queries of the attention pooling.
        state_dim: S, the state dims predicted: the current part of the task's layout
            (:attr:`~gwm_gym.capture.StateLayout.current_dim`; MetaWorld's 18), always given.
    """

    token_dim: int
    width: int = 128
    depth: int = 2
    fourier_frequencies: int = 4
    queries: int = 4
    state_dim: int = field(kw_only=True)

    def __post_init__(self) -> None:
        if min(self.token_dim, self.width, self.depth, self.queries) < 1 or self.fourier_frequencies < 0:
            raise ValueError(
                f"token_dim, width, depth and queries must be >= 1 and fourier_frequencies >= 0: {self}"
            )
        if self.state_dim < 1:
            raise ValueError(f"state_dim must be >= 1 (the task's current state), got {self.state_dim}")


class StateHead(nn.Module):
    """s_t = head(x_t): one frame's current state from its normalised latents and their anchors.

    Buffers ``mean`` and ``std`` (``[S]``, set by :meth:`fit`) hold the training states' statistics: the
    network predicts the normalised state, :meth:`forward` returns it in the task's units.
    """

    def __init__(self, config: StateHeadConfig) -> None:
        super().__init__()
        self.config = config
        W = config.width
        position_dim = 3 + 6 * config.fourier_frequencies
        layers: list[nn.Module] = [nn.Linear(config.token_dim + position_dim, W)]
        for _ in range(config.depth - 1):
            layers += [nn.SiLU(), nn.Linear(W, W)]
        self.token_mlp = nn.Sequential(*layers)
        self.queries = nn.Parameter(torch.randn(config.queries, W) / W**0.5)
        self.out = nn.Sequential(nn.Linear(config.queries * W, W), nn.SiLU(), nn.Linear(W, config.state_dim))
        self.register_buffer("mean", torch.zeros(config.state_dim))
        self.register_buffer("std", torch.ones(config.state_dim))

    @torch.no_grad()
    def fit(self, states: Tensor, min_std: float = 1e-3) -> StateHead:
        """Set the statistics from training states ``[..., S]`` (std floored at ``min_std``, for fixed parts such
        as a task's missing second object); returns self.

        Raises:
            ValueError: ``states`` is not ``[..., S]`` with at least 2 rows, or is not finite.
        """
        S = self.config.state_dim
        if states.shape[-1] != S or states[..., 0].numel() < 2 or not torch.isfinite(states).all():
            raise ValueError(f"states must be finite [..., {S}] with >= 2 rows, got {list(states.shape)}")
        flat = states.reshape(-1, S).to(self.mean)
        self.mean.copy_(flat.mean(dim=0))
        self.std.copy_(flat.std(dim=0).clamp_min(min_std))
        return self

    def normalized(self, latents: Tensor, anchors: Tensor) -> Tensor:
        """The network's prediction ``[B, S]`` in normalised units (what :meth:`loss` compares)."""
        B, M, C = latents.shape
        if anchors.shape != (B, M, 3) or C != self.config.token_dim:
            raise ValueError(
                f"need latents [B, M, {self.config.token_dim}] and anchors [B, M, 3], got {list(latents.shape)} "
                f"and {list(anchors.shape)}"
            )
        position = fourier_embedding(anchors, self.config.fourier_frequencies)  # [B, M, P]
        h = self.token_mlp(torch.cat([latents, position], dim=-1))  # [B, M, W]
        weights = torch.einsum("qw,bmw->bqm", self.queries, h) / h.shape[-1] ** 0.5
        pooled = torch.einsum("bqm,bmw->bqw", weights.softmax(dim=-1), h)  # [B, Q, W]
        return self.out(pooled.flatten(1))

    def forward(self, latents: Tensor, anchors: Tensor) -> Tensor:
        """Predict the current state.

        Args:
            latents: ``[B, M, C]`` one frame's normalised latents.
            anchors: ``[B, M, 3]`` token anchors, metres.

        Returns:
            ``[B, S]`` the state in the task's units (the current part of its layout).

        Raises:
            ValueError: the shapes do not fit the config.
        """
        return self.mean + self.std * self.normalized(latents, anchors)

    def loss(self, latents: Tensor, anchors: Tensor, target: Tensor) -> Tensor:
        """Mean squared error in normalised units against ``target [B, S]`` (the task's units)."""
        return (self.normalized(latents, anchors) - (target - self.mean) / self.std).square().mean()
