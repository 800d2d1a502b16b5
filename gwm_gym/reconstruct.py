"""RGB-D views -> pixel-aligned 3D Gaussians, split into the workspace and its static backdrop.

Dimensions: C cameras, H x W pixels, N Gaussians. Each valid pixel becomes one Gaussian: centre = the pixel
centre back-projected at its depth, colour = the pixel, an isotropic scale proportional to the pixel's
footprint (depth / focal length), so every splat covers about one pixel of the view it came from. Pixels
at the far plane (MuJoCo's empty sky) become no Gaussian; their colour is kept as the scene's background.

Pixel colours are already area-filtered samples, so these scenes are rendered without the extra screen-space
dilation of 3DGS (``RenderConfig(eps2d=0)``): with eps2d = 0.3 px^2 each splat bleeds about 40 % into its
neighbours and the capture view drops from 33 to 27 dB (measured on push-v3, tests/test_reconstruct.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from gwm_gym.camera import Camera
from gwm_gym.capture.protocol import family_of
from gwm_gym.splats import Gaussians
from gwm_gym.splats.fps import farthest_point_sample


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box in world coordinates (metres) holding everything that can move.

    A bound left None is the task family's (:attr:`~gwm_gym.capture.protocol.TaskFamily.workspace`), filled in by
    :meth:`for_task` where the task is known (a config of any family leaves the box to it); :meth:`of_task` is a
    task's box itself.

    Attributes:
        low: the box's lowest corner xyz, or None (the family's).
        high: its highest corner xyz, or None (the family's).
    """

    low: tuple[float, float, float] | None = None
    high: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        bounds = [b for b in (self.low, self.high) if b is not None]
        if any(len(b) != 3 for b in bounds) or (self.resolved and any(lo >= hi for lo, hi in zip(self.low, self.high))):
            raise ValueError(f"Workspace needs 3-D low < high, got low={self.low}, high={self.high}")

    @property
    def resolved(self) -> bool:
        """Whether both bounds are set (a box :meth:`contains` can test against)."""
        return self.low is not None and self.high is not None

    def for_task(self, task: str) -> Workspace:
        """This box with each bound left None set to ``task``'s family's.

        Raises:
            ValueError: an unknown task, or the bounds then make no box (low >= high somewhere).
        """
        if self.resolved:
            return self
        low, high = family_of(task).workspace
        return Workspace(tuple(low) if self.low is None else self.low, tuple(high) if self.high is None else self.high)

    @classmethod
    def of_task(cls, task: str) -> Workspace:
        """The workspace of ``task``'s family."""
        return cls().for_task(task)

    def contains(self, points: Tensor) -> Tensor:
        """``[..., 3]`` points -> ``[...]`` bool, True inside the box.

        Raises:
            ValueError: a bound is left to the family (see :meth:`for_task`).
        """
        if not self.resolved:
            raise ValueError(f"the workspace {self} leaves a bound to the task family: fill it with "
                             "Workspace.for_task(task)")
        low = torch.tensor(self.low, dtype=points.dtype, device=points.device)
        high = torch.tensor(self.high, dtype=points.dtype, device=points.device)
        return ((points >= low) & (points <= high)).all(dim=-1)


@dataclass(frozen=True)
class ReconstructConfig:
    """Settings of the pixel-aligned reconstructor.

    Attributes:
        workspace: the box whose Gaussians form the foreground; a bound left None is the task family's (filled by
            :meth:`for_task`).
        scale_px: splat standard deviation in pixels of its source view (the world scale is
            ``scale_px * depth / focal``).
        opacity: opacity of every splat, in (0, 1).
        max_depth: pixels farther than this (metres) are background (MuJoCo puts empty sky at the far plane).
        num_gaussians: if set, the foreground is reduced to exactly this many Gaussians by farthest point
            sampling (padded with transparent copies when fewer pixels are valid), so frames batch together.
    """

    workspace: Workspace = field(default_factory=Workspace)
    scale_px: float = 0.3
    opacity: float = 0.99
    max_depth: float = 10.0
    num_gaussians: int | None = None

    def __post_init__(self) -> None:
        if self.scale_px <= 0:
            raise ValueError(f"scale_px must be > 0, got {self.scale_px}")
        if not 0 < self.opacity < 1:
            raise ValueError(f"opacity must lie in (0, 1), got {self.opacity}")
        if self.max_depth <= 0:
            raise ValueError(f"max_depth must be > 0, got {self.max_depth}")
        if self.num_gaussians is not None and self.num_gaussians <= 0:
            raise ValueError(f"num_gaussians must be positive or None, got {self.num_gaussians}")

    def for_task(self, task: str) -> ReconstructConfig:
        """This config with the workspace's bounds left to the family set to ``task``'s family's."""
        return replace(self, workspace=self.workspace.for_task(task))


