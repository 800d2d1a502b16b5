"""A wrapper that replaces an env's reward and success by the world model's learned reward head.

Dimensions: M tokens, C latent channels, S the task's flat state dims.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import FramePipeline, current_frame
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.wrappers.observations import task_of


class RewardHead(gym.Wrapper):
    """Reward and ``info["success"]`` from the learned head over the env's own captures, as in the dream.

    The env's own values stay in ``info["env_reward"]`` and ``info["env_success"]``. A reward head that takes
    the state observation sees it as in training: for a model with a state transition, the env's own observation
    (``info["state"]``, which the dream's transition predicts); for an older one, the state head's predictions of
    the captured frames with the episode's real goal (from ``info["state"]`` at reset).

    Args:
        env: an env that captures RGB-D (a real twin, ``GWMReal-<family>-v0``, or a task of :mod:`gwm_gym.capture`).
        model: the world model; default the task's model.
    """

    def __init__(self, env: gym.Env, model: str | GaussianWorldModel | None = None) -> None:
        super().__init__(env)
        self.model = resolve_model(task_of(env), model)
        self.pipeline = FramePipeline(self.model)
        self._latents = self._anchors = self._state = None
        self._previous = torch.zeros(1, 1, device=self.model.device)
        self._goal = self._observation = None  # [1, 3] and [1, S]: only for a state-conditioned head

    @torch.no_grad()
    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        """Reset the env and the head's memory.

        Raises:
            ValueError: the head takes the state observation and the env's reset info has no ``state``.
        """
        obs, info = self.env.reset(**kwargs)
        foreground = self.pipeline.foreground(current_frame(self.env))
        self._anchors = self.pipeline.anchors(foreground, info.get("state"))
        self._latents = self.pipeline.latents([foreground], self._anchors, [info.get("state")])
        self._state, self._previous = None, torch.zeros(1, 1, device=self.model.device)
        if self.model.config.reward.state_dim:
            if "state" not in info:
                raise ValueError("this reward head needs the goal, from the env's info['state'] (the flat state), "
                                 "which its reset info lacks")
            self._goal = torch.as_tensor(np.asarray(info["state"])[self.model.layout.goal], dtype=torch.float32,
                                         device=self.model.device)[None]
            self._observation = self._observation_of(self._latents, info)
        return obs, info

    @torch.no_grad()
    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        nxt = self.pipeline.latents([self.pipeline.foreground(current_frame(self.env))], self._anchors,
                                    [info.get("state")])
        act = torch.as_tensor(np.clip(np.asarray(action, np.float32), -1, 1), device=self.model.device)[None, None]
        pair = torch.stack([self._latents[0], nxt[0]])[None]  # [1, 2, M, C]: this transition's two frames
        observation = None
        if self._goal is not None:
            new = self._observation_of(nxt, info, self._observation[:, self.model.layout.current])
            observation, self._observation = torch.stack([self._observation, new], dim=1), new
        out = self.model.reward(pair, act, self._previous, self._anchors, self._state, observation=observation)
        self._latents, self._state, self._previous = nxt, out.state, out.reward
        info = {**info, "env_reward": reward, "env_success": info.get("success"),
                "success": bool(out.success_logit[0, 0] > 0)}
        return obs, float(out.reward[0, 0]), terminated, truncated, info

    def _observation_of(self, latents: torch.Tensor, info: dict, previous: torch.Tensor | None = None) -> torch.Tensor:
        """``[1, S]`` the head's state input for the frame of ``latents [1, M, C]`` and its step's ``info``."""
        if self.model.transition is None:
            return self.model.observations(latents[None], self._anchors, self._goal, previous)[:, 0]
        if "state" not in info:
            raise ValueError(f"this reward head reads the env's info['state'] ({self.model.layout.dim} dims) every "
                             "step, which is missing")
        return torch.as_tensor(np.asarray(info["state"]), dtype=torch.float32, device=self.model.device)[None]
