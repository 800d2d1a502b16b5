"""gymnasium-robotics Fetch tasks under the gwm-gym protocol: fixed views, hidden goal marker, RGB-D capture, exact
state restore, goal-conditioned rewards and scripted experts.

Dimensions: C cameras, H x W pixels, O the task's ``observation`` dims (10 for Reach, 25 for the others),
S = O + 3 flat state dims, B batch.

The flat state (``info["state"]``) is Fetch's ``observation`` followed by the desired goal, ``[O | 3]``; the
achieved goal is part of the observation (the gripper's xyz for Reach, the object's for the others), so the Dict
observation of a goal-conditioned env is rebuilt from the flat state alone (see :meth:`FetchFamily.goal_parts`).

Views: ``external_camera_0`` (the XML's own, facing the robot across the table) and ``side``, a fixed camera
looking at the table from the robot's left, installed in the model slot of the unused ``lidar`` camera. The XML's
other cameras do not serve: ``head_camera_rgb`` sees the robot's own shoulder, and ``gripper_camera_rgb`` moves
with the gripper.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module
from typing import Any, SupportsFloat

import gymnasium as gym
import mujoco
import numpy as np

from gwm_gym.capture.protocol import CaptureConfig, StateLayout, StoredState
from gwm_gym.capture.rgbd import HIDDEN_SITE_GROUP, RGBDRenderer, camera_id
from gwm_gym.capture.task import CameraTask

TASKS = {
    "FetchReach-v4": "gymnasium_robotics.envs.fetch.reach:MujocoFetchReachEnv",
    "FetchPush-v4": "gymnasium_robotics.envs.fetch.push:MujocoFetchPushEnv",
    "FetchPickAndPlace-v4": "gymnasium_robotics.envs.fetch.pick_and_place:MujocoFetchPickAndPlaceEnv",
    "FetchSlide-v4": "gymnasium_robotics.envs.fetch.slide:MujocoFetchSlideEnv",
}
"""task name -> ``module:class`` of its gymnasium-robotics env (the v4 models; v3 misplaces the robot)"""
ACTION_DIM = 4
GOAL_DIM = 3
DISTANCE_THRESHOLD = 0.05
"""metres: a goal is reached within this distance (every v4 task's default)"""
OBJECT_POS = slice(3, 6)
"""the object's xyz within the observation of the tasks with an object"""


@dataclass(frozen=True)
class View:
    """A fixed camera added to the model: its world position, the point it looks at (metres) and its vertical
    field of view (degrees)."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float

    def quaternion(self) -> np.ndarray:
        """``[4]`` wxyz orientation of a MuJoCo camera (looking along its -z, y up) at ``position`` aimed at
        ``target``, its x axis level."""
        forward = np.subtract(self.target, self.position)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.stack([right, up, -forward], axis=1).ravel())
        return quat


VIEWS = {"side": View(position=(1.3, 1.45, 0.95), target=(1.3, 0.75, 0.45), fovy=50.0)}
"""the views this module adds, by name"""
_VIEW_SLOT = "lidar"
"""the model camera whose slot holds the added view (the task never renders it)"""


@dataclass
class FetchState(StoredState):
    """Everything a Fetch task needs to continue exactly where it was.

    Attributes:
        qpos, qvel: joint positions and velocities. mocap_pos, mocap_quat: the gripper's mocap target
        (``[1, 3]``, ``[1, 4]``). ctrl: actuator controls (the fingers). warmstart: the solver's warm start
        (``qacc_warmstart``), so a restored step reproduces the recorded one. goal: the desired goal ``[3]``.
        layout: what the reset drew (see :attr:`FetchTask.layout`). step: agent steps taken in the episode.
    """

    qpos: np.ndarray
    qvel: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    ctrl: np.ndarray
    warmstart: np.ndarray
    goal: np.ndarray
    layout: np.ndarray
    step: int


class FetchTask(CameraTask):
    """A Fetch task with the gwm-gym protocol and cameras.

    The observation is Fetch's own ``Dict`` (``observation``, ``achieved_goal``, ``desired_goal``);
    ``info["state"]`` is the flat state ``[O | 3]`` and ``info["success"]`` (as ``info["is_success"]``) is the goal
    test at the end of the agent step. With ``action_repeat`` > 1 the reward is that of the last simulator step,
    so it stays ``compute_reward`` of the returned goals. Each seeded reset draws the goal (and object) from a
    generator seeded by the reset seed.

    Args:
        config: task and capture protocol.
        render_mode: ``"rgb_array"`` (the policy camera) or None.

    Example:
        >>> env = FetchTask(CaptureConfig(task="FetchReach-v4"))
        >>> obs, info = env.reset(seed=0)
        >>> env.capture().rgb.shape
        (2, 64, 64, 3)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, config: CaptureConfig | None = None, render_mode: str | None = None):
        config = CaptureConfig(task=FAMILY.default_task) if config is None else config
        if config.task not in TASKS:
            raise ValueError(f"{config.task!r} is not a Fetch task; available: {', '.join(TASKS)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        module, name = TASKS[config.task].split(":")
        raw = getattr(import_module(module), name)(reward_type="sparse")
        self._raw = raw
        self._install_views()
        if config.hide_goal:
            for i in range(raw.model.nsite):  # target0 is the goal marker; the other sites mark points, not bodies
                raw.model.site_group[i] = HIDDEN_SITE_GROUP
        self._cam_ids = [self._camera_id(c) for c in config.cameras]
        self.metadata = {**self.metadata, "render_fps": round(1 / self.dt)}
        self.observation_space = raw.observation_space
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self._renderer = RGBDRenderer(raw.model, config.width, config.height, config.supersample, HIDDEN_SITE_GROUP)
        self._layout = np.zeros(0)
        self._steps = 0
        self._needs_reset = True

    @property
    def goal(self) -> np.ndarray:
        """The desired goal xyz ``[3]`` of the episode."""
        return np.array(self._raw.goal, dtype=np.float64)

    @property
    def layout(self) -> np.ndarray:
        """What the last reset drew: the goal xyz, then the object's start xy for the tasks with an object."""
        return self._layout.copy()

    @property
    def dt(self) -> float:
        """Seconds of simulated time per agent step."""
        return float(self._raw.dt * self.config.action_repeat)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """Start an episode on a goal (and object) layout drawn from ``seed`` (or from the env's generator)."""
        super().reset(seed=seed)
        obs, _ = self._raw.reset(seed=int(self.np_random.integers(2**31)))
        start = [self.goal] + ([obs["observation"][OBJECT_POS][:2]] if self._raw.has_object else [])
        self._layout = np.concatenate(start).astype(np.float64)
        self._place_goal_marker()
        self._steps = 0
        self._needs_reset = False
        return obs, self._info(obs, False)

    def step(self, action: np.ndarray) -> tuple[dict, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply ``action`` (clipped to [-1, 1]) for ``action_repeat`` simulator steps of Fetch's own.

        Raises:
            ValueError: the action is not numeric, has the wrong shape, or holds NaN or inf.
            RuntimeError: the episode has ended (or never started); call :meth:`reset`.
        """
        action = self._begin_step(action)
        for _ in range(self.config.action_repeat):
            obs, reward, _, _, info = self._raw.step(action)
        truncated = self._end_step()
        return obs, float(reward), False, truncated, self._info(obs, bool(info["is_success"]))

    def get_state(self) -> FetchState:
        """A copy of the full simulation state."""
        data = self.data
        return FetchState(qpos=data.qpos.copy(), qvel=data.qvel.copy(), mocap_pos=data.mocap_pos.copy(),
                          mocap_quat=data.mocap_quat.copy(), ctrl=data.ctrl.copy(),
                          warmstart=data.qacc_warmstart.copy(), goal=self.goal, layout=self.layout, step=self._steps)

    def set_state(self, state: FetchState) -> None:
        """Continue from ``state``: every dynamic quantity, the goal and the layout restored."""
        data = self.data
        if state.qpos.shape != data.qpos.shape or state.qvel.shape != data.qvel.shape:
            raise ValueError(
                f"state is of another task: qpos {state.qpos.shape} and qvel {state.qvel.shape}, "
                f"{self.config.task} has {data.qpos.shape} and {data.qvel.shape}"
            )
        if not 0 <= state.step <= self.config.max_episode_steps:
            raise ValueError(f"state step {state.step} is outside [0, {self.config.max_episode_steps}]")
        data.qpos[:], data.qvel[:] = state.qpos, state.qvel
        data.mocap_pos[:], data.mocap_quat[:] = state.mocap_pos, state.mocap_quat
        data.ctrl[:] = state.ctrl
        self._raw.goal = np.array(state.goal)
        mujoco.mj_forward(self.model, data)
        self._place_goal_marker()
        data.qacc_warmstart[:] = state.warmstart
        self._layout = np.array(state.layout)
        self._steps = state.step
        self._needs_reset = state.step >= self.config.max_episode_steps

    def _place_goal_marker(self) -> None:
        """Move the shown goal marker to the episode's goal (Fetch's own render callback), once per episode, so
        that captures never touch the simulation."""
        if not self.config.hide_goal:
            self._raw._render_callback()

    def _install_views(self) -> None:
        """Put :data:`VIEWS` (one for now) into the model as fixed world cameras."""
        model = self.model
        for view, slot in zip(VIEWS.values(), [camera_id(model, _VIEW_SLOT)], strict=True):
            model.cam_bodyid[slot] = 0  # the world body: fixed, whatever the robot does
            model.cam_mode[slot] = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
            model.cam_pos[slot] = view.position
            model.cam_quat[slot] = view.quaternion()
            model.cam_fovy[slot] = view.fovy
        mujoco.mj_kinematics(model, self.data)

    def _camera_id(self, name: str) -> int:
        if name in VIEWS:
            return camera_id(self.model, _VIEW_SLOT)
        if name == _VIEW_SLOT:
            raise ValueError(f"camera {_VIEW_SLOT!r} holds the added view 'side'; name it 'side'")
        return camera_id(self.model, name)

    @staticmethod
    def _info(obs: dict, success: bool) -> dict[str, Any]:
        state = np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float64)
        return {"is_success": float(success), "success": success, "state": state}


def reach_expert(state: np.ndarray) -> np.ndarray:
    """FetchReach: the gripper straight at the goal (an action of 1 moves the mocap target 5 cm)."""
    return np.append(np.clip(10 * (state[-GOAL_DIM:] - state[:3]), -1, 1), 0.0).astype(np.float32)


def push_expert(state: np.ndarray) -> np.ndarray:
    """FetchPush: the closed gripper goes above a point behind the object (seen from the goal), down to the
    object's height, then pushes it by the offset still left to the goal, and holds still within 2 cm of it."""
    grip, obj, goal = state[:3], state[OBJECT_POS], state[-GOAL_DIM:]
    direction = goal[:2] - obj[:2]
    distance = np.linalg.norm(direction)
    direction = direction / max(distance, 1e-6)
    behind = obj[:2] - 0.06 * direction
    offset = grip[:2] - obj[:2]
    along = float(offset @ direction)
    across = abs(float(offset[0] * direction[1] - offset[1] * direction[0]))
    if distance < 0.02:  # there: hold still, as the object slides on
        target = grip
    elif along < -0.02 and across < 0.02 and grip[2] < obj[2] + 0.02:  # low behind it, in line: push it the rest
        target = np.append(grip[:2] + goal[:2] - obj[:2], obj[2])
    elif np.linalg.norm(grip[:2] - behind) < 0.015:  # above the start of the push: go down
        target = np.append(behind, obj[2])
    else:  # travel above the object's height
        target = np.append(behind, obj[2] + 0.07)
    return np.append(np.clip(10 * (target - grip), -1, 1), -1.0).astype(np.float32)


FINGERS = slice(9, 11)
"""the two finger joints' positions in Fetch's observation (each about 0.05 open, 0.025 around the 5 cm block)"""
HOLDING_WIDTH = 0.06
"""finger opening (the two positions summed, metres) below which fingers at the block hold it"""


def pick_and_place_expert(state: np.ndarray) -> np.ndarray:
    """FetchPickAndPlace: the open gripper goes above the block, down around it, closes, and carries the held block
    to the goal (which may be in the air)."""
    grip, obj, goal = state[:3], state[OBJECT_POS], state[-GOAL_DIM:]
    at_block = np.linalg.norm(grip - obj) < 0.015
    closed = state[FINGERS].sum() < HOLDING_WIDTH
    if at_block and closed:  # held: carry it to the goal
        target, fingers = grip + goal - obj, -1.0
    elif at_block:  # around it: close
        target, fingers = grip, -1.0
    elif np.linalg.norm(grip[:2] - obj[:2]) < 0.01:  # above it: go down, open
        target, fingers = obj, 1.0
    else:  # travel above it, open
        target, fingers = np.append(obj[:2], obj[2] + 0.05), 1.0
    return np.append(np.clip(10 * (target - grip), -1, 1), fingers).astype(np.float32)


EXPERTS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "FetchReach-v4": reach_expert, "FetchPush-v4": push_expert, "FetchPickAndPlace-v4": pick_and_place_expert}


