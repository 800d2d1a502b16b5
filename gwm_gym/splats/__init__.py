"""3D Gaussians: the container, farthest point sampling and .ply I/O."""

from gwm_gym.splats.gaussians import PACKED_DIM, PACKED_LAYOUT, Gaussians, quat_to_rotmat

__all__ = ["PACKED_DIM", "PACKED_LAYOUT", "Gaussians", "quat_to_rotmat"]
