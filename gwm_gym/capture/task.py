"""What every real task with cameras shares: its MuJoCo model and data, RGB-D capture, rendering, pickling and
closing, over a wrapped simulator env (``_raw``) and a :class:`~gwm_gym.capture.rgbd.RGBDRenderer`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from gwm_gym.capture.protocol import CaptureConfig, Frame, validate_action
from gwm_gym.capture.rgbd import RGBDRenderer, camera_id, upright_cameras


@dataclass(frozen=True)
class Pose:
    """What a capture of a moment depends on: the joint positions and the mocap targets (the kinematics follow from
    them), cheap to keep for every step.

    Attributes:
        qpos: ``[nq]`` joint positions. mocap_pos: ``[nmocap, 3]``. mocap_quat: ``[nmocap, 4]`` wxyz.
    """

    qpos: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray


class CameraTask(gym.Env):
    """Base of a family's real task: a subclass sets ``config``, ``render_mode``, ``_raw`` (the simulator env, with
    ``model`` and ``data``), ``_renderer``, ``_cam_ids`` (the config's cameras), ``_steps`` and ``_needs_reset``,
    and defines ``get_state`` and ``set_state``; ``_camera_id`` maps a camera name to the model's camera, and a
    step runs between ``_begin_step`` and ``_end_step``."""

    config: CaptureConfig
    _raw: Any
    _renderer: RGBDRenderer
    _cam_ids: list[int]
    _steps: int
    _needs_reset: bool
    _posed: mujoco.MjData | None = None  # scratch data that captures of earlier poses render from

    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model."""
        return self._raw.model

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data."""
        return self._raw.data

    def pose(self) -> Pose:
        """A copy of the current :class:`Pose`: a later ``capture(pose=...)`` of it gives this moment's capture."""
        data = self.data
        return Pose(data.qpos.copy(), data.mocap_pos.copy(), data.mocap_quat.copy())

    def capture(self, cameras: tuple[str, ...] | None = None, segmentation: bool = False,
                pose: Pose | None = None) -> Frame:
        """RGB-D of ``cameras`` (default: the config's) in one pass per camera, at the current state or at ``pose``
        (a moment of this episode; the simulation is left as it is).

        Raises:
            ValueError: ``pose`` is of another model (its sizes differ).
        """
        ids = self._cam_ids if cameras is None else [self._camera_id(c) for c in cameras]
        data = self.data if pose is None else self._data_at(pose)
        rgb, depth, seg = self._renderer.render(data, ids, segmentation)
        views = upright_cameras(self.model, data, ids, self.config.width, self.config.height)
        return Frame(rgb, depth, views, seg)

    def _data_at(self, pose: Pose) -> mujoco.MjData:
        """Scratch data with ``pose``'s kinematics (as the live data had them at that moment)."""
        if self._posed is None:
            self._posed = mujoco.MjData(self.model)
        data = self._posed
        if pose.qpos.shape != data.qpos.shape or pose.mocap_pos.shape != data.mocap_pos.shape:
            raise ValueError(f"pose is of another model: qpos {pose.qpos.shape} and mocap {pose.mocap_pos.shape}, "
                             f"this one has {data.qpos.shape} and {data.mocap_pos.shape}")
        data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = pose.qpos, pose.mocap_pos, pose.mocap_quat
        mujoco.mj_forward(self.model, data)
        return data

    def render(self) -> np.ndarray | None:
        """The policy camera's upright ``[H, W, 3]`` uint8 frame when ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            return None
        return self.capture(self.config.cameras[:1]).rgb[0]

    def get_state(self) -> Any:
        raise NotImplementedError

    def set_state(self, state: Any) -> None:
        raise NotImplementedError

    def __getstate__(self) -> dict[str, Any]:
        """Config, generator and simulation state; GL and MuJoCo objects are rebuilt on unpickling."""
        state = None if self._needs_reset else self.get_state()
        return {"config": self.config, "render_mode": self.render_mode, "np_random": self._np_random, "sim": state}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["config"], state["render_mode"])
        self._np_random = state["np_random"]
        if state["sim"] is not None:
            self.set_state(state["sim"])

    def close(self) -> None:
        """Free the renderer and the simulator env."""
        self._renderer.close()
        self._raw.close()

    def _begin_step(self, action: Any) -> np.ndarray:
        """``action`` validated and clipped for a step of the running episode.

        Raises:
            ValueError: the action is not numeric, has the wrong shape, or holds NaN or inf.
            RuntimeError: the episode has ended (or never started).
        """
        if self._needs_reset:
            raise RuntimeError("the episode is over or has not started; call reset() first")
        return validate_action(action, self.action_space)

    def _end_step(self) -> bool:
        """Count the agent step; whether it truncates the episode (then a reset is needed)."""
        self._steps += 1
        self._needs_reset = self._steps >= self.config.max_episode_steps
        return self._needs_reset

    def _camera_id(self, name: str) -> int:
        return camera_id(self.model, name)
