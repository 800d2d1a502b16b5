"""Real tasks with cameras: MetaWorld under the gwm-gym protocol, one-pass RGB-D, state save and restore."""

from gwm_gym.capture.metaworld import (
    ACTION_DIM,
    OBS_DIM,
    CaptureConfig,
    Frame,
    MetaWorldTask,
    SimState,
    list_tasks,
    validate_action,
)
from gwm_gym.capture.rgbd import RGBDRenderer, upright_cameras

__all__ = [
    "ACTION_DIM",
    "OBS_DIM",
    "CaptureConfig",
    "Frame",
    "MetaWorldTask",
    "RGBDRenderer",
    "SimState",
    "list_tasks",
    "upright_cameras",
    "validate_action",
]
