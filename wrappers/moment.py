"""An observation wrapper that gives a real twin's observation as its current moment: what the DiT reads of it.

Dimensions: T context frames, M tokens, C latent channels, A action history, D action dims, S the task's flat state.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from gwm_gym.envs.moments import Moments
from gwm_gym.envs.real import RealEnv
from gwm_gym.models.world_model import GaussianWorldModel


def moment_space(model: GaussianWorldModel) -> gym.spaces.Dict:
    """The ``Dict`` space of :class:`MomentObservation` for ``model``: ``context`` ``[T, M, C]``, ``anchors``
    ``[M, 3]`` and ``past_actions`` ``[A - 1, D]`` (float32), and with a state transition ``obs`` ``[S]`` (float64,
    the twin's ``state``)."""
    cfg = model.config.dit
    T, A, D, M, C = cfg.context_frames, cfg.action_history, cfg.action_dim, cfg.num_tokens, cfg.token_dim
    spaces = {"context": gym.spaces.Box(-np.inf, np.inf, (T, M, C), np.float32),
              "anchors": gym.spaces.Box(-np.inf, np.inf, (M, 3), np.float32),
              "past_actions": gym.spaces.Box(-1.0, 1.0, (A - 1, D), np.float32)}
    if model.transition is not None:
        spaces["obs"] = gym.spaces.Box(-np.inf, np.inf, (model.layout.dim,), np.float64)
    return gym.spaces.Dict(spaces)


class MomentObservation(gym.ObservationWrapper):
    """Observations become the real twin's current :class:`~gwm_gym.envs.moments.Moments` fields that the DiT is
    conditioned on (:func:`moment_space`), for :class:`~gwm_gym.agents.extractors.GWMFeaturesExtractor`.

    The context latents come from the twin's own RGB-D capture of every camera through its
    :class:`~gwm_gym.envs.observations.FramePipeline`, exactly as a dream branching from the twin takes them. The
    twin's own observation is dropped: a 64x64 ``rgb`` frame has no depth to make Gaussians from, and a ``latent``
    one lacks the context frames, the anchors and the state the DiT also reads.

    Args:
        env: a real twin (``GWMReal-*``) with a world model and capture, of any ``obs_mode``.

    Raises:
        ValueError: ``env`` is not a real twin, or one without a model or without capture.

    Example:
        >>> env = MomentObservation(gym.make("GWMReal-MetaWorld-v0", obs_mode="rgb"))   # doctest: +SKIP
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        twin = env.unwrapped
        if not isinstance(twin, RealEnv):
            raise ValueError(f"MomentObservation needs a real twin (GWMReal-*), got {type(twin).__name__}")
        if twin.model is None or not twin.capture:
            raise ValueError("MomentObservation needs a real twin with a world model and capture=True (its frames "
                             "are encoded)")
        self.observation_space = moment_space(twin.model)

    def observation(self, observation: Any) -> dict[str, np.ndarray]:
        moment = Moments.of_twins([self.env.unwrapped])
        return {key: getattr(moment, key)[0].cpu().numpy().astype(space.dtype)
                for key, space in self.observation_space.spaces.items()}
