"""``GWMReal-MetaWorld-v0``: the real MetaWorld task behind the dream env's observation pipeline and spaces.

Dimensions: T context frames, A action history, D action dims, N splats, M tokens, C latent channels.
"""

from __future__ import annotations

from collections import deque
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from torch import Tensor

from gwm_gym.capture import CaptureConfig, Frame, MetaWorldTask
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import FramePipeline, check_obs_mode, observation_space
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.splats import Gaussians


class RealEnv(gym.Env[np.ndarray, np.ndarray]):
    """The real task with the dream's observations; it keeps its last frames so a dream can branch from it.

    Args:
        task: MetaWorld task name; it must have a model (see :func:`gwm_gym.available_models`).
        obs_mode: ``"rgb"``, ``"splat"`` or ``"latent"``.
        render_mode: ``"rgb_array"`` or None.
        model: shipped name, checkpoint path or a loaded model; default the task's shipped model.

    ``info["state"]`` is the task's 39-dim observation with the goal, ``info["success"]`` MetaWorld's flag.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}

    def __init__(
        self,
        task: str = "reach-v3",
        obs_mode: str = "rgb",
        render_mode: str | None = None,
        model: str | GaussianWorldModel | None = None,
    ) -> None:
        self.model = resolve_model(task, model)
        self.obs_mode = check_obs_mode(obs_mode)
        self.render_mode = render_mode
        self.task = task
        protocol = {k: v for k, v in self.model.config.protocol.items()}
        self.real = MetaWorldTask(CaptureConfig(task=task, **protocol), render_mode=render_mode)
        self.metadata = {**self.metadata, "render_fps": self.real.metadata["render_fps"]}
        self.observation_space = observation_space(self.model, obs_mode)
        self.action_space = self.real.action_space
        self.pipeline = FramePipeline(self.model)
        T, A = self.model.config.dit.context_frames, self.model.config.dit.action_history
        self.frames: deque[Gaussians] = deque(maxlen=T)  # foreground Gaussians of the last T frames
        self.actions: deque[np.ndarray] = deque(maxlen=max(A - 1, 1))
        self.last_reward = 0.0
        self.anchors: Tensor | None = None
        self._frame: Frame | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        _, info = self.real.reset(seed=int(self.np_random.integers(2**31)))
        foreground = self._capture()
        self.anchors = self.pipeline.anchors(foreground)  # [1, M, 3], fixed for the episode
        self.frames.clear()
        self.frames.extend([foreground] * self.frames.maxlen)
        self.actions.clear()
        self.actions.extend([np.zeros(self.action_space.shape, np.float32)] * self.actions.maxlen)
        self.last_reward = 0.0
        return self._observation(), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        _, reward, terminated, truncated, info = self.real.step(action)
        self.frames.append(self._capture())
        self.actions.append(np.clip(np.asarray(action, np.float32), -1, 1))
        self.last_reward = float(reward)
        return self._observation(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The real policy-camera frame (the one the last capture saw)."""
        if self.render_mode is None:
            return None
        return self._frame.rgb[0]

    @property
    def last_frame(self) -> Frame:
        """The capture of the current state (every camera)."""
        return self._frame

    def context_latents(self) -> Tensor:
        """``[1, T, M, C]`` normalised latents of the last T frames, encoded with the episode's anchors."""
        return self.pipeline.latents(list(self.frames), self.anchors)[None]

    def close(self) -> None:
        self.real.close()

    def _capture(self) -> Gaussians:
        self._frame = self.real.capture()
        return self.pipeline.foreground(self._frame)

    def _observation(self) -> np.ndarray:
        if self.obs_mode == "rgb":
            return self._frame.rgb[0].copy()
        if self.obs_mode == "splat":
            return self.pipeline.splats(self._frame)
        return self.context_latents()[0, -1].numpy()
