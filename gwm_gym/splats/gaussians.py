"""The batched 3D Gaussian container, its 14-D packing and validation.

Dimensions: B scenes, N Gaussians per scene. Packed layout (last axis, 14 channels):
``xyz (0:3) | scale xyz (3:6) | quaternion wxyz (6:10) | opacity (10) | rgb (11:14)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor

PACKED_DIM = 14
PACKED_LAYOUT = ("x", "y", "z", "sx", "sy", "sz", "qw", "qx", "qy", "qz", "opacity", "r", "g", "b")
_QUAT_TOL = 1e-3


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices from unit quaternions.

    Args:
        quats: ``[..., 4]`` wxyz, unit norm.

    Returns:
        ``[..., 3, 3]``.
    """
    w, x, y, z = quats.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*quats.shape[:-1], 3, 3)


@dataclass
class Gaussians:
    """B scenes of N 3D Gaussians each, in world coordinates (metres).

    Attributes:
        means: ``[B, N, 3]`` centres.
        scales: ``[B, N, 3]`` standard deviations along the local axes, > 0, metres.
        quats: ``[B, N, 4]`` unit quaternions wxyz (local -> world rotation).
        opacities: ``[B, N]`` in [0, 1].
        colors: ``[B, N, 3]`` linear RGB in [0, 1].

    Every construction validates shapes and values and raises ``ValueError`` naming the field.

    Example:
        >>> g = Gaussians.unpack(torch.cat([torch.zeros(1, 2, 3), torch.full((1, 2, 3), 0.01),
        ...     torch.tensor([1.0, 0, 0, 0]).expand(1, 2, 4), torch.full((1, 2, 1), 0.9),
        ...     torch.full((1, 2, 3), 0.5)], -1))
        >>> g.batch_size, g.num_splats, g.pack().shape
        (1, 2, torch.Size([1, 2, 14]))
    """

    means: Tensor
    scales: Tensor
    quats: Tensor
    opacities: Tensor
    colors: Tensor

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check shapes, finiteness and ranges; raise ``ValueError`` that names the offending field."""
        if self.means.ndim != 3 or self.means.shape[-1] != 3:
            raise ValueError(f"means must be [B, N, 3], got {tuple(self.means.shape)}")
        B, N = self.means.shape[:2]
        expected = {"scales": (B, N, 3), "quats": (B, N, 4), "opacities": (B, N), "colors": (B, N, 3)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if tuple(value.shape) != shape:
                raise ValueError(f"{name} must be {list(shape)} to match means, got {list(value.shape)}")
        for f in fields(self):
            value = getattr(self, f.name)
            if not value.is_floating_point():
                raise ValueError(f"{f.name} must be a floating-point tensor, got {value.dtype}")
            if value.dtype != self.means.dtype:
                raise ValueError(f"{f.name} is {value.dtype} but means are {self.means.dtype}")
            if value.device != self.means.device:
                raise ValueError(f"{f.name} is on {value.device} but means are on {self.means.device}")
        with torch.no_grad():
            for f in fields(self):
                if not torch.isfinite(getattr(self, f.name)).all():
                    raise ValueError(f"{f.name} contains NaN or inf")
            if B == 0 or N == 0:
                return
            if (self.scales <= 0).any():
                raise ValueError(f"scales must be > 0, min is {self.scales.min().item():.3g}")
            norm_err = (self.quats.norm(dim=-1) - 1).abs().max().item()
            if norm_err > _QUAT_TOL:
                raise ValueError(f"quats must have unit norm, max |norm - 1| is {norm_err:.3g}")
            if (self.opacities < 0).any() or (self.opacities > 1).any():
                raise ValueError("opacities must lie in [0, 1]")
            if (self.colors < 0).any() or (self.colors > 1).any():
                raise ValueError("colors must lie in [0, 1]")

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_splats(self) -> int:
        return self.means.shape[1]

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    def _map(self, fn) -> Gaussians:
        return Gaussians(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Gaussians:
        return self._map(lambda t: t.to(device=device, dtype=dtype))

    def detach(self) -> Gaussians:
        return self._map(Tensor.detach)

    def __getitem__(self, index: int | slice | Tensor | Sequence[int]) -> Gaussians:
        """Select scenes along B; an int keeps the batch dimension (``g[0]`` has B = 1)."""
        if isinstance(index, int):
            if not -self.batch_size <= index < self.batch_size:
                raise IndexError(f"scene index {index} is out of range for B={self.batch_size}")
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        return self._map(lambda t: t[index])

    def select(self, index: Tensor) -> Gaussians:
        """Gather Gaussians per scene.

        Args:
            index: ``[B, K]`` int64 indices into N (or ``[B, N]`` bool mask with the same count per scene).
        """
        if index.dtype == torch.bool:
            if tuple(index.shape) != (self.batch_size, self.num_splats):
                expected = [self.batch_size, self.num_splats]
                raise ValueError(f"a boolean mask must be [B, N] = {expected}, got {list(index.shape)}")
            counts = index.sum(dim=1)
            if counts.numel() and (counts != counts[0]).any():
                raise ValueError(f"a boolean mask must keep the same number per scene, got {counts.tolist()}")
            index = index.nonzero()[:, 1].reshape(self.batch_size, -1)
        if index.ndim != 2 or index.shape[0] != self.batch_size:
            raise ValueError(f"index must be [B={self.batch_size}, K], got {tuple(index.shape)}")
        if index.is_floating_point() or index.is_complex():
            raise ValueError(f"index must be an integer or bool tensor, got {index.dtype}")
        index = index.to(torch.int64)
        if index.numel() and ((index < 0) | (index >= self.num_splats)).any():
            raise ValueError(f"index values must lie in [0, N={self.num_splats})")

        def gather(t: Tensor) -> Tensor:
            idx = index.reshape(*index.shape, *([1] * (t.ndim - 2))).expand(*index.shape, *t.shape[2:])
            return t.gather(1, idx)

        return self._map(gather)

    @staticmethod
    def cat(items: Sequence[Gaussians], dim: int = 1) -> Gaussians:
        """Concatenate along scenes (``dim=0``) or along Gaussians (``dim=1``)."""
        if dim not in (0, 1):
            raise ValueError(f"dim must be 0 (scenes) or 1 (Gaussians), got {dim}")
        if not items:
            raise ValueError("cat needs at least one Gaussians")
        return Gaussians(**{f.name: torch.cat([getattr(g, f.name) for g in items], dim) for f in fields(Gaussians)})

    def pack(self) -> Tensor:
        """``[B, N, 14]`` in :data:`PACKED_LAYOUT` order."""
        return torch.cat([self.means, self.scales, self.quats, self.opacities[..., None], self.colors], dim=-1)

    @classmethod
    def unpack(cls, packed: Tensor) -> Gaussians:
        """Inverse of :meth:`pack`; ``packed`` is ``[B, N, 14]`` (or ``[N, 14]`` for one scene)."""
        if packed.ndim == 2:
            packed = packed[None]
        if packed.ndim != 3 or packed.shape[-1] != PACKED_DIM:
            raise ValueError(f"packed Gaussians must be [B, N, {PACKED_DIM}], got {tuple(packed.shape)}")
        return cls(packed[..., 0:3], packed[..., 3:6], packed[..., 6:10], packed[..., 10], packed[..., 11:14])

    def covariances(self) -> Tensor:
        """World-space covariances ``[B, N, 3, 3]`` = R S S^T R^T."""
        RS = quat_to_rotmat(self.quats) * self.scales[..., None, :]
        return RS @ RS.transpose(-1, -2)