@dataclass
class Reconstruction:
    """One scene: the Gaussians inside the workspace and the static backdrop outside it.

    Attributes:
        foreground: ``Gaussians`` with B = 1, what a world model predicts.
        backdrop: ``Gaussians`` with B = 1, static; rendered with the foreground, never predicted.
        background: ``[3]`` rgb in [0, 1] behind everything: the median colour of far pixels (black if none).
    """

    foreground: Gaussians
    backdrop: Gaussians
    background: Tensor

    def scene(self) -> Gaussians:
        """Foreground and backdrop together, for rendering."""
        return Gaussians.cat([self.foreground, self.backdrop], dim=1)


class Reconstructor(Protocol):
    """Anything that turns posed RGB-D views into a :class:`Reconstruction` (pixel-aligned, or learned)."""

    def __call__(self, rgb: np.ndarray | Tensor, depth: np.ndarray | Tensor, camera: Camera) -> Reconstruction:
        """Args: rgb ``[C, H, W, 3]`` uint8, depth ``[C, H, W]`` metres, camera with C views."""
        ...


def pixel_gaussians(
    rgb: np.ndarray | Tensor, depth: np.ndarray | Tensor, camera: Camera, scale_px: float, opacity: float
) -> tuple[Gaussians, Tensor]:
    """One Gaussian per pixel of every view.

    Args:
        rgb: ``[C, H, W, 3]`` uint8 (or float in [0, 1]).
        depth: ``[C, H, W]`` z-depth in metres.
        camera: the C views.
        scale_px: splat standard deviation in source-view pixels.
        opacity: opacity of every splat.

    Returns:
        ``(Gaussians with B = 1 and N = C*H*W, depth [C*H*W] float32)``, in view-major, row-major order.
    """
    rgb_t, depth_t = torch.as_tensor(np.asarray(rgb)), torch.as_tensor(np.asarray(depth))
    expected = (len(camera), camera.height, camera.width)
    if tuple(rgb_t.shape) != (*expected, 3) or tuple(depth_t.shape) != expected:
        raise ValueError(
            f"rgb must be {[*expected, 3]} and depth {list(expected)} for these cameras, got "
            f"{list(rgb_t.shape)} and {list(depth_t.shape)}"
        )
    if not torch.isfinite(depth_t).all() or (depth_t <= 0).any():
        raise ValueError("depth must be finite and positive everywhere")
    colors = rgb_t.float() / 255.0 if rgb_t.dtype == torch.uint8 else rgb_t.float()
    depth64 = depth_t.double()
    means = camera.unproject(depth64).reshape(-1, 3)
    focal = camera.K[:, 0, 0].to(depth64)[:, None, None]
    scales = (scale_px * depth64 / focal).reshape(-1, 1).expand(-1, 3)
    n = means.shape[0]
    quats = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(n, 4)
    g = Gaussians(
        means[None].float(),
        scales[None].float().contiguous(),
        quats[None].contiguous(),
        torch.full((1, n), opacity),
        colors.reshape(1, n, 3).clamp(0, 1),
    )
    return g, depth_t.reshape(-1).float()


class PixelAlignedReconstructor:
    """The default :class:`Reconstructor`: back-projected pixels, cropped to the workspace.

    Args:
        config: the reconstruction, its workspace resolved (:meth:`ReconstructConfig.for_task`).

    Raises:
        ValueError: the workspace leaves a bound to the task family.

    Example:
        >>> recon = PixelAlignedReconstructor(ReconstructConfig(num_gaussians=2048).for_task("reach-v3"))
        >>> scene = recon(frame.rgb, frame.depth, frame.camera)      # doctest: +SKIP
        >>> scene.foreground.num_splats
        2048
    """

    def __init__(self, config: ReconstructConfig) -> None:
        if not config.workspace.resolved:
            raise ValueError(f"the reconstructor needs the workspace's bounds, got {config.workspace}: "
                             "ReconstructConfig.for_task(task) sets those left None to the task family's")
        self.config = config

    def __call__(self, rgb: np.ndarray | Tensor, depth: np.ndarray | Tensor, camera: Camera) -> Reconstruction:
        cfg = self.config
        g, flat_depth = pixel_gaussians(rgb, depth, camera, cfg.scale_px, cfg.opacity)
        valid = flat_depth < cfg.max_depth
        inside = cfg.workspace.contains(g.means[0]) & valid
        fg = g.select(inside.nonzero()[:, 0][None])
        backdrop = g.select((valid & ~inside).nonzero()[:, 0][None])
        if cfg.num_gaussians is not None:
            fg = _resample(fg, cfg.num_gaussians)
        far = g.colors[0][~valid]
        background = far.median(dim=0).values if len(far) else torch.zeros(3)
        return Reconstruction(fg, backdrop, background)


def _resample(g: Gaussians, k: int) -> Gaussians:
    """Exactly ``k`` Gaussians: farthest point sampling, or transparent padding when fewer exist."""
    n = g.num_splats
    if n >= k:
        return g.select(farthest_point_sample(g.means, k))
    if n == 0:
        raise ValueError("the workspace holds no valid pixel; check the workspace box and the cameras")
    pad = g.select(torch.arange(k - n).remainder(n)[None])
    pad = Gaussians(pad.means, pad.scales, pad.quats, torch.zeros_like(pad.opacities), pad.colors)
    return Gaussians.cat([g, pad], dim=1)
