"""``GWMReal-MetaWorld-v0``: the real MetaWorld task behind the dream env's observation pipeline and spaces.

Dimensions: T context frames, A action history, D action dims, N splats, M tokens, C latent channels.
"""

from __future__ import annotations

from collections import deque
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from gwm_gym.capture import CaptureConfig, Frame, MetaWorldTask
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import (
    FramePipeline,
    ObsMode,
    check_obs_mode,
    check_render_mode,
    check_reset_options,
    combine,
    obs_modes,
    observation_space,
)
from gwm_gym.models.rollout import context_window
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.splats import Gaussians


def capture_needed(obs_mode: ObsMode, render_mode: str | None = None) -> bool:
    """Whether a real env with ``obs_mode`` and ``render_mode`` needs its frames (all but a bare ``state`` one)."""
    return obs_modes(obs_mode) != ("state",) or render_mode is not None


class RealEnv(gym.Env[Any, np.ndarray]):
    """The real task with the dream's observations; it keeps its last frames so a dream can branch from it.

    Args:
        task: MetaWorld task name; it must have a model (see :func:`gwm_gym.available_models`).
        obs_mode: ``"rgb"``, ``"splat"``, ``"latent"``, ``"state"`` (MetaWorld's own 39-dim observation, goal
            included; any model) or a tuple of them (a ``Dict`` observation, one key per mode).
        render_mode: ``"rgb_array"`` or None.
        model: shipped name, checkpoint path or a loaded model; default the task's shipped model.
        capture: render and encode every frame (needed by image, splat and latent observations, by rendering and
            by dreams that branch from this env); ``False`` runs the bare simulator behind a ``"state"`` observation,
            about as fast as MetaWorld itself (e.g. to train a state-based reference agent in the real task).

    ``info["state"]`` is the task's 39-dim observation with the goal (also in :attr:`last_state`),
    ``info["success"]`` MetaWorld's flag.
    ``reset`` takes no options.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}

    def __init__(
        self,
        task: str = "reach-v3",
        obs_mode: ObsMode = "rgb",
        render_mode: str | None = None,
        model: str | GaussianWorldModel | None = None,
        capture: bool = True,
    ) -> None:
        self.render_mode = check_render_mode(render_mode)
        self.model = resolve_model(task, model)
        self.obs_mode = check_obs_mode(obs_mode)
        if not capture and capture_needed(self.obs_mode, self.render_mode):
            raise ValueError(f"capture=False needs obs_mode 'state' and no render_mode (obs_mode {self.obs_mode!r}, "
                             f"render_mode {self.render_mode!r} need the frames)")
        self.capture = capture
        self.task = task
        protocol = {k: v for k, v in self.model.config.protocol.items()}
        self.real = MetaWorldTask(CaptureConfig(task=task, **protocol), render_mode=render_mode)
        self.metadata = {**self.metadata, "render_fps": self.real.metadata["render_fps"]}
        self.observation_space = observation_space(self.model, obs_mode)
        self.action_space = self.real.action_space
        self.pipeline = FramePipeline(self.model)
        self._foregrounds: deque[Gaussians] = deque(maxlen=self.model.config.dit.context_frames)  # the last T
        self._actions: list[np.ndarray] = []  # a_0..a_{t-1} of the episode
        self.last_reward = 0.0
        self.last_state: np.ndarray | None = None  # [39] float64, MetaWorld's observation of the current state
        self.anchors: Tensor | None = None
        self._frame: Frame | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        check_reset_options(options, ())
        super().reset(seed=seed)
        self.last_state, info = self.real.reset(seed=int(self.np_random.integers(2**31)))
        self._foregrounds.clear()
        self._actions.clear()
        if self.capture:
            foreground = self._capture()
            self.anchors = self.pipeline.anchors(foreground)  # [1, M, 3], fixed for the episode
            self._foregrounds.append(foreground)
        self.last_reward = 0.0
        return self._observation(), info

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        self.last_state, reward, terminated, truncated, info = self.real.step(action)
        if self.capture:
            self._foregrounds.append(self._capture())
        self._actions.append(np.clip(np.asarray(action, np.float32), -1, 1))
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
        """``[1, T, M, C]`` normalised latents of the dream context at the current frame, encoded with the
        episode's anchors (start padded: frame 0 repeated; see :func:`~gwm_gym.models.rollout.context_window`)."""
        frame_index, _ = self._context()
        first = len(self._actions) + 1 - len(self._foregrounds)  # the episode index of the oldest frame held
        return self.pipeline.latents([self._foregrounds[i - first] for i in frame_index.tolist()], self.anchors)[None]

    def past_actions(self) -> Tensor:
        """``[1, A - 1, D]`` float32 actions before the current frame, oldest first (zeros before the start); also
        without capture."""
        return self._context(frames=False)[1][None]

    def _context(self, frames: bool = True) -> tuple[Tensor, Tensor]:
        """Episode indices ``[T]`` of the context frames and the past actions ``[A - 1, D]`` at the current frame."""
        if frames and not self.capture:
            raise RuntimeError("this real env was made with capture=False: it holds no frames to branch from")
        if self.last_state is None:
            raise RuntimeError("the real env has not been reset; call reset() first")
        cfg, t = self.model.config.dit, len(self._actions)
        actions = torch.from_numpy(np.stack(self._actions)) if self._actions else torch.zeros(0, cfg.action_dim)
        return context_window(torch.arange(t + 1), actions, t, cfg.context_frames, cfg.action_history)

    def close(self) -> None:
        self.real.close()

    def _capture(self) -> Gaussians:
        self._frame = self.real.capture()
        return self.pipeline.foreground(self._frame)

    def _observation(self) -> Any:
        return combine(self.obs_mode, {m: self._mode_observation(m) for m in obs_modes(self.obs_mode)})

    def _mode_observation(self, mode: str) -> np.ndarray:
        if mode == "state":
            return self.last_state.copy()
        if mode == "rgb":
            return self._frame.rgb[0].copy()
        if mode == "splat":
            return self.pipeline.splats(self._frame)
        return self.pipeline.latents([self._foregrounds[-1]], self.anchors)[0].numpy()