@dataclass(frozen=True)
class FetchFamily:
    """The Fetch family (:class:`~gwm_gym.capture.protocol.TaskFamily`): gymnasium-robotics' four v4 tasks with
    their own episode (50 steps, no action repeat), the views ``external_camera_0`` and ``side``, and scripted
    experts for Reach, Push and PickAndPlace."""

    name: str = "Fetch"
    default_task: str = "FetchReach-v4"
    cameras: tuple[str, ...] = ("external_camera_0", "side")
    action_repeat: int = 1
    max_episode_steps: int = 50
    action_dim: int = ACTION_DIM
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.6, 0.3, 0.405), (1.6, 1.2, 1.2))
    """above the table's top (z = 0.4) and around it, reaching back over the arm to the robot's torso"""

    def tasks(self) -> tuple[str, ...]:
        return tuple(sorted(TASKS))

    def state_layout(self, task: str) -> StateLayout:
        if task == "FetchReach-v4":  # grip xyz, finger positions, grip velocity, finger velocities
            return StateLayout(dim=13, current=slice(0, 10), goal=slice(10, 13), hand=slice(0, 3),
                               gripper=slice(3, 5), object=None, achieved=slice(0, 3), condition=(0, 1, 2, 3, 4))
        # grip xyz, object xyz, object - grip, finger positions, object rotation, object and grip velocities
        return StateLayout(dim=28, current=slice(0, 25), goal=slice(25, 28), hand=slice(0, 3), gripper=slice(9, 11),
                           object=OBJECT_POS, achieved=OBJECT_POS, condition=(0, 1, 2, 3, 4, 5, 9, 10))

    def make(self, config: CaptureConfig, render_mode: str | None = None) -> FetchTask:
        return FetchTask(config, render_mode)

    def expert(self, task: str) -> Callable[[np.ndarray], np.ndarray]:
        if task not in EXPERTS:
            raise ValueError(f"no scripted Fetch expert for {task!r}; experts: {sorted(EXPERTS)}")
        return EXPERTS[task]

    def state_from_arrays(self, arrays: dict[str, np.ndarray]) -> FetchState:
        return FetchState.from_arrays(arrays)

    def hand_target(self, task: str, action_repeat: int) -> None:
        """None: each Fetch step sets the mocap to the gripper's own position plus the action's move, so no target
        is held between steps."""
        return None

    def target_of(self, arrays: dict[str, np.ndarray]) -> None:
        return None

    def is_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """``[...]`` bool: goals ``[..., 3]`` within :data:`DISTANCE_THRESHOLD` of each other."""
        from gymnasium_robotics.envs.fetch.fetch_env import goal_distance

        return goal_distance(np.asarray(achieved_goal), np.asarray(desired_goal)) < DISTANCE_THRESHOLD

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        """The tasks' sparse reward ``-(distance > threshold)`` of goals ``[..., 3]``, float32 ``[...]``, as
        gymnasium-robotics computes it (its ``goal_distance``)."""
        return -(~self.is_success(achieved_goal, desired_goal)).astype(np.float32)


FAMILY = FetchFamily()
