"""Real tasks with cameras: the task-family seam and its families (MetaWorld, Fetch), one-pass RGB-D, state save
and restore, captures of earlier poses."""

from gwm_gym.capture.metaworld import ACTION_DIM, OBS_DIM, MetaWorldTask, SimState, list_tasks
from gwm_gym.capture.protocol import (
    CaptureConfig,
    CapturedTask,
    Frame,
    HandTarget,
    StateLayout,
    TaskFamily,
    all_tasks,
    families,
    family_of,
    get_family,
    goal_conditioned,
    one_family,
    register_family,
    validate_action,
)
from gwm_gym.capture.rgbd import RGBDRenderer, upright_cameras
from gwm_gym.capture.task import CameraTask, Pose

__all__ = [
    "ACTION_DIM",
    "OBS_DIM",
    "CameraTask",
    "CaptureConfig",
    "CapturedTask",
    "Frame",
    "HandTarget",
    "MetaWorldTask",
    "Pose",
    "RGBDRenderer",
    "SimState",
    "StateLayout",
    "TaskFamily",
    "all_tasks",
    "families",
    "family_of",
    "get_family",
    "goal_conditioned",
    "list_tasks",
    "one_family",
    "register_family",
    "upright_cameras",
    "validate_action",
]
