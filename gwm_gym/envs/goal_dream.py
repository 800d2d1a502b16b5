"""``GWMDream-Fetch-v0``: dreams of goal-conditioned tasks (Fetch), one env or natively batched, as
gymnasium-robotics' goal envs are.

Dimensions: B envs, S flat state dims.

The dream is :class:`~gwm_gym.envs.dream.DreamEnv`'s (the model advances the flat state with its state
transition and draws the frames conditioned on it); what changes is the interface. The observation is the
``Dict`` of :func:`~gwm_gym.envs.observations.goal_space`: the mode's observation (its ``state`` the flat state
without the goal), ``achieved_goal`` read off the dream's predicted state and ``desired_goal`` the real goal of the
layout it started from. The reward is the family's ``compute_reward`` of those goals (the real task's own
formula, vectorised, so SB3's HER relabels dreamed transitions as it relabels real ones) and ``info["is_success"]``
its goal test; the model's learned reward head is not used.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector.utils import batch_space

from gwm_gym.capture import family_of
from gwm_gym.envs.dream import DreamEnv, DreamVectorEnv, restrict_info
from gwm_gym.envs.observations import ObsMode, goal_observation, goal_space, observation_space
from gwm_gym.models.world_model import GaussianWorldModel


class _GoalTerms:
    """The goal interface of one dream: its spaces, observations, rewards and successes from flat states."""

    def __init__(self, task: str, model: GaussianWorldModel, obs_mode: ObsMode) -> None:
        self.family = family_of(task)
        self.layout = model.layout
        if model.transition is None:
            raise ValueError(f"the model of {task} has no state transition: a goal dream needs the achieved goal "
                             "of its predicted state")
        self.obs_mode = obs_mode
        self.space = goal_space(self.layout, obs_mode, observation_space(model, obs_mode, self.layout.goal.start))

    def observation(self, obs: Any, state: np.ndarray) -> dict:
        """The goal observation of a dream's observation (one env's, or a batch's) at flat ``state [..., S]``."""
        cut = self.layout.goal.start
        if isinstance(obs, dict):
            obs = {k: v[..., :cut] if k == "state" else v for k, v in obs.items()}
        elif self.obs_mode == "state":
            obs = obs[..., :cut]
        return goal_observation(self.layout, self.obs_mode, obs, state)

    def outcome(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(reward [...], success [...] bool)`` at flat states ``[..., S]``."""
        achieved, desired = state[..., self.layout.achieved], state[..., self.layout.goal]
        return self.family.compute_reward(achieved, desired, {}), self.family.is_success(achieved, desired)


class GoalDreamEnv(DreamEnv):
    """One dream of a goal-conditioned task (``GWMDream-Fetch-v0``).

    Arguments as :class:`~gwm_gym.envs.dream.DreamEnv`'s (``task`` default ``"FetchReach-v4"``, ``obs_mode``
    ``"state"``; ``family`` None accepts any goal-conditioned task).

    Raises:
        ValueError: a task that is not goal-conditioned or of another family, or a model without a state
            transition (besides :class:`~gwm_gym.envs.dream.DreamEnv`'s errors).
    """

    goal_env = True

    def __init__(self, task: str = "FetchReach-v4", obs_mode: ObsMode = "state", render_mode: str | None = None,
                 model: str | GaussianWorldModel | None = None, appearance_memory: bool = True,
                 start: str = "real", family: str | None = None, sampling_steps: int | None = None,
                 device: str | None = None, compile: bool = False, spread_draws: int = 0,
                 guidance_steps: int | None = None, carry_hand: float | None = None,
                 sampling_precision: str | None = None) -> None:
        super().__init__(task, obs_mode, render_mode, model, appearance_memory, start, family, sampling_steps,
                         device, compile, spread_draws, guidance_steps, carry_hand, sampling_precision)
        self._goal = _GoalTerms(task, self.model, self.obs_mode)
        self.observation_space = self._goal.space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        obs, info = super().reset(seed=seed, options=options)
        return self._goal.observation(obs, info["state"]), {**info, "is_success": 0.0}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = super().step(action)
        reward, success = self._goal.outcome(info["state"])
        info = {**info, "success": bool(success), "is_success": float(success)}
        return self._goal.observation(obs, info["state"]), float(reward), terminated, truncated, info

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        """The task's own reward of goals ``[..., 3]``, vectorised (``[...]``), as the real twin's."""
        return self._goal.family.compute_reward(achieved_goal, desired_goal, info)


class GoalDreamVectorEnv(DreamVectorEnv):
    """B dreams of a goal-conditioned task advanced by one batched model call per step (``gym.make_vec`` of
    ``GWMDream-Fetch-v0``); arguments, seeds, reset options and autoreset as
    :class:`~gwm_gym.envs.dream.DreamVectorEnv`'s, observations, rewards and successes as :class:`GoalDreamEnv`'s.
    """

    goal_env = True

    def __init__(self, num_envs: int = 1, task: str = "FetchReach-v4", obs_mode: ObsMode = "state",
                 render_mode: str | None = None, model: str | GaussianWorldModel | None = None,
                 appearance_memory: bool = True, start: str = "real", family: str | None = None,
                 sampling_steps: int | None = None, device: str | None = None, compile: bool = False,
                 spread_draws: int = 0, guidance_steps: int | None = None, carry_hand: float | None = None,
                 sampling_precision: str | None = None) -> None:
        super().__init__(num_envs, task, obs_mode, render_mode, model, appearance_memory, start, family,
                         sampling_steps, device, compile, spread_draws, guidance_steps, carry_hand,
                         sampling_precision)
        self._goal = _GoalTerms(task, self.model, self.obs_mode)
        self.single_observation_space = self._goal.space
        self.observation_space = batch_space(self._goal.space, num_envs)

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None) -> tuple[dict, dict[str, Any]]:
        obs, info = super().reset(seed=seed, options=options)
        return self._goal.observation(obs, info["state"]), {**info, "is_success": np.zeros(self.num_envs)}

    def step(self, actions: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, _, terminated, truncated, info = super().step(actions)
        restarted = "final_info" in info
        # the states this step reached: restarted envs' are in final_info, the top level holds their new starts
        reached = np.where(truncated[:, None], info["final_info"]["state"], info["state"]) if restarted else (
            info["state"])
        reward, success = self._goal.outcome(reached)
        obs = self._goal.observation(obs, info["state"])
        every = np.ones(self.num_envs, bool)
        outcome = {"success": success, "_success": every, "is_success": success.astype(np.float64),
                   "_is_success": every}
        if restarted:
            for i in np.flatnonzero(truncated):
                info["final_obs"][i] = self._goal.observation(info["final_obs"][i], reached[i])
            info["final_info"] = {**info["final_info"], **restrict_info(outcome, truncated)}
            outcome = {**restrict_info(outcome, ~truncated), "_is_success": every,
                       "is_success": np.where(truncated, 0.0, outcome["is_success"])}  # a restart's is a reset's
        return obs, reward.astype(np.float64), terminated, truncated, {**info, **outcome}

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        """The task's own reward of goals ``[..., 3]``, vectorised (``[...]``), as the real twin's."""
        return self._goal.family.compute_reward(achieved_goal, desired_goal, info)
