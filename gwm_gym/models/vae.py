"""The 3D Gaussian VAE: a cross-attention encoder from anchor queries to all Gaussians, a KL bottleneck, a
self-attention decoder that turns every latent token into k Gaussians, and its Chamfer + render loss.

Dimensions: B scenes, N input Gaussians, M latent tokens (one per anchor), k Gaussians decoded per token,
C latent channels, D model width, F Fourier frequencies, V cameras, H x W pixels.

The queries are built from anchor positions only: by default the farthest point sample of the scene's own
centres (the paper), or anchors the caller fixes once per episode so that token i stays at one place (DESIGN
section 3). By default the decoder sees the latent tokens alone, never the anchors or the input points, so it
cannot copy them and every Gaussian it emits is carried by the latent code.

With ``hand_tokens`` K > 0, the last K tokens follow the robot's hand: their anchors are the hand's position in
that frame plus fixed offsets (:func:`hand_offsets`), and every token decodes its Gaussians as offsets from its
own anchor, which the decoder then also sees. The gripper's thin parts, which a token anchored where the hand
was at the start must reach for, are then near-constant codes placed wherever the hand is; in a dream the hand
comes from the predicted state, so the decoded arm goes where the state goes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gwm_gym.camera import Camera
from gwm_gym.metrics import moved_mask
from gwm_gym.models.chamfer import chamfer_distance
from gwm_gym.models.noise import Generators, normal
from gwm_gym.render import RenderConfig, RenderOutput, rasterize
from gwm_gym.splats import PACKED_DIM, Gaussians, farthest_point_sample

_ATTRIBUTE_DIM = 11  # normalised log-scale 3, quaternion 4, opacity 1, rgb 3
_LOGVAR_RANGE = (-30.0, 20.0)  # keeps exp(logvar) finite in float32
# Opacity below which a Gaussian counts as padding when no mask is given: the rasterizer skips any splat whose
# alpha falls below its default alpha_min of 1/255, so such a Gaussian can never be seen.
PADDING_OPACITY = 1 / 255


@dataclass(frozen=True)
class GaussianVAEConfig:
    """Size of the Gaussian VAE (CPU defaults: 64 tokens x 32 Gaussians = 2048 decoded, width 128).

    Attributes:
        num_tokens: M, latent tokens (anchors) per scene.
        gaussians_per_token: k, Gaussians each token decodes to; the decoder emits M k per scene.
        latent_dim: C, channels of a latent token after the KL bottleneck.
        width: D, transformer width; a multiple of ``heads``.
        heads: attention heads.
        encoder_layers: L, cross-attention blocks from the queries to all Gaussians.
        decoder_layers: self-attention blocks over the latent tokens.
        mlp_ratio: MLP hidden width over D.
        fourier_frequencies: F, centres are embedded as xyz and sin/cos(2^j pi xyz) for j < F.
        scale_min: smallest decoded scale, metres, > 0.
        scale_max: largest decoded scale, metres, > scale_min (large translucent splats are slow to render).
        hand_tokens: K, the last K tokens follow the hand and every token decodes around its anchor (see the
            module docstring); 0: FPS anchors only, decoded from the latents alone.
        hand_radius: radius of the hand tokens' offsets from the hand, metres (about the gripper's size).
    """

    num_tokens: int = 64
    gaussians_per_token: int = 32
    latent_dim: int = 32
    width: int = 128
    heads: int = 4
    encoder_layers: int = 2
    decoder_layers: int = 2
    mlp_ratio: float = 4.0
    fourier_frequencies: int = 8
    scale_min: float = 1e-3
    scale_max: float = 0.05
    hand_tokens: int = 0
    hand_radius: float = 0.05

    def __post_init__(self) -> None:
        for name in ("num_tokens", "gaussians_per_token", "latent_dim", "width", "heads", "encoder_layers",
                     "decoder_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be a multiple of heads {self.heads}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be > 0, got {self.mlp_ratio}")
        if self.fourier_frequencies < 0:
            raise ValueError(f"fourier_frequencies must be >= 0, got {self.fourier_frequencies}")
        if not 0 < self.scale_min < self.scale_max:
            raise ValueError(f"need 0 < scale_min < scale_max, got {self.scale_min} and {self.scale_max}")
        if not 0 <= self.hand_tokens < self.num_tokens:
            raise ValueError(f"hand_tokens must be in [0, num_tokens={self.num_tokens}), got {self.hand_tokens}")
        if self.hand_radius <= 0:
            raise ValueError(f"hand_radius must be > 0, got {self.hand_radius}")

    @property
    def position_dim(self) -> int:
        """Width of the Fourier position embedding, 3 + 6 F."""
        return 3 + 6 * self.fourier_frequencies


@dataclass(frozen=True)
class VAELossConfig:
    """Weights of the VAE loss terms and the rasterizer used for the render term.

    Attributes:
        chamfer_weight: weight of the Chamfer distance of the centres (metres), >= 0.
        render_weight: weight of the L1 error of the rendered rgb, >= 0.
        depth_weight: weight of the L1 error of the rendered depth (metres) where the target is opaque, >= 0.
        kl_weight: weight of the KL divergence to N(0, I), per latent element, >= 0 (0 allowed).
        temporal_weight: weight of the temporal term (see :func:`vae_loss`'s ``pairs``), >= 0; 0 leaves it out.
        foreground_weight: extra weight, >= 0, of the render error on the pixels where the target is not the
            static background (``gwm_gym.metrics.moved_mask`` of target and background: the arm, the objects), which
            cover a small part of a frame; the rgb term is then the weighted mean (with :func:`vae_loss`'s
            ``background`` given). 0: every pixel alike.
        render: rasterizer options for both renders.
    """

    chamfer_weight: float = 1.0
    render_weight: float = 1.0
    depth_weight: float = 0.0
    kl_weight: float = 1e-4
    temporal_weight: float = 0.0
    foreground_weight: float = 0.0
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        for name in ("chamfer_weight", "render_weight", "depth_weight", "kl_weight", "temporal_weight",
                     "foreground_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class VAEEncoding:
    """The posterior over latent tokens of B scenes.

    Attributes:
        mean: ``[B, M, C]`` posterior mean.
        logvar: ``[B, M, C]`` posterior log variance.
        latents: ``[B, M, C]`` a reparameterised sample when a generator was given, else ``mean``.
        anchors: ``[B, M, 3]`` the query positions (metres); token i summarises the scene around anchor i.
    """

    mean: Tensor
    logvar: Tensor
    latents: Tensor
    anchors: Tensor

    def kl(self) -> Tensor:
        """KL(q || N(0, I)) per element, ``[B, M, C]``."""
        return 0.5 * (self.mean.square() + self.logvar.exp() - 1 - self.logvar)


@dataclass
class VAELoss:
    """The VAE loss and its terms (each a scalar tensor), plus the prediction's render for logging.

    Attributes:
        total: weighted sum to minimise.
        chamfer: mean Chamfer distance of the centres, metres.
        render: mean L1 rgb error.
        depth: mean L1 depth error over opaque target pixels, metres (0 when ``depth_weight`` is 0).
        kl: mean KL per latent element.
        temporal: mean squared change of the posterior means between paired frames, per element, in units of each
            channel's variance over the batch (0 without pairs).
        prediction: render of the decoded Gaussians, ``[B, V, H, W, ...]``.
    """

    total: Tensor
    chamfer: Tensor
    render: Tensor
    depth: Tensor
    kl: Tensor
    temporal: Tensor
    prediction: RenderOutput


def fourier_embedding(xyz: Tensor, num_frequencies: int) -> Tensor:
    """``xyz [..., 3]`` -> ``[..., 3 + 6 F]``: xyz, then sin and cos of 2^j pi xyz for j = 0..F-1."""
    freqs = math.pi * 2.0 ** torch.arange(num_frequencies, device=xyz.device, dtype=xyz.dtype)  # [F]
    angles = (xyz[..., None] * freqs).flatten(-2)  # [..., 3 F]
    return torch.cat([xyz, angles.sin(), angles.cos()], dim=-1)


def hand_offsets(count: int, radius: float) -> Tensor:
    """``[count, 3]`` float32 offsets of the hand tokens' anchors from the hand: a Fibonacci lattice on the sphere
    of ``radius`` metres (one point, the hand itself, when ``count`` is 1)."""
    if count == 1:
        return torch.zeros(1, 3)
    i = torch.arange(count, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / count
    ring = (1 - z.square()).sqrt()
    angle = math.pi * (1 + 5**0.5) * i
    return (radius * torch.stack([ring * angle.cos(), ring * angle.sin(), z], dim=-1)).float()


def valid_mask(gaussians: Gaussians, mask: Tensor | None = None, min_valid: int = 1) -> Tensor:
    """The ``[B, N]`` bool mask of Gaussians to use: ``mask`` checked, or by default those with opacity
    >= :data:`PADDING_OPACITY` (reconstruction pads with transparent copies).

    Raises:
        ValueError: ``mask`` is not a bool ``[B, N]`` tensor, or some scene has fewer than ``min_valid``.
    """
    B, N = gaussians.batch_size, gaussians.num_splats
    if mask is None:
        mask = gaussians.opacities >= PADDING_OPACITY
    elif mask.dtype != torch.bool or tuple(mask.shape) != (B, N):
        raise ValueError(f"mask must be a bool [B, N] = {[B, N]} tensor, got {mask.dtype} {list(mask.shape)}")
    valid = mask.sum(dim=1)
    if (valid < min_valid).any():
        raise ValueError(f"every scene needs at least {min_valid} valid Gaussians, got {valid.tolist()}")
    return mask


class _Attention(nn.Module):
    """Multi-head attention from ``x [B, L, D]`` to ``memory [B, S, D]`` with an optional key mask ``[B, S]``."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(width, width)
        self.key_value = nn.Linear(width, 2 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: Tensor, memory: Tensor, key_mask: Tensor | None = None) -> Tensor:
        B, L, D = x.shape
        S = memory.shape[1]
        q = self.query(x).view(B, L, self.heads, -1).transpose(1, 2)  # [B, h, L, D / h]
        k, v = self.key_value(memory).view(B, S, 2, self.heads, -1).permute(2, 0, 3, 1, 4)  # [B, h, S, D / h]
        mask = None if key_mask is None else key_mask[:, None, None]  # [B, 1, 1, S]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(B, L, D))


class _Block(nn.Module):
    """Pre-LayerNorm transformer block: attention to a memory (itself for self-attention), then an MLP."""

    def __init__(self, config: GaussianVAEConfig, cross: bool) -> None:
        super().__init__()
        D = config.width
        self.norm = nn.LayerNorm(D)
        self.memory_norm = nn.LayerNorm(D) if cross else None
        self.attn = _Attention(D, config.heads)
        self.mlp_norm = nn.LayerNorm(D)
        hidden = round(config.mlp_ratio * D)
        self.mlp = nn.Sequential(nn.Linear(D, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, D))

    def forward(self, x: Tensor, memory: Tensor | None = None, key_mask: Tensor | None = None) -> Tensor:
        """``x [B, L, D]``; ``memory [B, S, D]`` for cross-attention, None for self-attention."""
        h = self.norm(x)
        memory = h if self.memory_norm is None else self.memory_norm(memory)
        x = x + self.attn(h, memory, key_mask)
        return x + self.mlp(self.mlp_norm(x))


class GaussianVAE(nn.Module):
    """Encode B scenes of N Gaussians into ``[B, M, C]`` latent tokens and decode them into M k Gaussians.

    Example:
        >>> vae = GaussianVAE(GaussianVAEConfig(num_tokens=4, gaussians_per_token=8, width=32, heads=2))
        >>> g = Gaussians.unpack(torch.cat([torch.rand(2, 50, 3), torch.full((2, 50, 3), 0.01),
        ...     torch.tensor([1.0, 0, 0, 0]).expand(2, 50, 4), torch.full((2, 50, 1), 0.9),
        ...     torch.rand(2, 50, 3)], -1))
        >>> enc = vae.encode(g)
        >>> enc.latents.shape, vae.decode(enc.latents).num_splats
        (torch.Size([2, 4, 32]), 32)
    """

    def __init__(self, config: GaussianVAEConfig = GaussianVAEConfig()) -> None:
        super().__init__()
        self.config = config
        D, C = config.width, config.latent_dim
        self.point_in = nn.Linear(config.position_dim + _ATTRIBUTE_DIM, D)
        self.query_in = nn.Linear(config.position_dim, D)
        self.encoder = nn.ModuleList(_Block(config, cross=True) for _ in range(config.encoder_layers))
        self.to_posterior = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, 2 * C))
        self.latent_in = nn.Linear(C, D)
        self.decoder = nn.ModuleList(_Block(config, cross=False) for _ in range(config.decoder_layers))
        self.head = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, config.gaussians_per_token * PACKED_DIM))
        if config.hand_tokens:
            self.anchor_in = nn.Linear(config.position_dim, D)  # the decoder's view of each token's anchor
            self.hand_role = nn.Parameter(torch.empty(config.hand_tokens, D))  # tells a hand token from the rest
            self.register_buffer("hand_offsets", hand_offsets(config.hand_tokens, config.hand_radius),
                                 persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        """Xavier linears with zero biases; the head starts small so the first decoded scene is a tight blob."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        nn.init.normal_(self.head[1].weight, std=0.02)
        if self.config.hand_tokens:
            nn.init.normal_(self.hand_role, std=0.02)

    def _with_role(self, x: Tensor) -> Tensor:
        """``x [B, M, D]`` with the hand tokens' role added to its last K rows."""
        K = self.config.hand_tokens
        return torch.cat([x[:, :-K], x[:, -K:] + self.hand_role], dim=1) if K else x

    def _features(self, gaussians: Gaussians) -> Tensor:
        """Per-Gaussian input features ``[B, N, 3 + 6 F + 11]``: position embedding, then the attributes."""
        cfg = self.config
        log_lo, log_hi = math.log(cfg.scale_min), math.log(cfg.scale_max)
        scale = (gaussians.scales.log() - log_lo) / (log_hi - log_lo)  # 0..1 across the decoder's range
        quats = gaussians.quats * torch.where(gaussians.quats[..., :1] < 0, -1.0, 1.0)  # q and -q: one rotation
        return torch.cat([fourier_embedding(gaussians.means, cfg.fourier_frequencies), scale, quats,
                          gaussians.opacities[..., None], gaussians.colors], dim=-1)

    def anchors(self, gaussians: Gaussians, mask: Tensor | None = None, hand: Tensor | None = None) -> Tensor:
        """Farthest point sample of the valid centres, from the first valid one, then the hand tokens' anchors
        around ``hand``: ``[B, M, 3]`` metres.

        Call it on an episode's first frame and pass the result to :meth:`encode` for every frame to keep
        token i at one place through the episode (with hand tokens, moved by :meth:`follow_hand` to each
        frame's hand).

        Args:
            gaussians: B scenes of N Gaussians.
            mask: optional ``[B, N]`` bool of valid Gaussians; None keeps those with opacity >= 1/255.
            hand: ``[B, 3]`` hand positions, metres; needed with hand tokens, ignored without.

        Raises:
            ValueError: hand tokens and no ``hand``.
        """
        M, K = self.config.num_tokens, self.config.hand_tokens
        mask = valid_mask(gaussians, mask, M)
        first_valid = mask.to(torch.uint8).argmax(dim=1)  # [B]
        index = farthest_point_sample(gaussians.means, M - K, start=first_valid, mask=mask)
        fps = gaussians.means.gather(1, index[..., None].expand(-1, -1, 3)).detach()
        if not K:
            return fps
        return self.follow_hand(torch.cat([fps, fps.new_zeros(fps.shape[0], K, 3)], dim=1), hand)

    def follow_hand(self, anchors: Tensor, hand: Tensor | None) -> Tensor:
        """``anchors [..., M, 3]`` with the hand tokens' anchors at ``hand [..., 3]`` plus their offsets (the
        anchors themselves without hand tokens).

        Raises:
            ValueError: hand tokens and no ``hand``, or a ``hand`` whose shape does not match.
        """
        K = self.config.hand_tokens
        if not K:
            return anchors
        if hand is None or hand.shape != (*anchors.shape[:-2], 3):
            raise ValueError(f"a VAE with {K} hand tokens needs the hand position [..., 3] of every scene "
                             f"(anchors {list(anchors.shape)}), got {None if hand is None else list(hand.shape)}")
        around = hand[..., None, :].to(anchors) + self.hand_offsets.to(anchors)  # [..., K, 3]
        return torch.cat([anchors[..., :-K, :], around], dim=-2)

    def encode(
        self,
        gaussians: Gaussians,
        mask: Tensor | None = None,
        anchors: Tensor | None = None,
        generator: Generators | None = None,
    ) -> VAEEncoding:
        """Posterior over the latent tokens.

        Args:
            gaussians: B scenes of N >= M Gaussians; the result does not depend on their order when
                ``anchors`` is given.
            mask: optional ``[B, N]`` bool, True for Gaussians to encode; None ignores those with opacity
                below 1/255 (reconstruction padding). At least M per scene.
            anchors: optional ``[B, M, 3]`` query positions in metres; None runs :meth:`anchors` on this scene.
            generator: when given, ``latents`` is a reparameterised sample drawn from it (or row b's from generator b
                of a sequence, see :func:`~gwm_gym.models.noise.normal`); else the mean.

        Returns:
            :class:`VAEEncoding` with ``[B, M, C]`` tensors.

        Raises:
            ValueError: a mask or anchors of the wrong shape, or a scene with fewer than M valid Gaussians.
        """
        cfg = self.config
        B, M = gaussians.batch_size, cfg.num_tokens
        mask = valid_mask(gaussians, mask, self.config.num_tokens)
        if anchors is None:
            anchors = self.anchors(gaussians, mask)
        elif tuple(anchors.shape) != (B, M, 3):
            raise ValueError(f"anchors must be [B, M, 3] = {[B, M, 3]}, got {list(anchors.shape)}")
        anchors = anchors.to(gaussians.means)

        memory = self.point_in(self._features(gaussians))  # [B, N, D]
        x = self._with_role(self.query_in(fourier_embedding(anchors, cfg.fourier_frequencies)))  # [B, M, D]
        for block in self.encoder:
            x = block(x, memory, mask)
        mean, logvar = self.to_posterior(x).chunk(2, dim=-1)  # [B, M, C] each
        logvar = logvar.clamp(*_LOGVAR_RANGE)
        latents = mean
        if generator is not None:
            noise = normal(mean.shape, generator, mean.dtype)
            latents = mean + (0.5 * logvar).exp() * noise.to(mean.device)
        return VAEEncoding(mean=mean, logvar=logvar, latents=latents, anchors=anchors)

    def decode(self, latents: Tensor, anchors: Tensor | None = None) -> Gaussians:
        """Gaussians from latent tokens (and, with hand tokens, around the anchors they were encoded at).

        Args:
            latents: ``[B, M, C]``.
            anchors: ``[B, M, 3]`` the anchors of :meth:`encode` (hand tokens at the hand of this frame); needed
                with hand tokens, ignored without.

        Returns:
            Gaussians with M k splats per scene, token-major (token i's Gaussians are ``i k .. i k + k - 1``):
            scales in [scale_min, scale_max], opacities and colours in (0, 1) by sigmoids, unit quaternions.

        Raises:
            ValueError: latents or anchors of the wrong shape, or hand tokens and no anchors.
        """
        cfg = self.config
        if latents.ndim != 3 or latents.shape[1:] != (cfg.num_tokens, cfg.latent_dim):
            raise ValueError(f"latents must be [B, M={cfg.num_tokens}, C={cfg.latent_dim}], got {list(latents.shape)}")
        B, M, _ = latents.shape
        x = self.latent_in(latents)  # [B, M, D]
        if cfg.hand_tokens:
            if anchors is None or anchors.shape != (B, M, 3):
                raise ValueError(f"a VAE with hand tokens decodes around anchors [B, M, 3] = {[B, M, 3]}, got "
                                 f"{None if anchors is None else list(anchors.shape)}")
            anchors = anchors.to(x)
            x = self._with_role(x + self.anchor_in(fourier_embedding(anchors, cfg.fourier_frequencies)))
        for block in self.decoder:
            x = block(x)
        # float32 Gaussians under a bf16 autocast too: unit quaternions and scales do not survive bfloat16
        raw = self.head(x).float().view(B, M * cfg.gaussians_per_token, PACKED_DIM)  # [B, M k, 14]
        means, raw_scale, raw_quat, raw_opacity, raw_color = raw.split([3, 3, 4, 1, 3], dim=-1)
        if cfg.hand_tokens:
            means = means + anchors.float().repeat_interleave(cfg.gaussians_per_token, dim=1)
        log_lo, log_hi = math.log(cfg.scale_min), math.log(cfg.scale_max)
        scales = (log_lo + (log_hi - log_lo) * torch.sigmoid(raw_scale)).exp()
        # Offset by the identity rotation so a zero output is a valid quaternion, not a 0/0.
        quats = F.normalize(raw_quat + raw_quat.new_tensor([1.0, 0.0, 0.0, 0.0]), dim=-1, eps=1e-6)
        return Gaussians(means=means, scales=scales, quats=quats, opacities=torch.sigmoid(raw_opacity[..., 0]),
                         colors=torch.sigmoid(raw_color))


def vae_loss(
    vae: GaussianVAE,
    gaussians: Gaussians,
    camera: Camera,
    generator: Generators | None,
    config: VAELossConfig = VAELossConfig(),
    *,
    mask: Tensor | None = None,
    anchors: Tensor | None = None,
    background: Tensor | None = None,
    target: RenderOutput | None = None,
    pairs: Tensor | None = None,
) -> VAELoss:
    """The VAE training loss: Chamfer(centres) + L1(render) [+ L1(depth)] + KL [+ temporal], each weighted by
    ``config``.

    The decoded Gaussians are rendered from the capture cameras and compared with renders of the input
    Gaussians (or with ``target``, to reuse renders across steps).

    Args:
        vae: the model.
        gaussians: B scenes of N input Gaussians.
        camera: the V capture cameras, shared by all scenes, on the Gaussians' device.
        generator: source of the reparameterisation noise; None trains on the posterior mean.
        config: loss weights and rasterizer options.
        mask: optional ``[B, N]`` bool of valid input Gaussians (see :meth:`GaussianVAE.encode`); only valid
            centres enter the Chamfer distance.
        anchors: optional ``[B, M, 3]`` query positions.
        background: rgb ``[3]`` or image ``[B, V, H, W, 3]`` behind both renders; black if None.
        target: renders of ``gaussians`` from ``camera`` over ``background``; rendered here when None.
        pairs: optional ``[P, 2]`` batch rows of consecutive frames of one episode (earlier, later; same anchors).
            The temporal term is the squared change of their posterior means, each channel divided by its
            variance over the batch. Changes that the render and Chamfer terms do not need then cost, so the
            latents move with what the scene moves, not with whatever the encoder's mean drifts to.

    Returns:
        :class:`VAELoss`.

    Raises:
        ValueError: ``pairs`` is not an integer ``[P, 2]`` tensor of rows in ``[0, B)``.
    """
    mask = valid_mask(gaussians, mask, vae.config.num_tokens)
    encoding = vae.encode(gaussians, mask=mask, anchors=anchors, generator=generator)
    decoded = vae.decode(encoding.latents, encoding.anchors)
    if target is None:
        with torch.no_grad():
            target = rasterize(gaussians.detach(), camera, background, config.render)
    prediction = rasterize(decoded, camera, background, config.render)

    chamfer = chamfer_distance(decoded.means, gaussians.means, target_mask=mask).mean()
    error = (prediction.rgb - target.rgb).abs()
    if config.foreground_weight > 0 and background is not None:
        weight = 1 + config.foreground_weight * moved_mask(target.rgb, background.expand_as(target.rgb)).float()
        render = (error * weight[..., None]).sum() / (weight.sum() * error.shape[-1])
    else:
        render = error.mean()
    depth = render.new_zeros(())
    if config.depth_weight > 0:
        opaque = target.alpha > 0.5  # [B, V, H, W]
        depth = ((prediction.depth - target.depth).abs() * opaque).sum() / opaque.sum().clamp_min(1)
    kl = encoding.kl().mean()
    temporal = render.new_zeros(())
    if pairs is not None:
        B = gaussians.batch_size
        if (pairs.is_floating_point() or pairs.dtype == torch.bool or pairs.ndim != 2 or pairs.shape[1] != 2
                or len(pairs) == 0 or bool(((pairs < 0) | (pairs >= B)).any())):
            raise ValueError(f"pairs must be a non-empty integer [P, 2] tensor of rows in [0, B={B}), got "
                             f"{pairs.dtype} {list(pairs.shape)}")
        mean = encoding.mean
        spread = mean.detach().flatten(0, 1).var(dim=0).clamp_min(1e-8)  # [C]
        temporal = ((mean[pairs[:, 1]] - mean[pairs[:, 0]]).square() / spread).mean()
    total = (config.chamfer_weight * chamfer + config.render_weight * render + config.depth_weight * depth
             + config.kl_weight * kl + config.temporal_weight * temporal)
    return VAELoss(total=total, chamfer=chamfer, render=render, depth=depth, kl=kl, temporal=temporal,
                   prediction=prediction)
