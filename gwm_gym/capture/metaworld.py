"""MetaWorld tasks under the gwm-gym protocol: fresh seeded layouts, action repeat, RGB-D capture, exact state restore.

Dimensions: C cameras, H x W pixels. Observations are MetaWorld's 39-dim task state with the goal (hand xyz,
gripper opening, two padded objects, the previous frame's 18 values, goal xyz).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from importlib.metadata import version
from typing import Any, SupportsFloat

import gymnasium as gym
import mujoco
import numpy as np

from gwm_gym.capture.protocol import CaptureConfig, HandTarget, StateLayout, StoredState
from gwm_gym.capture.rgbd import HIDDEN_SITE_GROUP, RGBDRenderer, camera_id
from gwm_gym.capture.task import CameraTask

OBS_DIM = 39
ACTION_DIM = 4
METAWORLD_TESTED = ">=3.1,<3.2"
"""The MetaWorld releases whose private env attributes (:data:`METAWORLD_PRIVATE`) this module was tested with."""
METAWORLD_PRIVATE = ("_set_task_called", "_freeze_rand_vec", "_last_rand_vec", "_partially_observable", "_prev_obs",
                     "_did_see_sim_exception", "seeded_rand_vec", "curr_path_length", "sawyer_observation_space")
"""Attributes of MetaWorld's ``SawyerXYZEnv`` that the layouts, observability and state restore rely on; the
underscored ones are private, so another release may drop or rename them without notice."""


@cache
def list_tasks() -> tuple[str, ...]:
    """Names of every MetaWorld MT1 task (the 50 v3 environments), sorted."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return tuple(sorted(ALL_V3_ENVIRONMENTS))


@dataclass
class SimState(StoredState):
    """Everything a MetaWorld task needs to continue exactly where it was.

    Attributes:
        qpos: joint positions. qvel: joint velocities.
        mocap_pos, mocap_quat: the hand's mocap target (``[1, 3]``, ``[1, 4]``), which leads the hand.
        layout: the task vector that placed objects and goal at reset.
        prev_obs: the previous frame's 18 observation values (frame stacking).
        step: agent steps taken in the episode.
    """

    qpos: np.ndarray
    qvel: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    layout: np.ndarray
    prev_obs: np.ndarray
    step: int


