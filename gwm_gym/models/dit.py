"""The latent Diffusion Transformer F(x_in, c_noise, context, actions) that denoises the next frame's tokens.

Dimensions: B batch, M latent tokens per frame, C latent channels, T context frames, A actions in the history,
D action dimension, S state conditioning dims, W model width, h heads, d = W / h head width.

Each block refines the M noisy target tokens with RoPE self-attention, cross-attention to the T x M context
tokens (RoPE on both sides, so target token i finds context token i by relative position), cross-attention to
the A action tokens (and, with ``state_dim``, one robot-state token) and an MLP. The noise level enters through
adaLN-Zero on every sublayer, and so does the task of a model of several tasks (a learned embedding added to the
noise embedding, as a class-conditional DiT adds its class label).

With ``point_inputs`` every token also gets where P tracked points (the hand and the object, at the last context
frame and at the target frame) sit relative to its own anchor: the offset and two proximity kernels of each. The
anchors otherwise reach the network only through RoPE between tokens, so without them a token cannot tell whether
the hand the state vector names is at it or across the table.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gwm_gym.models.task_input import check_task

if TYPE_CHECKING:
    from gwm_gym.capture.protocol import StateLayout

POSITION_MODES = ("index", "xyz")
_ROPE_INDEX_BASE = 10000.0
_NOISE_MAX_FREQUENCY = 100.0  # rad per unit of c_noise = log(sigma) / 4, which spans about [-2, 1]
POINT_SCALE = 0.1  # metres per unit of a point's offset from a token's anchor
POINT_RADII = (0.05, 0.15)  # metres: the widths of the proximity kernels exp(-d^2 / 2 r^2)

Rope = tuple[Tensor, Tensor]  # (cos, sin), each [B, 1, L, R] for R rotated pairs of a head
KeysValues = tuple[Tensor, Tensor]  # an attention's keys (normed and rotated) and values, each [B, h, S, d]


@dataclass(frozen=True)
class DiTConfig:
    """Size and conditioning of the latent DiT.

    Attributes:
        token_dim: C, channels of a latent token.
        num_tokens: M, latent tokens per frame.
        context_frames: T, past frames seen as conditioning tokens.
        action_dim: D, size of one action: the task family's (:attr:`~gwm_gym.capture.protocol.TaskFamily.action_dim`);
            the default 4 is the MetaWorld family's, the first built-in (Fetch's is 4 too).
        action_history: A, past actions seen (the last one is the action taken at the last context frame);
            ``None`` means ``context_frames``.
        width: W, the model width; a multiple of ``heads``.
        depth: number of blocks.
        heads: attention heads; the head width W / heads must be even (``"xyz"``: at least 6).
        mlp_ratio: MLP hidden width over W.
        dropout: dropout on attention weights and MLP outputs, in [0, 1).
        positions: ``"index"`` (1-D RoPE over the token index) or ``"xyz"`` (3-D RoPE over per-token anchor
            positions passed to ``forward``; each axis rotates d // 6 pairs of every head).
        xyz_max_frequency: highest RoPE frequency for ``"xyz"``, in radians per unit of the anchor positions
            (metres); the frequencies of each axis are geometric from 1 up to it.
        stack_context: also concatenate every noisy target token with the same token of each context frame
            before the input projection (tokens are anchored, so token i covers the same place in every frame),
            as DIAMOND stacks its context frames as channels; the context tokens stay in the cross-attention.
        stack_actions: also concatenate every noisy target token with the flattened action history before the
            input projection, so each token's MLPs can mix its own content with the actions (the action tokens
            stay in the cross-attention); the motion of a token is mostly its own response to the actions.
            With ``state_dim`` the state vector is stacked the same way.
        state_dim: S, size of the robot-state vector the prediction is conditioned on (0: none), e.g. the hand,
            gripper and object of the last context frame and of the target frame (see
            :meth:`gwm_gym.models.world_model.GaussianWorldModel.dynamics_states`); it also joins the action
            cross-attention as one more token.
        num_tasks: K, the tasks told apart by a learned embedding added to the noise embedding (0: none; see
            :mod:`gwm_gym.models.task_input`).
        point_inputs: P, tracked points (metres, the anchors' frame) whose offsets from each token's anchor and
            proximities to it (:func:`point_features`) are stacked onto the token (0: none; needs ``"xyz"``).
    """

    token_dim: int
    num_tokens: int
    context_frames: int = 2
    action_dim: int = 4
    action_history: int | None = None
    width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    positions: Literal["index", "xyz"] = "index"
    xyz_max_frequency: float = 100.0
    stack_context: bool = True
    stack_actions: bool = True
    state_dim: int = 0
    num_tasks: int = 0
    point_inputs: int = 0

    def __post_init__(self) -> None:
        if self.action_history is None:
            object.__setattr__(self, "action_history", self.context_frames)
        for name in ("token_dim", "num_tokens", "context_frames", "action_dim", "action_history", "width",
                     "depth", "heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be a multiple of heads {self.heads}")
        if self.positions not in POSITION_MODES:
            raise ValueError(f"positions must be one of {POSITION_MODES}, got {self.positions!r}")
        min_head = 6 if self.positions == "xyz" else 2
        if self.head_dim % 2 or self.head_dim < min_head:
            raise ValueError(f"head width {self.head_dim} must be even and >= {min_head} for {self.positions!r}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be > 0, got {self.mlp_ratio}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must lie in [0, 1), got {self.dropout}")
        if self.state_dim < 0:
            raise ValueError(f"state_dim must be >= 0, got {self.state_dim}")
        if self.num_tasks < 0:
            raise ValueError(f"num_tasks must be >= 0, got {self.num_tasks}")
        if self.point_inputs < 0:
            raise ValueError(f"point_inputs must be >= 0, got {self.point_inputs}")
        if self.point_inputs and self.positions != "xyz":
            raise ValueError("point_inputs need positions 'xyz': a point is placed relative to each token's anchor")
        if self.xyz_max_frequency < 1:
            raise ValueError(f"xyz_max_frequency must be >= 1, got {self.xyz_max_frequency}")

    @property
    def head_dim(self) -> int:
        return self.width // self.heads


def condition_dim(layout: StateLayout) -> int:
    """``state_dim`` of the DiT of a model with a state transition: the ``condition`` dims of the task's state
    ``layout``, of the last context frame's state and of the target frame's (see
    :meth:`gwm_gym.models.world_model.GaussianWorldModel.dynamics_states`)."""
    return 2 * len(layout.condition)


def point_count(layout: StateLayout) -> int:
    """``point_inputs`` of a DiT that places its tokens relative to tracked points: the hand and, in a task with
    objects, the first object, each at the last context frame and at the target frame (see
    :meth:`gwm_gym.models.world_model.GaussianWorldModel.dynamics_points`)."""
    return 2 * (1 + (layout.object is not None))


def point_features(anchors: Tensor, points: Tensor) -> Tensor:
    """``[B, M, P (3 + R)]``: for every token anchor ``[B, M, 3]`` and point ``[B, P, 3]`` the offset
    (point - anchor) / :data:`POINT_SCALE` and the R proximities exp(-d^2 / 2 r^2) of :data:`POINT_RADII`."""
    offset = points[:, None] - anchors[:, :, None]  # [B, M, P, 3]
    d2 = offset.square().sum(-1, keepdim=True)
    radii = torch.tensor(POINT_RADII, dtype=anchors.dtype, device=anchors.device)
    return torch.cat([offset / POINT_SCALE, torch.exp(-d2 / (2 * radii**2))], dim=-1).flatten(2)


def rope_frequencies(config: DiTConfig) -> Tensor:
    """RoPE frequencies ``[P, R / P]`` for P position axes (1 for ``"index"``, 3 for ``"xyz"``)."""
    if config.positions == "index":
        n = config.head_dim // 2
        return (_ROPE_INDEX_BASE ** (-torch.arange(n, dtype=torch.float64) / n)).float()[None]
    n = config.head_dim // 6
    freqs = config.xyz_max_frequency ** (torch.arange(n, dtype=torch.float64) / max(n - 1, 1))
    return freqs.float().expand(3, n).clone()


def rope(positions: Tensor, freqs: Tensor) -> Rope:
    """Rotation tables of ``positions [B, L, P]`` for ``freqs [P, n]``: cos and sin, each ``[B, 1, L, P n]``."""
    angles = (positions[..., None] * freqs).flatten(-2)[:, None]
    return angles.cos(), angles.sin()


def apply_rope(x: Tensor, table: Rope) -> Tensor:
    """Rotate the first 2R channels of ``x [B, h, L, d]`` in R pairs (half-split); the rest pass through."""
    cos, sin = table
    R = cos.shape[-1]
    x1, x2, rest = x[..., :R], x[..., R : 2 * R], x[..., 2 * R :]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos, rest], dim=-1)


class Attention(nn.Module):
    """Multi-head attention from queries ``x`` to a memory, RMSNorm on queries and keys, optional RoPE."""

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        self.heads, self.dropout = config.heads, config.dropout
        self.query = nn.Linear(config.width, config.width, bias=False)
        self.key_value = nn.Linear(config.width, 2 * config.width, bias=False)
        self.query_norm = nn.RMSNorm(config.head_dim)
        self.key_norm = nn.RMSNorm(config.head_dim)
        self.proj = nn.Linear(config.width, config.width)

    def keys_values(self, memory: Tensor, rope_k: Rope | None = None) -> KeysValues:
        """The normed, rotated keys and the values of ``memory [B, S, W]``: ``[B, h, S, d]`` each."""
        B, S, _ = memory.shape
        k, v = self.key_value(memory).view(B, S, 2, self.heads, -1).permute(2, 0, 3, 1, 4)  # [B, h, S, d] each
        k = self.key_norm(k)
        return (k if rope_k is None else apply_rope(k, rope_k)), v

    def forward(self, x: Tensor, memory: Tensor | KeysValues, rope_q: Rope | None = None,
                rope_k: Rope | None = None) -> Tensor:
        """``x [B, L, W]`` attends to ``memory [B, S, W]`` (or to its :meth:`keys_values`, ``rope_k`` then
        unused); returns ``[B, L, W]``."""
        B, L, W = x.shape
        q = self.query_norm(self.query(x).view(B, L, self.heads, -1).transpose(1, 2))  # [B, h, L, d]
        k, v = memory if isinstance(memory, tuple) else self.keys_values(memory, rope_k)
        if rope_q is not None:
            q = apply_rope(q, rope_q)
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(B, L, W))


class MLP(nn.Module):
    """Two-layer GELU MLP ``[..., W] -> [..., W]``."""

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        hidden = round(config.mlp_ratio * config.width)
        self.fc = nn.Linear(config.width, hidden)
        self.proj = nn.Linear(hidden, config.width)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.proj(F.gelu(self.fc(x), approximate="tanh")))


class Block(nn.Module):
    """Self-attention, context cross-attention, action cross-attention and MLP, each under adaLN-Zero."""

    SUBLAYERS = 4

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        self.norms = nn.ModuleList(nn.RMSNorm(config.width) for _ in range(self.SUBLAYERS))
        self.self_attn = Attention(config)
        self.context_attn = Attention(config)
        self.action_attn = Attention(config)
        self.mlp = MLP(config)
        self.modulation = nn.Linear(config.width, 3 * self.SUBLAYERS * config.width)  # shift, scale, gate each

    def forward(self, x: Tensor, noise: Tensor, context: KeysValues, actions: Tensor, rope_x: Rope) -> Tensor:
        """``x [B, M, W]``, ``noise [B, W]``, the context's keys and values for ``context_attn``
        (:meth:`DiT.context_memory`), ``actions [B, A, W]`` -> ``[B, M, W]``."""
        mods = self.modulation(F.silu(noise))[:, None].chunk(3 * self.SUBLAYERS, dim=-1)  # each [B, 1, W]

        def modulated(i: int, h: Tensor) -> Tensor:
            return self.norms[i](h) * (1 + mods[3 * i + 1]) + mods[3 * i]

        h = modulated(0, x)
        x = x + mods[2] * self.self_attn(h, h, rope_x, rope_x)
        x = x + mods[5] * self.context_attn(modulated(1, x), context, rope_x)
        x = x + mods[8] * self.action_attn(modulated(2, x), actions)
        return x + mods[11] * self.mlp(modulated(3, x))


class DiT(nn.Module):
    """The network F of the EDM denoiser over one frame's latent tokens.

    Example:
        >>> cfg = DiTConfig(token_dim=8, num_tokens=16, width=32, depth=1)
        >>> net = DiT(cfg)
        >>> net(torch.zeros(2, 16, 8), torch.zeros(2), torch.zeros(2, 2, 16, 8), torch.zeros(2, 2, 4)).shape
        torch.Size([2, 16, 8])
    """

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        self.config = config
        W = config.width
        stacked = config.token_dim * (1 + config.context_frames * config.stack_context)
        conditions = config.action_history * config.action_dim + config.state_dim
        points = config.point_inputs * (3 + len(POINT_RADII))
        self.token_in = nn.Linear(stacked + conditions * config.stack_actions + points, W)
        self.context_in = nn.Linear(config.token_dim, W)
        self.frame_embedding = nn.Parameter(torch.empty(config.context_frames, W))
        self.context_norm = nn.RMSNorm(W)
        self.action_in = nn.Linear(config.action_dim, W)
        self.action_time_embedding = nn.Parameter(torch.empty(config.action_history, W))
        self.action_norm = nn.RMSNorm(W)
        if config.state_dim:
            self.state_in = nn.Sequential(nn.Linear(config.state_dim, W), nn.RMSNorm(W))
        noise_freqs = _NOISE_MAX_FREQUENCY ** (torch.arange(W // 2, dtype=torch.float64) / max(W // 2 - 1, 1))
        self.register_buffer("noise_freqs", noise_freqs.float(), persistent=False)
        self.register_buffer("rope_freqs", rope_frequencies(config), persistent=False)
        self.noise_mlp = nn.Sequential(nn.Linear(W, W), nn.SiLU(), nn.Linear(W, W))
        if config.num_tasks:
            self.task_embedding = nn.Embedding(config.num_tasks, W)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.depth))
        self.out_norm = nn.RMSNorm(W)
        self.out_modulation = nn.Linear(W, 2 * W)
        self.token_out = nn.Linear(W, config.token_dim)
        self._init_weights()

    def _init_weights(self) -> None:
        """Xavier linears, small embeddings, and the adaLN-Zero zeros: every gate and the output layer start at 0,
        so F is exactly 0 and the denoiser starts as c_skip x."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        nn.init.normal_(self.frame_embedding, std=0.02)
        nn.init.normal_(self.action_time_embedding, std=0.02)
        nn.init.normal_(self.noise_mlp[0].weight, std=0.02)
        nn.init.normal_(self.noise_mlp[2].weight, std=0.02)
        if self.config.num_tasks:
            nn.init.normal_(self.task_embedding.weight, std=0.02)
        for layer in [*(block.modulation for block in self.blocks), self.out_modulation, self.token_out]:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def _check_inputs(
        self, x: Tensor, c_noise: Tensor, context: Tensor, actions: Tensor, positions: Tensor | None,
        states: Tensor | None, points: Tensor | None,
    ) -> None:
        cfg = self.config
        B = x.shape[0]
        M, C, T, A, D = cfg.num_tokens, cfg.token_dim, cfg.context_frames, cfg.action_history, cfg.action_dim
        expected = {"x": (x, (B, M, C)), "c_noise": (c_noise, (B,)), "context": (context, (B, T, M, C)),
                    "actions": (actions, (B, A, D))}
        if cfg.positions == "xyz":
            if positions is None:
                raise ValueError("positions [B, M, 3] are required when config.positions is 'xyz'")
            expected["positions"] = (positions, (B, M, 3))
        elif positions is not None:
            raise ValueError("positions must be None when config.positions is 'index' (RoPE uses the token index)")
        if cfg.state_dim:
            if states is None:
                raise ValueError(f"states [B, {cfg.state_dim}] are required when config.state_dim is {cfg.state_dim}")
            expected["states"] = (states, (B, cfg.state_dim))
        elif states is not None:
            raise ValueError("states must be None when config.state_dim is 0")
        if cfg.point_inputs:
            if points is None:
                raise ValueError(f"points [B, {cfg.point_inputs}, 3] are required when config.point_inputs is "
                                 f"{cfg.point_inputs}")
            expected["points"] = (points, (B, cfg.point_inputs, 3))
        elif points is not None:
            raise ValueError("points must be None when config.point_inputs is 0")
        for name, (value, shape) in expected.items():
            if tuple(value.shape) != shape:
                raise ValueError(f"{name} must be {list(shape)} (B, M, C, T, A, D = {B}, {M}, {C}, {T}, {A}, {D}), "
                                 f"got {list(value.shape)}")

    def _positions(self, positions: Tensor | None, like: Tensor) -> Tensor:
        """The tokens' RoPE positions: ``positions`` for ``"xyz"``, else the token index ``[B, M, 1]``."""
        if positions is not None:
            return positions
        B, M = like.shape[0], self.config.num_tokens
        return torch.arange(M, device=like.device, dtype=like.dtype)[None, :, None].expand(B, M, 1)

    def context_memory(self, context: Tensor, positions: Tensor | None = None) -> list[KeysValues]:
        """Per block, the keys and values its context attention reads from the clean past frames ``context
        [B, T, M, C]`` (``positions`` as :meth:`forward`'s): the same at every noise level, so a sampler computes them
        once per frame and passes them to every call as ``context_memory``."""
        T = context.shape[1]
        rope_c = tuple(t.repeat(1, 1, T, 1) for t in rope(self._positions(positions, context), self.rope_freqs))
        ctx = self.context_in(context) + self.frame_embedding[:, None]  # [B, T, M, W]
        ctx = self.context_norm(ctx.flatten(1, 2))  # [B, T M, W], frame-major like rope_c
        return [block.context_attn.keys_values(ctx, rope_c) for block in self.blocks]

    def forward(
        self, x: Tensor, c_noise: Tensor, context: Tensor, actions: Tensor, positions: Tensor | None = None,
        states: Tensor | None = None, task: Tensor | None = None, points: Tensor | None = None,
        context_memory: list[KeysValues] | None = None,
    ) -> Tensor:
        """Network output F for the noisy next frame.

        Args:
            x: ``[B, M, C]`` noisy target tokens, already scaled by c_in.
            c_noise: ``[B]`` noise conditioning, log(sigma) / 4.
            context: ``[B, T, M, C]`` clean past frames, oldest first, the last one at time t.
            actions: ``[B, A, D]`` actions a_{t-A+1..t}, oldest first (see ``gwm_gym.models.rollout``).
            positions: ``[B, M, 3]`` anchor positions of the tokens (metres) for ``"xyz"``, else None.
            states: ``[B, S]`` the normalised robot-state vector when ``state_dim`` > 0, else None.
            task: ``[B]`` task indices when ``num_tasks`` > 0 (not read otherwise).
            points: ``[B, P, 3]`` tracked points (metres) when ``point_inputs`` > 0, else None.
            context_memory: :meth:`context_memory` of ``context`` and ``positions``, computed once for all the
                sampler's calls on one frame (None: computed here).

        Returns:
            ``[B, M, C]``.

        Raises:
            ValueError: on a shape that does not match the config, naming the input.
        """
        self._check_inputs(x, c_noise, context, actions, positions, states, points)
        B, M, _ = x.shape
        task = check_task(task, self.config.num_tasks, B)
        if context_memory is None:
            context_memory = self.context_memory(context, positions)
        elif len(context_memory) != len(self.blocks):
            raise ValueError(f"context_memory must hold one entry per block ({len(self.blocks)}), got "
                             f"{len(context_memory)}")
        positions = self._positions(positions, x)
        rope_x = rope(positions, self.rope_freqs)  # cos, sin [B, 1, M, R]

        angles = c_noise[:, None] * self.noise_freqs  # [B, W / 2]
        noise = self.noise_mlp(torch.cat([angles.cos(), angles.sin()], dim=-1))  # [B, W]
        if task is not None:
            noise = noise + self.task_embedding(task)
        act = self.action_norm(self.action_in(actions) + self.action_time_embedding)  # [B, A, W]
        if states is not None:
            act = torch.cat([act, self.state_in(states)[:, None]], dim=1)  # [B, A + 1, W]

        stacked = [x, *context.unbind(1)] if self.config.stack_context else [x]
        if self.config.stack_actions:
            stacked.append(actions.flatten(1)[:, None].expand(B, M, -1))
            if states is not None:
                stacked.append(states[:, None].expand(B, M, -1))
        if points is not None:
            stacked.append(point_features(positions, points))
        h = self.token_in(torch.cat(stacked, dim=-1))  # [B, M, W]
        for block, memory in zip(self.blocks, context_memory):
            h = block(h, noise, memory, act, rope_x)
        shift, scale = self.out_modulation(F.silu(noise))[:, None].chunk(2, dim=-1)  # [B, 1, W] each
        return self.token_out(self.out_norm(h) * (1 + scale) + shift)
