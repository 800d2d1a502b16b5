"""Tests for gwm_gym.reconstruct: pixel-aligned Gaussians, workspace split, and re-render fidelity."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from gwm_gym.camera import Camera
from gwm_gym.capture import CaptureConfig, Frame, MetaWorldTask
from gwm_gym.metrics import psnr
from gwm_gym.reconstruct import PixelAlignedReconstructor, ReconstructConfig, Workspace, pixel_gaussians
from gwm_gym.render import RenderConfig, rasterize

RENDER = RenderConfig(eps2d=0.0)  # pixel colours are already filtered samples (see gwm_gym.reconstruct)
VIEWS = ("corner", "corner2", "corner3")  # the first two are captured, corner3 is the novel view
METAWORLD = ReconstructConfig().for_task("reach-v3")  # the frames' tasks are MetaWorld's, which share one workspace


def capture(task: str, seed: int = 1, steps: int = 15) -> Frame:
    env = MetaWorldTask(CaptureConfig(task=task))
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, 4))
    frame = env.capture(cameras=VIEWS)
    env.close()
    return frame


@pytest.fixture(scope="module", params=["reach-v3", "button-press-topdown-v3"])
def frame(request: pytest.FixtureRequest) -> Frame:
    return capture(request.param)


def test_pixel_gaussians_sit_on_their_pixels() -> None:
    """Each pixel's Gaussian projects back to its pixel centre at its depth, with a one-pixel-sized scale."""
    camera = Camera.look_at([0.0, -1.0, 0.5], [0.0, 0.0, 0.0], 50.0, 8, 6)
    depth = torch.linspace(0.5, 2.0, 48).reshape(1, 6, 8)
    rgb = torch.randint(0, 256, (1, 6, 8, 3), dtype=torch.uint8)
    g, flat = pixel_gaussians(rgb, depth, camera, scale_px=0.5, opacity=0.9)
    assert g.means.shape == (1, 48, 3) and torch.equal(flat, depth.reshape(-1))
    uv, z = camera.project(g.means[0].double())
    v, u = torch.meshgrid(torch.arange(6) + 0.5, torch.arange(8) + 0.5, indexing="ij")
    torch.testing.assert_close(uv[0], torch.stack([u, v], -1).reshape(-1, 2).double(), atol=1e-4, rtol=0)
    torch.testing.assert_close(z[0].float(), depth.reshape(-1), atol=1e-5, rtol=0)
    torch.testing.assert_close(g.scales[0, :, 0], 0.5 * depth.reshape(-1) / camera.K[0, 0, 0].float())
    torch.testing.assert_close(g.colors[0], rgb.reshape(-1, 3).float() / 255)
    assert (g.opacities == 0.9).all()


@pytest.mark.parametrize(
    ("rgb_shape", "depth", "message"),
    [
        ((1, 6, 7, 3), torch.ones(1, 6, 8), "rgb must be"),
        ((1, 6, 8, 3), torch.zeros(1, 6, 8), "finite and positive"),
        ((1, 6, 8, 3), torch.full((1, 6, 8), float("nan")), "finite and positive"),
    ],
)
def test_pixel_gaussians_reject_bad_input(rgb_shape: tuple, depth: torch.Tensor, message: str) -> None:
    """Mismatched image sizes and non-positive or NaN depth raise a ValueError naming the problem."""
    camera = Camera.look_at([0.0, -1.0, 0.5], [0.0, 0.0, 0.0], 50.0, 8, 6)
    with pytest.raises(ValueError, match=message):
        pixel_gaussians(torch.zeros(rgb_shape, dtype=torch.uint8), depth, camera, 0.5, 0.9)


