"""Observation wrappers that turn a real env's RGB-D capture into splats or VAE tokens."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import FramePipeline, current_frame, observation_space
from gwm_gym.models.world_model import GaussianWorldModel


class SplatObservation(gym.ObservationWrapper):
    """Observations become the reconstructed foreground splats ``[N, 14]`` (xyz, scale, quat wxyz, opacity, rgb).

    Args:
        env: an env that captures RGB-D (a real twin, ``GWMReal-<family>-v0``, or a task of :mod:`gwm_gym.capture`).
        model: the world model whose scene settings fix N and the reconstruction; default the task's model.

    Example:
        >>> env = SplatObservation(gym.make("GWMReal-MetaWorld-v0"))   # doctest: +SKIP
    """

    def __init__(self, env: gym.Env, model: str | GaussianWorldModel | None = None) -> None:
        super().__init__(env)
        self.model = resolve_model(task_of(env), model)
        self.pipeline = FramePipeline(self.model)
        self.observation_space = observation_space(self.model, "splat")

    def observation(self, observation: Any) -> np.ndarray:
        return self.pipeline.splats(current_frame(self.env))


class LatentObservation(gym.Wrapper):
    """Observations become the VAE's latent tokens ``[M, C]`` of the capture, anchored at the episode's start.

    Args:
        env: an env that captures RGB-D.
        model: the world model whose encoder is used; default the task's model.
    """

    def __init__(self, env: gym.Env, model: str | GaussianWorldModel | None = None) -> None:
        super().__init__(env)
        self.model = resolve_model(task_of(env), model)
        self.pipeline = FramePipeline(self.model)
        self.observation_space = observation_space(self.model, "latent")
        self.anchors = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        _, info = self.env.reset(**kwargs)
        foreground = self.pipeline.foreground(current_frame(self.env))
        self.anchors = self.pipeline.anchors(foreground, info.get("state"))
        return self.pipeline.latents([foreground], self.anchors, [info.get("state")])[0].cpu().numpy(), info

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict]:
        _, reward, terminated, truncated, info = self.env.step(action)
        foreground = self.pipeline.foreground(current_frame(self.env))
        latents = self.pipeline.latents([foreground], self.anchors, [info.get("state")])[0]
        return latents.cpu().numpy(), reward, terminated, truncated, info


def task_of(env: gym.Env) -> str:
    """The task an env runs (of any family)."""
    inner = env.unwrapped
    task = getattr(inner, "task", None) or getattr(getattr(inner, "config", None), "task", None)
    if task is None:
        raise TypeError(f"cannot tell which task {type(inner).__name__} runs")
    return task
