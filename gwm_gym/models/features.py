"""The world model as a visual encoder: the DiT's hidden tokens at the first denoising step, pooled to a vector.

Dimensions: B batch, T context frames, M latent tokens, C latent channels, A action history, D action dims,
S the task's flat state, W the DiT's width, F = 2 W (``"max_mean"``) or W features.

The GWM paper feeds imitation policies "the feature vector after the first denoising step in the diffusion
process". Here that is the DiT's last hidden tokens at the sampler's first network call (noise level
``sigma_max``), normalised by the DiT's own output RMSNorm (the raw residual stream is several times larger and
heavy-tailed; a policy's MLP wants unit scale), before the noise-level modulation (a constant affine map at a
fixed sigma) and the output projection. The DiT is conditioned as
:meth:`~gwm_gym.models.world_model.GaussianWorldModel.dream_step` conditions it: the T context frames (as
:meth:`~gwm_gym.models.world_model.GaussianWorldModel.dynamics_context` gives them), the action history, the
anchors, and with a state transition the states of the current frame and the transition's next one (the
features then read the robot state and, with point inputs, the hand and object positions, as the dream does).

The noisy target the sampler starts from is pure noise at ``sigma_max``. By default it is zeros, the noise's
mean: a policy encoder must give the same features for the same frames, and at ``sigma_max`` the noise would
drown the clean target anyway (its share of the input is ``sigma_data / sigma_max``, a tenth for the shipped
models). A generator instead draws the noise exactly as the sampler does.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from gwm_gym.models.edm import preconditioning
from gwm_gym.models.noise import Generators, normal
from gwm_gym.models.world_model import GaussianWorldModel

POOLS = ("max_mean", "mean", "max")


def pool_tokens(tokens: Tensor, pool: str) -> Tensor:
    """``tokens [B, M, W]`` pooled over M: ``[B, 2 W]`` (``"max_mean"``: max, then mean), ``[B, W]`` (``"mean"``,
    ``"max"``) or ``[B, M W]`` (``"flatten"``)."""
    if pool == "flatten":
        return tokens.flatten(1)
    if pool == "mean":
        return tokens.mean(dim=1)
    if pool == "max":
        return tokens.amax(dim=1)
    return torch.cat([tokens.amax(dim=1), tokens.mean(dim=1)], dim=-1)


class GWMFeatures(nn.Module):
    """The DiT's features after the first denoising step: hidden tokens ``[B, M, W]`` pooled to ``[B, F]``.

    Args:
        model: the world model; it is held (not copied) and kept in eval mode.
        pool: over the tokens: ``"max_mean"`` (max then mean, F = 2 W, as the set extractors of
            :mod:`gwm_gym.agents.extractors` pool), ``"mean"`` or ``"max"`` (F = W).
        sigma: the noise level of the step, > 0; None: the sampler's first, ``model.config.edm.sigma_max``.
        frozen: no gradients and eval mode throughout; False lets the DiT's parameters train with whatever
            reads the features (its train mode then follows this module's). The state transition, which gives
            the DiT its next state, never trains here.
        task: the task of every row, for a model of several tasks; None for a single-task model.

    Raises:
        ValueError: an unknown ``pool``, a ``sigma`` not > 0, a task the model does not cover, or a model whose
            transition tracks the hand's target (:attr:`GaussianWorldModel.hand_target`: the policy's observations do
            not hold it).

    Example:
        >>> features = GWMFeatures(gwm_gym.load("reach-v3"))                       # doctest: +SKIP
        >>> features(context, anchors, past_actions, obs).shape                   # doctest: +SKIP
        torch.Size([1, 256])
    """

    def __init__(self, model: GaussianWorldModel, pool: str = "max_mean", sigma: float | None = None,
                 frozen: bool = True, task: str | None = None) -> None:
        super().__init__()
        if pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
        if model.hand_target:
            raise ValueError("this model's state transition tracks the hand's target, which the policy's observations "
                             "do not hold: use a model trained without --transition-hand-target for GWM features")
        sigma = model.config.edm.sigma_max if sigma is None else float(sigma)
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        self.model, self.pool, self.sigma, self.frozen = model, pool, sigma, frozen
        self.task = None if task is None else model.task_index(task)
        self.train(self.training)

    @property
    def features_dim(self) -> int:
        """F, the width of a pooled feature."""
        return self.model.config.dit.width * (2 if self.pool == "max_mean" else 1)

    def apply(self, fn: Callable[[nn.Module], None]) -> GWMFeatures:
        """``fn(self)`` alone: the held world model is pretrained, and policy libraries initialise their networks
        through ``apply`` (SB3's ``ActorCriticPolicy`` re-initialises its features extractor's linears with
        ``ortho_init``, PPO's default), which would overwrite the DiT."""
        fn(self)
        return self

    def train(self, mode: bool = True) -> GWMFeatures:
        """Set this module's mode; the world model stays in eval mode, its DiT follows ``mode`` unless frozen."""
        super().train(mode)
        self.model.eval()
        if not self.frozen:
            self.model.denoiser.network.train(mode)
        return self

    def tokens(self, context: Tensor, anchors: Tensor, past_actions: Tensor, obs: Tensor | None = None,
               action: Tensor | None = None, generator: Generators | None = None) -> Tensor:
        """The DiT's normalised last hidden tokens at the first denoising step.

        Args:
            context: ``[B, T, M, C]`` normalised latents of the context frames, oldest first, the last one now
                (start padded, as :meth:`~gwm_gym.envs.real.RealEnv.context_latents` gives them).
            anchors: ``[B, M, 3]`` the episode's token anchors, metres.
            past_actions: ``[B, A - 1, D]`` the actions before the current frame, oldest first.
            obs: ``[B, S]`` the task's flat state now (any float dtype); needed by a model with a state
                transition, not read otherwise.
            action: ``[B, D]`` the action about to be taken; None: zeros (a policy has not chosen it yet).
            generator: one, or one per row: draw the noisy target as the sampler does; None: zeros.

        Returns:
            ``[B, M, W]``, each token RMS-normalised (times the norm's learned gain).

        Raises:
            ValueError: a model with a state transition is given no ``obs``, or a shape does not fit the model.
        """
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return self._tokens(context, anchors, past_actions, obs, action, generator)

    def forward(self, context: Tensor, anchors: Tensor, past_actions: Tensor, obs: Tensor | None = None,
                action: Tensor | None = None, generator: Generators | None = None) -> Tensor:
        """:meth:`tokens` pooled over the M tokens: ``[B, F]``."""
        return pool_tokens(self.tokens(context, anchors, past_actions, obs, action, generator), self.pool)

    def _tokens(self, context: Tensor, anchors: Tensor, past_actions: Tensor, obs: Tensor | None,
                action: Tensor | None, generator: Generators | None) -> Tensor:
        model, dit = self.model, self.model.config.dit
        B, _, M, C = context.shape
        if action is None:
            action = past_actions.new_zeros(B, dit.action_dim)
        history = torch.cat([past_actions, action[:, None]], dim=1)  # [B, A, D]
        task = None if self.task is None else torch.full((B,), self.task, dtype=torch.long, device=context.device)
        states = points = None
        if model.transition is not None:
            if obs is None:
                raise ValueError("this model's dynamics are conditioned on the robot state: pass obs [B, S], the "
                                 "state of the current frame")
            with torch.no_grad():
                next_obs = model.transition(obs, history, task)
            states, points = model.dynamics_states(obs, next_obs), model.dynamics_points(obs, next_obs)
        cond = model.dit_condition(anchors, task, states, points)
        sigma = context.new_full((B,), self.sigma)
        _, _, c_in, c_noise = preconditioning(sigma, model.denoiser.sigma_data)
        if generator is None:
            x = context.new_zeros(B, M, C)
        else:
            x = normal((B, M, C), generator, context.dtype).to(context.device) * self.sigma
        network, hidden = model.denoiser.network, []
        hook = network.out_norm.register_forward_hook(lambda module, inputs, output: hidden.append(output))
        try:
            network(c_in[:, None, None] * x, c_noise, context=model.dynamics_context(context), actions=history,
                    **cond)
        finally:
            hook.remove()
        return hidden[0]
