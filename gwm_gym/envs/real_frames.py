"""The real twin's frames on demand: the poses of an episode's first frame and its last few, captured and
reconstructed only when an observation, a render or a branching dream asks for them, and then once.

Dimensions: C cameras, H x W pixels; frames are indexed by their agent step in the episode (0: the reset).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from gwm_gym.capture import CameraTask, Frame, Pose
from gwm_gym.splats import Gaussians


class RealFrames:
    """The captures of one episode of ``task``, made from kept poses when first asked for.

    Frame 0 (whose foreground fixes the episode's token anchors) and the last ``keep`` frames (a dream's context)
    stay available; the capture of a pose is the capture the task gave at that moment, bit for bit.

    Args:
        task: the real task; its simulation is never moved by a capture.
        keep: frames kept behind the current one, the current one included (>= 1).
    """

    def __init__(self, task: CameraTask, keep: int) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.task, self.keep = task, keep
        self.index = -1
        """the current frame's step in the episode (-1 before the first :meth:`start`)"""
        self._poses: dict[int, Pose] = {}
        self._frames: dict[int, Frame] = {}
        self._policy: dict[int, np.ndarray] = {}  # policy-camera images of frames captured for it alone
        self._foregrounds: dict[int, Gaussians] = {}
        self._states: dict[int, np.ndarray | None] = {}

    def start(self, state: np.ndarray | None = None) -> None:
        """Forget the last episode; the task's current pose (and flat ``state``) is frame 0."""
        for store in (self._poses, self._frames, self._policy, self._foregrounds, self._states):
            store.clear()
        self.index = -1
        self.record(state)

    def record(self, state: np.ndarray | None = None) -> None:
        """The task's current pose (and flat ``state``) is the next frame; frames older than ``keep`` (but frame 0)
        are dropped."""
        self.index += 1
        self._poses[self.index] = self.task.pose()
        self._states[self.index] = state
        old = self.index - self.keep
        if old > 0:
            for store in (self._poses, self._frames, self._policy, self._foregrounds, self._states):
                store.pop(old, None)

    def state(self, index: int | None = None) -> np.ndarray | None:
        """The flat state recorded with frame ``index`` (default: the current one), None if none was given."""
        return self._states[self._check(index)]

    def frame(self, index: int | None = None) -> Frame:
        """The capture of every camera of frame ``index`` (default: the current one)."""
        index = self._check(index)
        if index not in self._frames:
            self._frames[index] = self.task.capture(pose=self._poses[index])
            self._policy.pop(index, None)
        return self._frames[index]

    def policy_rgb(self, index: int | None = None) -> np.ndarray:
        """``[H, W, 3]`` uint8 policy-camera image of frame ``index`` (default: the current one), rendered alone
        where no full capture of it was made."""
        index = self._check(index)
        if index in self._frames:
            return self._frames[index].rgb[0]
        if index not in self._policy:
            self._policy[index] = self.task.capture(self.task.config.cameras[:1], pose=self._poses[index]).rgb[0]
        return self._policy[index]

    def foreground(self, index: int, reconstruct: Callable[[Frame], Gaussians]) -> Gaussians:
        """Frame ``index``'s foreground, made once by ``reconstruct`` (``Frame -> Gaussians``) from its capture."""
        index = self._check(index)
        if index not in self._foregrounds:
            self._foregrounds[index] = reconstruct(self.frame(index))
        return self._foregrounds[index]

    def _check(self, index: int | None) -> int:
        index = self.index if index is None else index
        if index not in self._poses:
            raise KeyError(f"frame {index} is not kept: frame 0 and frames {max(0, self.index - self.keep + 1)}-"
                           f"{self.index} are")
        return index
