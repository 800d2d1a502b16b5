"""SB3 feature extractors for the dream's observation modes: splats and latent tokens as unordered sets.

Dimensions: B batch, N splats, M latent tokens, C latent channels, F features per element, H hidden width.

Both set modes are pooled, not flattened: the splats of a frame come in no meaningful order, and latent
tokens are anchored per episode, so token i sits at a different place in another episode. Each element goes
through a shared MLP; the max and the mean over the set make a permutation-invariant summary that a linear
head maps to the features. ``anchors`` (where the latent tokens sit) are a set too: each anchor's Fourier
embedding through the same kind of MLP; beside ``latent`` in a ``Dict``, each token's channels and its anchor's
embedding go through one MLP together, so the policy knows where each token's content is. ``rgb`` uses SB3's
``NatureCNN`` (a 64x64 image leaves a 4x4 map after its three convolutions). ``state`` (the task's flat state,
e.g. MetaWorld's 39 dims) is flattened, and a ``Dict`` of modes gets each key's own extractor, their features
concatenated (:class:`ModesExtractor`).

:class:`GWMFeaturesExtractor` is the GWM paper's policy input instead: the world model's DiT features after the
first denoising step (:mod:`gwm_gym.models.features`), read from a real twin's moment
(:class:`~gwm_gym.wrappers.moment.MomentObservation`), frozen or fine-tuned with the policy.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, NatureCNN
from torch import Tensor, nn

import gwm_gym
from gwm_gym.envs.observations import STATE_MODES
from gwm_gym.models.features import GWMFeatures
from gwm_gym.models.vae import fourier_embedding
from gwm_gym.splats import PACKED_DIM, PACKED_LAYOUT
from gwm_gym.wrappers.moment import moment_space

OPACITY = PACKED_LAYOUT.index("opacity")
MIN_OPACITY = 1 / 255
"""splats below this opacity are padding: they change no pixel of an 8-bit render"""


def masked_max_mean(h: Tensor, weights: Tensor) -> Tensor:
    """Max over elements with positive weight and weighted mean over all, concatenated.

    Args:
        h: ``[B, N, H]`` element features.
        weights: ``[B, N]`` non-negative weights; 0 marks padding.

    Returns:
        ``[B, 2 H]``; a set with no weighted element pools to zeros.
    """
    present = weights > 0  # [B, N]
    maximum = h.masked_fill(~present[..., None], float("-inf")).amax(dim=1)  # [B, H]
    maximum = torch.where(present.any(dim=1, keepdim=True), maximum, torch.zeros_like(maximum))
    mean = (h * weights[..., None]).sum(dim=1) / weights.sum(dim=1, keepdim=True).clamp_min(1e-6)  # [B, H]
    return torch.cat([maximum, mean], dim=-1)


def _element_mlp(in_features: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())


def _check_set_space(observation_space: gym.spaces.Space, name: str) -> tuple[int, int]:
    if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 2:
        raise ValueError(f"{name} needs a Box observation space of shape [elements, features], got {observation_space}")
    return observation_space.shape


class SplatExtractor(BaseFeaturesExtractor):
    """PointNet over packed Gaussians ``[B, N, 14]``, pooled with the splats' opacities.

    Args:
        observation_space: ``Box`` of shape ``(N, 14)`` in the packed layout of :mod:`gwm_gym.splats`.
        features_dim: output width.
        hidden: width H of the per-splat MLP.

    The mean is weighted by opacity and splats with opacity < 1/255 are left out of the max, so transparent
    padding (however many splats a frame was padded with) does not change the features.
    """

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 128, hidden: int = 64) -> None:
        _, features = _check_set_space(observation_space, "SplatExtractor")
        if features != PACKED_DIM:
            raise ValueError(f"SplatExtractor needs {PACKED_DIM} features per splat, got {features}")
        super().__init__(observation_space, features_dim)
        self.splat_mlp = _element_mlp(PACKED_DIM, hidden)
        self.head = nn.Sequential(nn.Linear(2 * hidden, features_dim), nn.ReLU())

    def forward(self, observations: Tensor) -> Tensor:
        """``[B, N, 14]`` packed splats -> ``[B, features_dim]``."""
        opacity = observations[..., OPACITY]  # [B, N]
        weights = torch.where(opacity >= MIN_OPACITY, opacity, torch.zeros_like(opacity))
        h = self.splat_mlp(observations)  # [B, N, H]
        return self.head(masked_max_mean(h, weights))


class LatentExtractor(BaseFeaturesExtractor):
    """Per-token MLP over the VAE's latent tokens ``[B, M, C]``, max- and mean-pooled over the tokens.

    Args:
        observation_space: ``Box`` of shape ``(M, C)``.
        features_dim: output width.
        hidden: width H of the per-token MLP.
    """

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 128, hidden: int = 64) -> None:
        _, channels = _check_set_space(observation_space, "LatentExtractor")
        super().__init__(observation_space, features_dim)
        self.token_mlp = _element_mlp(channels, hidden)
        self.head = nn.Sequential(nn.Linear(2 * hidden, features_dim), nn.ReLU())

    def forward(self, observations: Tensor) -> Tensor:
        """``[B, M, C]`` latents -> ``[B, features_dim]``."""
        h = self.token_mlp(observations)  # [B, M, H]
        return self.head(torch.cat([h.amax(dim=1), h.mean(dim=1)], dim=-1))  # every token counts: no mask


ANCHOR_FREQUENCIES = 6
"""sin/cos of 2^j pi xyz for j < 6 beside xyz: wavelengths from 2 m down to 6 cm"""
ANCHOR_FEATURES = 3 + 6 * ANCHOR_FREQUENCIES


def anchor_features(anchors: Tensor) -> Tensor:
    """``[B, M, 3]`` anchors in metres -> ``[B, M, ANCHOR_FEATURES]`` (:func:`~gwm_gym.models.vae.fourier_embedding`).
    """
    return fourier_embedding(anchors, ANCHOR_FREQUENCIES)


class AnchorExtractor(LatentExtractor):
    """The latent tokens' anchors ``[B, M, 3]`` alone: each anchor's Fourier embedding through the per-token MLP,
    pooled as :class:`LatentExtractor` pools (``Dict`` observations with ``latent`` pair the two instead, see
    :class:`ModesExtractor`).

    Args:
        observation_space: ``Box`` of shape ``(M, 3)``.
        features_dim: output width.
        hidden: width H of the per-token MLP.
    """

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 128, hidden: int = 64) -> None:
        tokens, xyz = _check_set_space(observation_space, "AnchorExtractor")
        if xyz != 3:
            raise ValueError(f"AnchorExtractor needs anchors of 3 coordinates, got {xyz}")
        super().__init__(gym.spaces.Box(-np.inf, np.inf, (tokens, ANCHOR_FEATURES), np.float32), features_dim, hidden)

    def forward(self, observations: Tensor) -> Tensor:
        """``[B, M, 3]`` anchors -> ``[B, features_dim]``."""
        return super().forward(anchor_features(observations))


class GWMFeaturesExtractor(BaseFeaturesExtractor):
    """The world model's DiT features after the first denoising step (:class:`~gwm_gym.models.features.GWMFeatures`)
    of a :class:`~gwm_gym.wrappers.moment.MomentObservation`: ``{"context", "anchors", "past_actions"[, "obs"]}``
    -> ``[B, F]``, the current action taken as zeros and the noisy target as zeros (the same frames give the same
    features). F = 2 W (``"max_mean"``; 256 for the shipped reach-v3 model) or W.

    Args:
        observation_space: :func:`~gwm_gym.wrappers.moment.moment_space` of ``model``.
        model: shipped name or checkpoint path of the world model the twin encodes its frames with; each extractor
            loads its own copy (SAC gives its actor, critic and target critic one each, so a fine-tuned DiT trains
            per network, as SB3's own extractors do), and the policy's state dict holds it.
        frozen: keep the DiT fixed (no gradients, eval mode); False trains it with the policy.
        pool: ``"max_mean"``, ``"mean"`` or ``"max"`` over the tokens.
        sigma: the noise level of the step; None: the sampler's first (``sigma_max``).
        task: the task of a model of several tasks; None for a single-task model.

    Raises:
        ValueError: ``observation_space`` is not the moment space of ``model``; an unknown ``pool``.

    Example:
        >>> env = MomentObservation(gym.make("GWMReal-MetaWorld-v0", obs_mode="rgb"))                # doctest: +SKIP
        >>> SAC("MultiInputPolicy", env, policy_kwargs={"features_extractor_class": GWMFeaturesExtractor,
        ...     "features_extractor_kwargs": {"model": "reach-v3"}})                                 # doctest: +SKIP
    """

    def __init__(self, observation_space: gym.spaces.Dict, model: str, frozen: bool = True, pool: str = "max_mean",
                 sigma: float | None = None, task: str | None = None) -> None:
        world_model = gwm_gym.load(model)
        expected = moment_space(world_model)
        if observation_space != expected:
            raise ValueError(f"GWMFeaturesExtractor needs the MomentObservation space of {model!r}, {expected}; got "
                             f"{observation_space}")
        features = GWMFeatures(world_model, pool=pool, sigma=sigma, frozen=frozen, task=task)
        super().__init__(observation_space, features.features_dim)
        self.features = features

    def forward(self, observations: dict[str, Tensor]) -> Tensor:
        """``{"context": [B, T, M, C], "anchors": [B, M, 3], "past_actions": [B, A - 1, D], "obs": [B, S]}`` ->
        ``[B, F]``."""
        return self.features(observations["context"], observations["anchors"], observations["past_actions"],
                             observations.get("obs"))


EXTRACTORS: dict[str, type[BaseFeaturesExtractor]] = {
    "rgb": NatureCNN,
    "splat": SplatExtractor,
    "latent": LatentExtractor,
    "anchors": AnchorExtractor,
}
MODES = (*EXTRACTORS, *STATE_MODES)
"""the observation modes with an extractor (the vectors of ``STATE_MODES`` are flattened)"""


class ModesExtractor(BaseFeaturesExtractor):
    """A ``Dict`` observation of several modes (keys of :data:`MODES`): each key through its mode's extractor
    (those of ``STATE_MODES`` flattened), the features concatenated in key order. ``latent`` and ``anchors``
    together are one :class:`LatentExtractor` over each token's channels beside its anchor's embedding.

    Args:
        observation_space: ``Dict`` whose keys are mode names.
        features_dim: output width of each image or set extractor.

    Raises:
        ValueError: a key that is not a mode.
    """

    def __init__(self, observation_space: gym.spaces.Dict, features_dim: int = 128) -> None:
        unknown = sorted(set(observation_space.spaces) - set(MODES))
        if unknown:
            raise ValueError(f"ModesExtractor takes the keys {MODES}, got {unknown}")
        spaces = dict(observation_space.spaces)
        paired = "latent" in spaces and "anchors" in spaces
        if paired:
            anchors, xyz = _check_set_space(spaces.pop("anchors"), "ModesExtractor's anchors")
            tokens, channels = _check_set_space(spaces["latent"], "ModesExtractor's latent")
            if (anchors, xyz) != (tokens, 3):
                raise ValueError(f"latent and anchors need one xyz anchor per token: got {tokens} tokens and anchors "
                                 f"of shape {(anchors, xyz)}")
            spaces["latent"] = gym.spaces.Box(-np.inf, np.inf, (tokens, channels + ANCHOR_FEATURES), np.float32)
        extractors = {key: FlattenExtractor(space) if key in STATE_MODES else EXTRACTORS[key](space, features_dim)
                      for key, space in spaces.items()}
        super().__init__(observation_space, sum(e.features_dim for e in extractors.values()))
        self.extractors = nn.ModuleDict(extractors)
        self.paired = paired

    def forward(self, observations: dict[str, Tensor]) -> Tensor:
        """``{mode: [B, ...]}`` -> ``[B, features_dim]``."""
        return torch.cat([extractor(self._input(observations, key)) for key, extractor in self.extractors.items()],
                         dim=1)

    def _input(self, observations: dict[str, Tensor], key: str) -> Tensor:
        if key == "latent" and self.paired:
            return torch.cat([observations["latent"], anchor_features(observations["anchors"])], dim=-1)
        return observations[key]


def _check_modes(obs_mode: str | tuple[str, ...]) -> None:
    for mode in (obs_mode,) if isinstance(obs_mode, str) else obs_mode:
        if mode not in MODES:
            raise ValueError(f"obs_mode must be one of {MODES} or a tuple of them, got {obs_mode!r}")


def policy_for(obs_mode: str | tuple[str, ...]) -> str:
    """The SB3 policy name for ``obs_mode``: ``MultiInputPolicy`` for a tuple (a ``Dict`` space),
    ``CnnPolicy`` for ``rgb``, else ``MlpPolicy``.

    Raises:
        ValueError: an unknown mode; the message lists the modes.
    """
    _check_modes(obs_mode)
    if not isinstance(obs_mode, str):
        return "MultiInputPolicy"
    return "CnnPolicy" if obs_mode == "rgb" else "MlpPolicy"


def policy_kwargs_for(obs_mode: str | tuple[str, ...], features_dim: int = 128) -> dict[str, Any]:
    """SB3 ``policy_kwargs`` that give a policy the extractor of ``obs_mode``.

    Args:
        obs_mode: ``"rgb"``, ``"splat"``, ``"latent"``, ``"anchors"``, or one of ``STATE_MODES`` (SB3's own
            flattening: no kwargs) or a tuple of them (:class:`ModesExtractor`).
        features_dim: width of the extracted features (of each mode's, for a tuple).

    Raises:
        ValueError: an unknown mode; the message lists the modes.

    Example:
        >>> PPO("MlpPolicy", venv, policy_kwargs=policy_kwargs_for("latent"))   # doctest: +SKIP
    """
    _check_modes(obs_mode)
    if obs_mode in STATE_MODES:
        return {}
    return {
        "features_extractor_class": ModesExtractor if not isinstance(obs_mode, str) else EXTRACTORS[obs_mode],
        "features_extractor_kwargs": {"features_dim": features_dim},
    }