class MetaWorldTask(CameraTask):
    """A MetaWorld task with the gwm-gym protocol and cameras.

    Each seeded reset draws a fresh layout from a generator seeded by the reset seed (not one of MetaWorld's
    50 cycled layouts). The observation is the 39-dim state with the goal; ``info["state"]`` repeats it and
    ``info["success"]`` is MetaWorld's success at any simulator step of the agent step. Rewards are summed over
    the repeated steps.

    Args:
        config: task and capture protocol.
        render_mode: ``"rgb_array"`` (the policy camera) or None.

    Example:
        >>> env = MetaWorldTask(CaptureConfig(task="reach-v3"))
        >>> obs, info = env.reset(seed=0)
        >>> env.capture().rgb.shape
        (2, 64, 64, 3)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}

    def __init__(self, config: CaptureConfig | None = None, render_mode: str | None = None):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        config = CaptureConfig() if config is None else config
        if config.task not in list_tasks():
            raise ValueError(f"{config.task!r} is not a MetaWorld task; available: {', '.join(list_tasks())}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        raw = ALL_V3_ENVIRONMENTS[config.task]()
        try:
            check_metaworld_env(raw)
        except RuntimeError:
            raw.close()
            raise
        raw._set_task_called = True
        raw._freeze_rand_vec = False
        raw.seeded_rand_vec = True
        raw._partially_observable = False
        raw.__dict__.pop("sawyer_observation_space", None)  # a cached property that depends on observability
        raw.max_path_length = config.max_episode_steps * config.action_repeat
        self._raw = raw
        self.metadata = {**self.metadata, "render_fps": round(1 / (raw.dt * config.action_repeat))}
        space = raw.sawyer_observation_space
        self.observation_space = gym.spaces.Box(space.low, space.high, dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self._cam_ids = [camera_id(raw.model, name) for name in config.cameras]
        if config.hide_goal:
            for i in range(raw.model.nsite):
                if "goal" in raw.model.site(i).name:  # goal, goal_open, mug_goal, ...: markers, not objects
                    raw.model.site_group[i] = HIDDEN_SITE_GROUP
        self._renderer = RGBDRenderer(raw.model, config.width, config.height, config.supersample, HIDDEN_SITE_GROUP)
        self._steps = 0
        self._needs_reset = True

    @property
    def layout(self) -> np.ndarray:
        """The task vector MetaWorld drew at the last reset (object and goal placement)."""
        return np.array(self._raw._last_rand_vec, dtype=np.float64)

    @property
    def dt(self) -> float:
        """Seconds of simulated time per agent step."""
        return float(self._raw.dt * self.config.action_repeat)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode on a fresh layout drawn from ``seed`` (or from the env's generator)."""
        super().reset(seed=seed)
        self._raw.seed(int(self.np_random.integers(2**31)))
        obs, _ = self._raw.reset()
        self._steps = 0
        self._needs_reset = False
        obs = self._clip(obs)
        return obs, {"success": False, "state": obs.copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply ``action`` (clipped to [-1, 1]) for ``action_repeat`` simulator steps.

        Raises:
            ValueError: the action is not numeric, has the wrong shape, or holds NaN or inf.
            RuntimeError: the episode has ended (or never started); call :meth:`reset`.
        """
        action = self._begin_step(action)
        total, success = 0.0, False
        for _ in range(self.config.action_repeat):
            obs, reward, _, _, info = self._raw.step(action)
            total += float(reward)
            success = success or bool(info["success"])
        truncated = self._end_step()
        obs = self._clip(obs)
        return obs, total, False, truncated, {**info, "success": success, "state": obs.copy()}

    def get_state(self) -> SimState:
        """A copy of the full simulation state."""
        raw = self._raw
        return SimState(
            qpos=raw.data.qpos.copy(),
            qvel=raw.data.qvel.copy(),
            mocap_pos=raw.data.mocap_pos.copy(),
            mocap_quat=raw.data.mocap_quat.copy(),
            layout=self.layout,
            prev_obs=np.array(raw._prev_obs, dtype=np.float64),
            step=self._steps,
        )

    def set_state(self, state: SimState) -> None:
        """Continue from ``state``: the layout is re-applied by a reset, then every dynamic quantity restored."""
        raw = self._raw
        if state.qpos.shape != raw.data.qpos.shape or state.qvel.shape != raw.data.qvel.shape:
            raise ValueError(
                f"state is of another task: qpos {state.qpos.shape} and qvel {state.qvel.shape}, "
                f"{self.config.task} has {raw.data.qpos.shape} and {raw.data.qvel.shape}"
            )
        if not 0 <= state.step <= self.config.max_episode_steps:
            raise ValueError(f"state step {state.step} is outside [0, {self.config.max_episode_steps}]")
        raw._freeze_rand_vec, raw._last_rand_vec = True, np.array(state.layout)
        try:
            raw.reset()
        finally:
            raw._freeze_rand_vec = False
        raw.set_state(state.qpos, state.qvel)
        raw.data.mocap_pos[:], raw.data.mocap_quat[:] = state.mocap_pos, state.mocap_quat
        mujoco.mj_forward(raw.model, raw.data)
        raw._prev_obs = np.array(state.prev_obs)
        raw.curr_path_length = state.step * self.config.action_repeat
        raw._did_see_sim_exception = False
        self._steps = state.step
        self._needs_reset = state.step >= self.config.max_episode_steps

    def _clip(self, obs: np.ndarray) -> np.ndarray:
        """The observation inside the declared space, as MetaWorld clips it after every step."""
        return np.clip(obs, self.observation_space.low, self.observation_space.high).astype(np.float64)


def check_metaworld_env(raw: Any) -> None:
    """Check that a MetaWorld env has every attribute of :data:`METAWORLD_PRIVATE`.

    Setting a private attribute that a release renamed would silently do nothing (fixed layouts, a partial
    observation), so its absence is an error instead.

    Args:
        raw: a MetaWorld ``SawyerXYZEnv`` instance, freshly made.

    Raises:
        RuntimeError: attributes are missing; the message names them, the installed MetaWorld version and the
            tested range.
    """
    missing = [name for name in METAWORLD_PRIVATE if not hasattr(raw, name)]
    if missing:
        raise RuntimeError(
            f"metaworld {version('metaworld')} lacks the {type(raw).__name__} attribute(s) {missing} that "
            f"gwm_gym.capture uses; it is tested with metaworld{METAWORLD_TESTED}: "
            f"pip install 'metaworld{METAWORLD_TESTED}'"
        )


STATE_DIM = 18
"""one frame's state, the current (or previous) part of the observation"""
HAND = slice(0, 3)
"""hand (end effector) xyz within a frame's state, metres"""
GRIPPER = 3
"""gripper opening within a frame's state (normalised distance between the fingers, 0 closed .. 1 open)"""
OBJECT1_POS = slice(4, 7)
"""first object's xyz within a frame's state, metres (zeros where the task has none)"""
OBJECT1_QUAT = slice(7, 11)
"""first object's orientation quaternion (wxyz) within a frame's state"""
OBJECT2_POS = slice(11, 14)
"""second object's xyz within a frame's state, metres (zeros where the task has none)"""
OBJECT2_QUAT = slice(14, 18)
"""second object's orientation quaternion (wxyz) within a frame's state"""
CURRENT = slice(0, STATE_DIM)
"""the current frame's state within the observation"""
PREVIOUS = slice(STATE_DIM, 2 * STATE_DIM)
"""the previous frame's state within the observation (the current one after a reset)"""
GOAL = slice(2 * STATE_DIM, OBS_DIM)
"""the goal xyz within the observation, metres"""

METAWORLD_STATE = StateLayout(dim=OBS_DIM, current=CURRENT, previous=PREVIOUS, goal=GOAL, hand=HAND,
                              gripper=slice(GRIPPER, GRIPPER + 1), object=OBJECT1_POS,
                              condition=tuple(range(OBJECT1_POS.stop)))
"""MetaWorld's observation: ``[current 18 | previous frame 18 | goal 3]``, each 18 the hand xyz, the gripper
opening, then two objects' xyz and wxyz quaternion (zeros where the task has fewer); every task has the same. The
constants above name its parts; the generic code reads them from the layout."""


@dataclass(frozen=True)
class MetaWorldFamily:
    """The MetaWorld family (:class:`~gwm_gym.capture.protocol.TaskFamily`): the 50 MT1 v3 tasks under
    iVideoGPT's protocol (the ``corner`` view first, action repeat 2, 100-step episodes) with MetaWorld's scripted
    experts. Its flat state is the 39-dim observation, goal included."""

    name: str = "MetaWorld"
    default_task: str = "reach-v3"
    cameras: tuple[str, ...] = ("corner", "corner2")
    action_repeat: int = 2
    max_episode_steps: int = 100
    action_dim: int = ACTION_DIM
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (-0.68, -0.35, 0.004), (0.68, 0.98, 1.2))
    """the table top above its surface (z = 0) between the side walls, reaching back over the robot's base so that
    the whole arm is inside"""

    def tasks(self) -> tuple[str, ...]:
        return list_tasks()

    def state_layout(self, task: str) -> StateLayout:
        return METAWORLD_STATE

    def make(self, config: CaptureConfig, render_mode: str | None = None) -> MetaWorldTask:
        return MetaWorldTask(config, render_mode)

    def expert(self, task: str) -> Callable[[np.ndarray], np.ndarray]:
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise ValueError(f"MetaWorld has no scripted expert for {task!r}")
        policy = ENV_POLICY_MAP[task]()
        return lambda state: np.asarray(policy.get_action(state))

    def state_from_arrays(self, arrays: dict[str, np.ndarray]) -> SimState:
        return SimState.from_arrays(arrays)

    def hand_target(self, task: str, action_repeat: int) -> HandTarget:
        """The mocap target: each simulator step moves it by ``action_scale`` per unit of action (MetaWorld's
        ``set_xyz_action``), clipped to the task's mocap bounds after each (one clip per agent step is the same, as
        the steps of one agent step share the action)."""
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        if task not in list_tasks():
            raise ValueError(f"{task!r} is not a MetaWorld task")
        raw = ALL_V3_ENVIRONMENTS[task]()
        try:
            return HandTarget(step=float(raw.action_scale) * action_repeat,
                              low=tuple(float(v) for v in raw.mocap_low), high=tuple(float(v) for v in raw.mocap_high))
        finally:
            raw.close()

    def target_of(self, arrays: dict[str, np.ndarray]) -> np.ndarray | None:
        """The mocap position (None where ``arrays`` hold no simulator state, e.g. a run recorded without it)."""
        return None if "mocap_pos" not in arrays else np.asarray(arrays["mocap_pos"], dtype=np.float64)[..., 0, :]


FAMILY = MetaWorldFamily()
