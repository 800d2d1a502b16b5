"""``GWMReal-MetaWorld-v0`` and ``GWMReal-Fetch-v0``: the real task behind the dream env's observation pipeline and
spaces.

Dimensions: T context frames, A action history, D action dims, N splats, M tokens, C latent channels.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

import gwm_gym
from gwm_gym.capture import CaptureConfig, Frame, family_of
from gwm_gym.envs.models import resolve_model
from gwm_gym.envs.observations import (
    STATE_MODES,
    FramePipeline,
    ObsMode,
    check_env_task,
    check_obs_mode,
    check_render_mode,
    check_reset_options,
    combine,
    goal_observation,
    goal_space,
    obs_modes,
    observation_space,
    observe_anchors,
)
from gwm_gym.envs.real_frames import RealFrames
from gwm_gym.models.rollout import context_window
from gwm_gym.models.world_model import GaussianWorldModel
from gwm_gym.splats import Gaussians


def capture_needed(obs_mode: ObsMode, render_mode: str | None = None) -> bool:
    """Whether a real env with ``obs_mode`` and ``render_mode`` needs its frames (all but one that observes only
    ``state`` or ``proprio`` and renders nothing)."""
    return not set(obs_modes(obs_mode)) <= set(STATE_MODES) or render_mode is not None


class RealEnv(gym.Env[Any, np.ndarray]):
    """The real task with the dream's observations; a dream can branch from its current frame.

    It renders and reconstructs only what is asked for: a ``state`` twin steps at the simulator's pace, and the
    frames a branching dream needs (the context and the episode's first frame, for its anchors) are captured then,
    from the poses the twin keeps, exactly as they were.

    Args:
        task: task name of any family (see :func:`gwm_gym.capture.all_tasks`).
        obs_mode: ``"rgb"``, ``"splat"``, ``"latent"``, ``"anchors"`` (the latent tokens' places in metres),
            ``"state"`` (the task's own flat state: MetaWorld's
            39-dim observation, goal included; any model, or none), ``"proprio"`` (the robot's hand xyz and
            gripper from that state, no object or goal), ``"goal"`` (the goal of that state; not in goal envs,
            whose ``desired_goal`` it is) or a tuple of them (a ``Dict`` observation, one key per
            mode).
        render_mode: ``"rgb_array"`` or None.
        model: shipped name, checkpoint path or a loaded model; default the task's shipped model.
        capture: keep the frames on demand (image, splat and latent observations, rendering and dreams that draw
            frames branching from this env need them); ``False`` keeps none and refuses all of these (the bare
            simulator behind a ``"state"`` observation).
        family: the task family the env ID names (e.g. ``"Fetch"``); None accepts any.
        device: where the model encodes the frames (as the dream envs' ``device``); observations are numpy.

    ``info["state"]`` is the task's flat state (also in :attr:`last_state`), ``info["success"]`` the task's flag.
    The tasks of a goal-conditioned family (Fetch) are :class:`GoalRealEnv`'s. ``reset`` takes no options.

    Raises:
        ValueError: an unknown task, a task of another family than ``family``, a goal-conditioned task (use
            :class:`GoalRealEnv`), or options that do not fit together.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}
    goal_env = False
    """whether this class serves goal-conditioned tasks (:class:`GoalRealEnv`)"""

    def __init__(
        self,
        task: str = "reach-v3",
        obs_mode: ObsMode = "rgb",
        render_mode: str | None = None,
        model: str | GaussianWorldModel | None = None,
        capture: bool = True,
        family: str | None = None,
        device: str | None = None,
    ) -> None:
        self.render_mode = check_render_mode(render_mode)
        self.obs_mode = check_obs_mode(obs_mode)
        check_env_task(task, family, self.goal_env, "Real")
        self.family = family_of(task)
        needs_model = bool({"splat", "latent", "anchors"} & set(obs_modes(self.obs_mode)))
        if model is not None or needs_model or task in gwm_gym.shipped_tasks():
            self.model = resolve_model(task, model, device)
        else:
            self.model = None  # rgb and state observations need none; dreams cannot branch from this twin
        if not capture and capture_needed(self.obs_mode, self.render_mode):
            raise ValueError(f"capture=False needs obs_modes of {STATE_MODES} and no render_mode (obs_mode "
                             f"{self.obs_mode!r}, "
                             f"render_mode {self.render_mode!r} need the frames)")
        self.capture = capture
        self.task = task
        protocol = {} if self.model is None else self.model.config.protocol
        self.real = self.family.make(CaptureConfig(task=task, **protocol), render_mode=render_mode)
        self.metadata = {**self.metadata, "render_fps": self.real.metadata["render_fps"]}
        self.layout = self.family.state_layout(task)
        self._state_dim = self.layout.goal.start if self.goal_env else self.layout.dim  # the state mode's
        self.observation_space = observation_space(self.model, obs_mode, self._state_dim,
                                                   (self.real.config.width, self.real.config.height), self.layout)
        if self.goal_env:
            self.observation_space = goal_space(self.layout, self.obs_mode, self.observation_space)
        self.action_space = self.real.action_space
        self.pipeline = None if self.model is None else FramePipeline(self.model)
        context = 1 if self.model is None else self.model.config.dit.context_frames
        self._frames = RealFrames(self.real, keep=context) if capture else None
        self._actions: list[np.ndarray] = []  # a_0..a_{t-1} of the episode
        self.last_reward = 0.0
        self.last_state: np.ndarray | None = None  # [S] float64, the task's flat state now
        self._anchors: Tensor | None = None  # [1, M, 3], fixed for the episode once made
        self._latents: Tensor | None = None  # the current frame's, once encoded

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        check_reset_options(options, ())
        super().reset(seed=seed)
        _, info = self.real.reset(seed=int(self.np_random.integers(2**31)))
        self.last_state = info["state"]
        self._actions.clear()
        self._latents = self._anchors = None
        if self._frames is not None:
            self._frames.start(self.last_state)
        self.last_reward = 0.0
        return self._observation(), info

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        _, reward, terminated, truncated, info = self.real.step(action)
        self.last_state = info["state"]
        self._latents = None
        if self._frames is not None:
            self._frames.record(self.last_state)
        self._actions.append(np.clip(np.asarray(action, np.float32), -1, 1))
        self.last_reward = float(reward)
        return self._observation(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The real policy-camera frame of the current state (rendered once per frame, when first asked for)."""
        if self.render_mode is None:
            return None
        return self._frames.policy_rgb()

    @property
    def last_frame(self) -> Frame | None:
        """The capture of the current state (every camera); None without capture or before a reset."""
        if self._frames is None or self.last_state is None:
            return None
        return self._frames.frame()

    @property
    def anchors(self) -> Tensor | None:
        """``[1, M, 3]`` the episode's token anchors (of its first frame's foreground); None without a model,
        capture or reset."""
        if self.pipeline is None or self._frames is None or self.last_state is None:
            return None
        if self._anchors is None:
            self._anchors = self.pipeline.anchors(self._foreground(0), self._frames.state(0))
        return self._anchors

    def context_latents(self) -> Tensor:
        """``[1, T, M, C]`` normalised latents of the dream context at the current frame, encoded with the
        episode's anchors (start padded: frame 0 repeated; see :func:`~gwm_gym.models.rollout.context_window`)."""
        frame_index, _ = self._context()
        index = frame_index.tolist()
        return self.pipeline.latents([self._foreground(i) for i in index], self.anchors,
                                     [self._frames.state(i) for i in index])[None]

    def frame_latents(self) -> Tensor:
        """``[M, C]`` normalised latents of the current frame with the episode's anchors (encoded once per frame; the
        latent observation)."""
        self._context()  # raises where there is no model, no capture or no reset
        if self._latents is None:
            t = len(self._actions)
            self._latents = self.pipeline.latents([self._foreground(t)], self.anchors, [self._frames.state(t)])[0]
        return self._latents

    def carried_splats(self, radius: float | None = None) -> Tensor | None:
        """``[1, K, 14]`` the current frame's Gaussians within ``radius`` metres of the hand (default the model's
        ``carry_hand``), which a dream branched here carries with its hand
        (:meth:`~gwm_gym.models.world_model.GaussianWorldModel.carried_splats`); None for a radius of 0."""
        self._context()  # raises where there is no model, no capture or no reset
        radius = self.model.config.carry_hand if radius is None else radius
        if not radius:
            return None
        t = len(self._actions)
        state = torch.from_numpy(np.asarray(self._frames.state(t), dtype=np.float32))[None]
        return self.model.carried_splats(self._foreground(t).pack().to(self.model.device), state, radius)

    def hand_target(self) -> np.ndarray | None:
        """``[3]`` float64 the point the hand is driven to now (the family's :class:`~gwm_gym.capture.HandTarget`,
        which a dream branched here starts from where its model tracks it); None for a family without one.

        Raises:
            RuntimeError: the env has not been reset.
        """
        if self.last_state is None:
            raise RuntimeError("the real env has not been reset; call reset() first")
        return self.family.target_of(self.real.get_state().to_arrays())

    def past_actions(self) -> Tensor:
        """``[1, A - 1, D]`` float32 actions before the current frame, oldest first (zeros before the start); also
        without capture."""
        return self._context(frames=False)[1][None]

    def _context(self, frames: bool = True) -> tuple[Tensor, Tensor]:
        """Episode indices ``[T]`` of the context frames and the past actions ``[A - 1, D]`` at the current frame."""
        if self.model is None:
            raise RuntimeError(f"this real env has no world model (no {self.task} model was given or shipped): a "
                               "dream cannot branch from it")
        if frames and not self.capture:
            raise RuntimeError("this real env was made with capture=False: it holds no frames to branch from")
        if self.last_state is None:
            raise RuntimeError("the real env has not been reset; call reset() first")
        cfg, t = self.model.config.dit, len(self._actions)
        actions = torch.from_numpy(np.stack(self._actions)) if self._actions else torch.zeros(0, cfg.action_dim)
        return context_window(torch.arange(t + 1), actions, t, cfg.context_frames, cfg.action_history)

    def close(self) -> None:
        self.real.close()

    def _foreground(self, index: int) -> Gaussians:
        """Frame ``index``'s foreground as the encoder takes it."""
        return self._frames.foreground(index, self.pipeline.foreground)

    def _observation(self) -> Any:
        observation = combine(self.obs_mode, {m: self._mode_observation(m) for m in obs_modes(self.obs_mode)})
        if not self.goal_env:
            return observation
        return goal_observation(self.layout, self.obs_mode, observation, self.last_state)

    def _mode_observation(self, mode: str) -> np.ndarray:
        if mode == "state":
            return self.last_state[: self._state_dim].copy()
        if mode in ("proprio", "goal"):
            return self.last_state[getattr(self.layout, mode)].copy()
        if mode == "rgb":
            return self._frames.policy_rgb().copy()
        if mode == "splat":
            return self.pipeline.splats(self._frames.frame())
        if mode == "anchors":
            state = torch.as_tensor(self._frames.state(len(self._actions)), dtype=torch.float32)[None]
            return observe_anchors(self.model, self.anchors, state)[0]
        return self.frame_latents().cpu().numpy()


class GoalRealEnv(RealEnv):
    """``GWMReal-Fetch-v0``: the real twin of a goal-conditioned task (Fetch), as gymnasium-robotics' goal envs are.

    The observation is a ``Dict`` of ``observation`` (the mode's; its ``state`` is the flat state without the goal)
    or one key per mode for a tuple of modes, then ``achieved_goal`` and ``desired_goal``; the reward is the task's
    own vectorised :meth:`compute_reward` of them, and ``info["is_success"]`` its goal test, so SB3's HER relabels
    its transitions. Arguments as :class:`RealEnv`'s.
    """

    goal_env = True

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        """The task's own reward of goals ``[..., 3]``, vectorised (``[...]``), as the dream's."""
        return self.family.compute_reward(achieved_goal, desired_goal, info)
