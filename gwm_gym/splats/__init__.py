"""3D Gaussians: the container, farthest point sampling and .ply I/O."""

from gwm_gym.splats.fps import farthest_point_sample, fps_gaussians
from gwm_gym.splats.gaussians import PACKED_DIM, PACKED_LAYOUT, Gaussians, quat_to_rotmat
from gwm_gym.splats.ply import PLY_PROPERTIES, SH_C0, load_ply, save_ply

__all__ = [
    "PACKED_DIM",
    "PACKED_LAYOUT",
    "PLY_PROPERTIES",
    "SH_C0",
    "Gaussians",
    "farthest_point_sample",
    "fps_gaussians",
    "load_ply",
    "quat_to_rotmat",
    "save_ply",
]
