"""Pinhole cameras shared by capture, reconstruction and rendering.

Dimensions: C cameras, H x W pixels, P points. Conventions (OpenCV): camera x right, y down, z forward;
pixel (u, v) has its centre at (u + 0.5, v + 0.5); depth is the distance along the camera z axis in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


@dataclass
class Camera:
    """A batch of C pinhole cameras that share one image size.

    Attributes:
        K: intrinsics ``[C, 3, 3]`` (fx, fy in pixels; cx, cy in pixels).
        world_to_cam: extrinsics ``[C, 4, 4]``, world point -> camera frame (OpenCV axes).
        width: image width W in pixels.
        height: image height H in pixels.

    Example:
        >>> cam = Camera.look_at(eye=[1.0, 0, 0.5], target=[0, 0, 0], fovy_deg=45, width=64, height=64)
        >>> cam.K.shape, cam.world_to_cam.shape
        (torch.Size([1, 3, 3]), torch.Size([1, 4, 4]))
    """

    K: Tensor
    world_to_cam: Tensor
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.K.ndim == 2:
            self.K = self.K[None]
        if self.world_to_cam.ndim == 2:
            self.world_to_cam = self.world_to_cam[None]
        if self.K.shape[1:] != (3, 3) or self.world_to_cam.shape[1:] != (4, 4):
            raise ValueError(
                f"Camera needs K [C,3,3] and world_to_cam [C,4,4], got {tuple(self.K.shape)} and "
                f"{tuple(self.world_to_cam.shape)}"
            )
        if self.K.shape[0] != self.world_to_cam.shape[0]:
            raise ValueError(f"K has {self.K.shape[0]} cameras but world_to_cam has {self.world_to_cam.shape[0]}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        self.world_to_cam = self.world_to_cam.to(self.K.dtype)

    def __len__(self) -> int:
        return self.K.shape[0]

    def __getitem__(self, index: int | slice | list[int]) -> Camera:
        """Select cameras; an int keeps the camera dimension (``cam[0]`` has C = 1)."""
        if isinstance(index, int):
            index = [index]
        return Camera(self.K[index], self.world_to_cam[index], self.width, self.height)

    @staticmethod
    def cat(cameras: list[Camera]) -> Camera:
        """The cameras of several ``Camera`` objects of one image size, in order.

        Raises:
            ValueError: no cameras, or image sizes differ.
        """
        if not cameras:
            raise ValueError("Camera.cat needs at least one Camera")
        sizes = {(c.width, c.height) for c in cameras}
        if len(sizes) > 1:
            raise ValueError(f"Camera.cat needs one image size, got {sorted(sizes)}")
        dtype = cameras[0].K.dtype
        return Camera(
            torch.cat([c.K.to(dtype) for c in cameras]),
            torch.cat([c.world_to_cam.to(dtype) for c in cameras]),
            cameras[0].width,
            cameras[0].height,
        )

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Camera:
        return Camera(self.K.to(device, dtype), self.world_to_cam.to(device, dtype), self.width, self.height)

    @property
    def cam_to_world(self) -> Tensor:
        """Inverse extrinsics ``[C, 4, 4]``."""
        return torch.linalg.inv(self.world_to_cam)

    @property
    def position(self) -> Tensor:
        """Camera centres in world coordinates ``[C, 3]``."""
        return self.cam_to_world[:, :3, 3]

    def unproject(self, depth: Tensor) -> Tensor:
        """Back-project a depth map to world points at every pixel centre.

        Args:
            depth: ``[C, H, W]`` z-depth in metres.

        Returns:
            ``[C, H, W, 3]`` world coordinates.
        """
        if depth.shape != (len(self), self.height, self.width):
            raise ValueError(f"depth must be [{len(self)}, {self.height}, {self.width}], got {tuple(depth.shape)}")
        v, u = torch.meshgrid(
            torch.arange(self.height, dtype=depth.dtype, device=depth.device) + 0.5,
            torch.arange(self.width, dtype=depth.dtype, device=depth.device) + 0.5,
            indexing="ij",
        )
        K = self.K.to(depth)
        fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
        cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
        cam_pts = torch.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], dim=-1)  # [C,H,W,3]
        c2w = self.cam_to_world.to(depth)
        return torch.einsum("cij,chwj->chwi", c2w[:, :3, :3], cam_pts) + c2w[:, None, None, :3, 3]

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Project world points into every camera.

        Args:
            points: ``[P, 3]`` world coordinates.

        Returns:
            ``(uv [C, P, 2] in pixels, z [C, P] depth in metres)``.
        """
        w2c = self.world_to_cam.to(points)
        cam = points @ w2c[:, :3, :3].transpose(1, 2) + w2c[:, None, :3, 3]  # [C,P,3]
        z = cam[..., 2]
        uv = torch.einsum("cij,cpj->cpi", self.K.to(points)[:, :2, :], cam) / z[..., None]
        return uv, z

    def to_dict(self) -> dict[str, list | int]:
        """JSON-ready form (nested lists), inverse of :meth:`from_dict`."""
        return {
            "K": self.K.tolist(),
            "world_to_cam": self.world_to_cam.tolist(),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        return cls(
            torch.tensor(d["K"], dtype=torch.float64),
            torch.tensor(d["world_to_cam"], dtype=torch.float64),
            int(d["width"]),
            int(d["height"]),
        )

    @staticmethod
    def intrinsics(fovy_deg: float, width: int, height: int) -> Tensor:
        """``[3, 3]`` intrinsics of a camera with square pixels and vertical field of view ``fovy_deg``."""
        f = (height / 2) / np.tan(np.deg2rad(fovy_deg) / 2)
        return torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=torch.float64)

    @classmethod
    def look_at(
        cls,
        eye: list[float],
        target: list[float],
        fovy_deg: float,
        width: int,
        height: int,
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ) -> Camera:
        """One camera at ``eye`` looking at ``target`` with world ``up`` pointing up in the image."""
        eye_t, target_t, up_t = (torch.tensor(x, dtype=torch.float64) for x in (eye, target, up))
        forward = target_t - eye_t
        forward = forward / forward.norm()
        right = torch.linalg.cross(forward, up_t)
        if right.norm() < 1e-9:
            raise ValueError("look_at: the view direction is parallel to `up`")
        right = right / right.norm()
        down = torch.linalg.cross(forward, right)
        R = torch.stack([right, down, forward])  # rows: camera axes in world coordinates
        w2c = torch.eye(4, dtype=torch.float64)
        w2c[:3, :3] = R
        w2c[:3, 3] = -R @ eye_t
        return cls(cls.intrinsics(fovy_deg, width, height), w2c, width, height)