def test_config_errors() -> None:
    """Invalid workspace boxes and reconstructor settings are refused, and so is a reconstructor whose workspace
    leaves a bound to the task family."""
    with pytest.raises(ValueError, match="low < high"):
        Workspace(low=(0, 0, 1), high=(1, 1, 0))
    with pytest.raises(ValueError, match="low < high"):
        Workspace(low=(0, 0, 2)).for_task("reach-v3")  # above MetaWorld's top
    with pytest.raises(ValueError, match=r"needs the workspace's bounds.*ReconstructConfig.for_task\(task\)"):
        PixelAlignedReconstructor(ReconstructConfig())
    with pytest.raises(ValueError, match=r"leaves a bound to the task family"):
        Workspace(high=(1.0, 1.0, 1.0)).contains(torch.zeros(2, 3))
    bad = [({"scale_px": 0}, "scale_px"), ({"opacity": 1.0}, "opacity"), ({"num_gaussians": 0}, "num")]
    for kwargs, message in bad:
        with pytest.raises(ValueError, match=message):
            ReconstructConfig(**kwargs)


def test_workspace_split_and_background(frame: Frame) -> None:
    """Every valid pixel lands in exactly one part; the foreground is inside the box; the sky is the background."""
    recon = PixelAlignedReconstructor(METAWORLD)
    scene = recon(frame.rgb[:2], frame.depth[:2], frame.camera[0:2])
    box = recon.config.workspace
    assert box.contains(scene.foreground.means[0]).all()
    assert not box.contains(scene.backdrop.means[0]).any()
    valid = int((frame.depth[:2] < recon.config.max_depth).sum())
    assert scene.foreground.num_splats + scene.backdrop.num_splats == valid
    assert scene.foreground.num_splats > 800  # the robot arm and the objects
    sky = frame.rgb[:2][frame.depth[:2] >= recon.config.max_depth]
    np.testing.assert_allclose(scene.background.numpy(), np.median(sky, 0) / 255, atol=1 / 255)


def test_rerender_reproduces_the_capture(frame: Frame) -> None:
    """Rendering the reconstruction from its capture cameras gives >= 30 dB and < 1 cm foreground depth error."""
    recon = PixelAlignedReconstructor(METAWORLD)
    scene = recon(frame.rgb[:2], frame.depth[:2], frame.camera[0:2])
    out = rasterize(scene.scene(), frame.camera.to(dtype=torch.float32), scene.background, RENDER)
    target = torch.from_numpy(frame.rgb).float() / 255
    depth = torch.from_numpy(frame.depth)
    points = frame.camera.unproject(depth.double())
    for c, view in enumerate(VIEWS):
        value = psnr(out.rgb[0, c], target[c]).item()
        foreground = recon.config.workspace.contains(points[c]) & (depth[c] < recon.config.max_depth)
        error = (out.depth[0, c] - depth[c])[foreground].abs().mean().item()
        print(f"{view}: PSNR {value:.2f} dB, foreground depth error {100 * error:.2f} cm")
        if c < 2:
            assert value >= 30.0, f"{view}: PSNR {value:.2f} dB"
            assert error < 0.01, f"{view}: foreground depth error {error:.4f} m"
        else:  # a novel view: disoccluded regions show the sky, so it is only checked to be far from noise
            assert value >= 13.0, f"novel view {view}: PSNR {value:.2f} dB"


def test_resample_to_fixed_count(frame: Frame) -> None:
    """num_gaussians gives exactly N foreground splats by FPS, or pads with transparent copies when short."""
    full = PixelAlignedReconstructor(METAWORLD)(frame.rgb[:2], frame.depth[:2], frame.camera[0:2]).foreground
    for n in (512, full.num_splats + 100):
        fg = PixelAlignedReconstructor(replace(METAWORLD, num_gaussians=n))(
            frame.rgb[:2], frame.depth[:2], frame.camera[0:2]
        ).foreground
        assert fg.num_splats == n
        kept = min(n, full.num_splats)
        distances = torch.cdist(fg.means[0, :kept].double(), full.means[0].double(),
                                compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values  # exact, no matmul
        assert distances.max() == 0  # sampled splats are splats of the full reconstruction
        assert (fg.opacities[0, :kept] > 0).all() and (fg.opacities[0, kept:] == 0).all()
