"""Tests for gwm_gym.render: the tiled rasterizer against the all-pairs reference, gradients, edge cases, gsplat."""

from __future__ import annotations

import importlib.util

import pytest
import torch
from torch import Tensor

from gwm_gym.camera import Camera
from gwm_gym.render import RenderConfig, RenderOutput, rasterize, rasterize_reference
from gwm_gym.splats import Gaussians

FIELDS = ("means", "scales", "quats", "opacities", "colors")
TORCH = RenderConfig(backend="torch")


def random_gaussians(B: int, N: int, seed: int, dtype: torch.dtype = torch.float64, spread: float = 1.0) -> Gaussians:
    """Random anisotropic splats around the origin, a few pixels wide in the test cameras."""
    gen = torch.Generator().manual_seed(seed)
    quats = torch.randn(B, N, 4, generator=gen, dtype=torch.float64)
    return Gaussians(
        means=(spread * torch.randn(B, N, 3, generator=gen, dtype=torch.float64)).to(dtype),
        scales=torch.empty(B, N, 3, dtype=torch.float64).uniform_(0.03, 0.3, generator=gen).to(dtype),
        quats=(quats / quats.norm(dim=-1, keepdim=True)).to(dtype),
        opacities=torch.empty(B, N, dtype=torch.float64).uniform_(0.05, 1.0, generator=gen).to(dtype),
        colors=torch.rand(B, N, 3, generator=gen, dtype=torch.float64).to(dtype),
    )


def ring_cameras(C: int, width: int, height: int, radius: float = 2.5) -> Camera:
    """C cameras on a ring around the origin, all looking at it."""
    cams = []
    for c in range(C):
        angle = 2 * torch.pi * c / C + 0.3
        eye = [radius * float(torch.cos(torch.tensor(angle))), radius * float(torch.sin(torch.tensor(angle))), 0.8]
        cams.append(Camera.look_at(eye=eye, target=[0.0, 0.0, 0.0], fovy_deg=60, width=width, height=height))
    return Camera(torch.cat([c.K for c in cams]), torch.cat([c.world_to_cam for c in cams]), width, height)


def with_awkward_splats(g: Gaussians, camera: Camera) -> Gaussians:
    """Append, per camera, splats behind it, inside its near plane, and centred just off the image edge."""
    c2w = camera.cam_to_world.to(g.dtype)  # [C,4,4]
    fx, cx = camera.K[:, 0, 0].to(g.dtype), camera.K[:, 0, 2].to(g.dtype)
    edge_x = 1.05 * cx / fx  # x/z of a centre 5 % of the half width right of the image
    local = torch.stack(
        [
            torch.stack([torch.zeros_like(fx), torch.zeros_like(fx), torch.full_like(fx, -0.5)], -1),  # behind
            torch.stack([torch.zeros_like(fx), torch.zeros_like(fx), torch.full_like(fx, 0.005)], -1),  # z < near
            torch.stack([2.0 * edge_x, torch.zeros_like(fx), torch.full_like(fx, 2.0)], -1),  # off-screen right
        ],
        dim=1,
    )  # [C,3,3] camera-frame points
    world = torch.einsum("cij,ckj->cki", c2w[:, :3, :3], local) + c2w[:, None, :3, 3]
    world = world.reshape(1, -1, 3).expand(g.batch_size, -1, -1)
    extra = random_gaussians(g.batch_size, world.shape[1], seed=99, dtype=g.dtype)
    extra.means = world.contiguous()
    extra.scales = torch.full_like(extra.scales, 0.25)
    extra.opacities = torch.full_like(extra.opacities, 0.9)
    return Gaussians.cat([g, extra], dim=1)


def assert_outputs_close(a: RenderOutput, b: RenderOutput, **tol: float) -> None:
    """assert_close on rgb, depth and alpha, naming the field that differs."""
    for name in ("rgb", "depth", "alpha"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), msg=lambda m, name=name: f"{name}: {m}", **tol)


def loss_and_grads(render, g: Gaussians, camera: Camera, config: RenderConfig) -> tuple[RenderOutput, list[Tensor]]:
    """Render, take a random linear functional of rgb, depth and alpha, return the output and field gradients."""
    leaves = {name: getattr(g, name).detach().clone().requires_grad_(True) for name in FIELDS}
    out = render(Gaussians(**leaves), camera, config=config)
    gen = torch.Generator().manual_seed(7)
    loss = sum((getattr(out, k) * torch.randn(getattr(out, k).shape, generator=gen).to(getattr(out, k))).sum()
               for k in ("rgb", "depth", "alpha"))
    return out, list(torch.autograd.grad(loss, list(leaves.values())))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("B,C,width,height", [(2, 3, 37, 29), (1, 2, 16, 16), (3, 1, 23, 41)])
def test_tiled_matches_reference(seed: int, B: int, C: int, width: int, height: int) -> None:
    """The tiled path equals the all-pairs reference in values and in gradients of every Gaussian field."""
    camera = ring_cameras(C, width, height)
    g = with_awkward_splats(random_gaussians(B, 40, seed), camera)
    uv, z = camera.project(g.means[0])
    assert (z < TORCH.near).any(), "the scene must hold culled splats"
    assert ((uv[..., 0] > width) & (z > 0)).any(), "the scene must hold splats centred off-screen"
    out, grads = loss_and_grads(rasterize, g, camera, TORCH)
    ref, ref_grads = loss_and_grads(rasterize_reference, g, camera, TORCH)
    assert out.rgb.shape == (B, C, height, width, 3) and out.alpha.shape == (B, C, height, width)
    assert (ref.alpha > 0.5).any() and (ref.alpha < 0.1).any(), "the scene must cover part of the image"
    assert_outputs_close(out, ref, rtol=1e-9, atol=1e-11)
    for name, grad, ref_grad in zip(FIELDS, grads, ref_grads):
        assert ref_grad.abs().max() > 0, f"{name} has no gradient to compare"
        torch.testing.assert_close(grad, ref_grad, rtol=1e-7, atol=1e-9, msg=lambda m, name=name: f"d/d{name}: {m}")


def test_float32_close_to_float64() -> None:
    """In float32 the tiled path stays within 1e-4 of the float64 reference."""
    camera = ring_cameras(2, 37, 29)
    g = random_gaussians(2, 60, seed=3)
    out = rasterize(g.to(dtype=torch.float32), camera, config=TORCH)
    ref = rasterize_reference(g, camera, config=TORCH)
    assert out.rgb.dtype == torch.float32
    torch.testing.assert_close(out.rgb.double(), ref.rgb, rtol=0, atol=1e-4)
    torch.testing.assert_close(out.alpha.double(), ref.alpha, rtol=0, atol=1e-4)


@pytest.mark.parametrize("tile_size", [1, 3, 8, 16])
@pytest.mark.parametrize("depth_chunk", [1, 5, 32, 1000])
def test_tile_size_and_depth_chunk_do_not_change_result(tile_size: int, depth_chunk: int) -> None:
    """Tile size and depth chunk are performance knobs: the image equals the reference for each of them."""
    camera = ring_cameras(2, 19, 13)
    g = random_gaussians(2, 50, seed=4)
    config = RenderConfig(tile_size=tile_size, depth_chunk=depth_chunk, backend="torch")
    assert_outputs_close(rasterize(g, camera, config=config), rasterize_reference(g, camera), rtol=1e-9, atol=1e-11)


@pytest.mark.slow
def test_gradcheck_tiled() -> None:
    """Analytic gradients of the tiled path over a background match finite differences for all parameters."""
    camera = Camera(Camera.intrinsics(60, 10, 8), torch.eye(4, dtype=torch.float64), 10, 8)
    gen = torch.Generator().manual_seed(5)
    raw_means = (torch.randn(1, 3, 3, generator=gen, dtype=torch.float64) * 0.15
                 + torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)).requires_grad_(True)
    raw_scales = torch.empty(1, 3, 3, dtype=torch.float64).uniform_(-2.0, -1.5, generator=gen).requires_grad_(True)
    raw_quats = torch.randn(1, 3, 4, generator=gen, dtype=torch.float64).requires_grad_(True)
    raw_opacities = torch.empty(1, 3, dtype=torch.float64).uniform_(-1.0, 1.0, generator=gen).requires_grad_(True)
    raw_colors = torch.randn(1, 3, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    # alpha_min = 0 and min_transmittance = 0 remove the two thresholds where the image jumps; opacities in
    # (0.27, 0.73) keep alpha under alpha_max, and centres in view keep the Jacobian clamp inactive.
    config = RenderConfig(tile_size=4, depth_chunk=2, alpha_min=0.0, min_transmittance=0.0, backend="torch")
    background = torch.rand(1, 1, 8, 10, 3, generator=gen, dtype=torch.float64)

    def render(means: Tensor, scales: Tensor, quats: Tensor, opacities: Tensor, colors: Tensor):
        g = Gaussians(means, scales.exp(), quats / quats.norm(dim=-1, keepdim=True), opacities.sigmoid(),
                      colors.sigmoid())
        out = rasterize(g, camera, background, config=config)
        return out.rgb, out.depth, out.alpha

    assert torch.autograd.gradcheck(render, (raw_means, raw_scales, raw_quats, raw_opacities, raw_colors))


@pytest.mark.parametrize("swap", [False, True])
def test_occlusion_order(swap: bool) -> None:
    """The nearer of two overlapping splats dominates the centre pixel; swapping depths swaps the colour."""
    camera = Camera(Camera.intrinsics(60, 15, 15), torch.eye(4, dtype=torch.float64), 15, 15)
    z_red, z_blue = (2.0, 1.0) if swap else (1.0, 2.0)
    g = Gaussians(
        means=torch.tensor([[[0.0, 0.0, z_red], [0.0, 0.0, z_blue]]], dtype=torch.float64),
        scales=torch.full((1, 2, 3), 0.1, dtype=torch.float64),
        quats=torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(1, 2, 4),
        opacities=torch.full((1, 2), 0.95, dtype=torch.float64),
        colors=torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64),
    )
    centre = rasterize(g, camera, config=TORCH).rgb[0, 0, 7, 7]
    near, far = (2, 0) if swap else (0, 2)
    # The centre pixel sits on both centres: the near splat weighs 0.95, the far one 0.05 * 0.95.
    assert centre[near].item() == pytest.approx(0.95)
    assert centre[far].item() == pytest.approx(0.05 * 0.95)


def test_depth_is_near_splat_depth_where_opaque() -> None:
    """Where the near splat saturates alpha and compositing stops, depth is exactly the near splat's z."""
    camera = Camera(Camera.intrinsics(60, 15, 15), torch.eye(4, dtype=torch.float64), 15, 15)
    g = Gaussians(
        means=torch.tensor([[[0.0, 0.0, 2.0], [0.0, 0.0, 1.25]]], dtype=torch.float64),
        scales=torch.full((1, 2, 3), 0.1, dtype=torch.float64),
        quats=torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(1, 2, 4),
        opacities=torch.ones(1, 2, dtype=torch.float64),
        colors=torch.tensor([[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]], dtype=torch.float64),
    )
    # After the near splat (alpha 0.99) transmittance is 0.01; the far one would take it to 1e-4 < 1e-3.
    config = RenderConfig(min_transmittance=1e-3, alpha_max=0.99, backend="torch")
    out = rasterize(g, camera, config=config)
    assert out.depth[0, 0, 7, 7].item() == pytest.approx(1.25, rel=1e-12)
    assert out.alpha[0, 0, 7, 7].item() == pytest.approx(0.99)
    assert out.rgb[0, 0, 7, 7].tolist() == pytest.approx([0.99, 0.0, 0.0])
    assert_outputs_close(out, rasterize_reference(g, camera, config=config), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("min_transmittance", [1e-4, 0.05])
def test_early_stop_matches_reference(min_transmittance: float) -> None:
    """Many opaque splats stacked along the view: the early stop leaves what the reference leaves."""
    camera = Camera(Camera.intrinsics(60, 12, 10), torch.eye(4, dtype=torch.float64), 12, 10)
    gen = torch.Generator().manual_seed(6)
    N = 60
    g = random_gaussians(1, N, seed=6)
    g.means = torch.cat([0.05 * torch.randn(1, N, 2, generator=gen, dtype=torch.float64),
                         torch.linspace(1.0, 3.0, N, dtype=torch.float64).expand(1, N)[..., None]], dim=-1)
    g.scales = torch.full_like(g.scales, 0.4)
    g.opacities = torch.empty(1, N, dtype=torch.float64).uniform_(0.6, 0.95, generator=gen)
    config = RenderConfig(tile_size=4, depth_chunk=4, min_transmittance=min_transmittance, backend="torch")
    out = rasterize(g, camera, config=config)
    assert_outputs_close(out, rasterize_reference(g, camera, config=config), rtol=1e-9, atol=1e-11)
    assert (1 - out.alpha >= min_transmittance * (1 - 1e-9)).all()
    unstopped = rasterize(g, camera, config=RenderConfig(tile_size=4, depth_chunk=4, min_transmittance=0.0))
    assert (unstopped.alpha - out.alpha).max() > 0, "the stop must have cut something"


@pytest.mark.parametrize("kind", ["empty", "culled"])
@pytest.mark.parametrize("full_image", [False, True])
@pytest.mark.parametrize("render", [rasterize, rasterize_reference])
def test_nothing_visible_gives_background(kind: str, full_image: bool, render) -> None:
    """With no splat in view (N = 0, or all behind the camera), rgb is exactly the background, alpha and depth 0."""
    camera = Camera(Camera.intrinsics(60, 9, 7), torch.eye(4, dtype=torch.float64), 9, 7)
    g = random_gaussians(2, 0 if kind == "empty" else 5, seed=0)
    g.means = g.means * 0.1 + torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)  # behind the camera
    gen = torch.Generator().manual_seed(1)
    shape = (2, 1, 7, 9, 3) if full_image else (3,)
    background = torch.rand(shape, generator=gen, dtype=torch.float64)
    out = render(g, camera, background, config=TORCH)
    assert torch.equal(out.rgb, background.expand(2, 1, 7, 9, 3))
    assert torch.equal(out.alpha, torch.zeros(2, 1, 7, 9, dtype=torch.float64))
    assert torch.equal(out.depth, torch.zeros(2, 1, 7, 9, dtype=torch.float64))


@pytest.mark.parametrize("full_image", [False, True])
def test_background_is_composited_under_splats(full_image: bool) -> None:
    """rgb over a background equals rgb over black plus (1 - alpha) times the background."""
    camera = ring_cameras(2, 13, 11)
    g = random_gaussians(2, 30, seed=8)
    gen = torch.Generator().manual_seed(2)
    background = torch.rand((2, 2, 11, 13, 3) if full_image else (3,), generator=gen, dtype=torch.float64)
    black = rasterize(g, camera, config=TORCH)
    out = rasterize(g, camera, background, config=TORCH)
    torch.testing.assert_close(out.rgb, black.rgb + (1 - black.alpha[..., None]) * background)
    torch.testing.assert_close(out.rgb, rasterize_reference(g, camera, background).rgb, rtol=1e-9, atol=1e-11)


def test_bad_inputs_raise() -> None:
    """Wrong background shape, dtype or device, a camera elsewhere and mixed dtypes raise a ValueError."""
    camera = ring_cameras(1, 8, 6)
    g = random_gaussians(1, 4, seed=0)
    for render in (rasterize, rasterize_reference):
        with pytest.raises(ValueError, match="background must be"):
            render(g, camera, torch.zeros(4, dtype=torch.float64))
        with pytest.raises(ValueError, match="background must be"):
            render(g, camera, torch.zeros(6, 8, 3, dtype=torch.float64))
        with pytest.raises(ValueError, match="background is torch.float32"):
            render(g, camera, torch.zeros(3))
        with pytest.raises(ValueError, match="background is .* on meta"):
            render(g, camera, torch.zeros(3, dtype=torch.float64, device="meta"))
        with pytest.raises(ValueError, match="camera is on meta"):
            render(g, camera.to("meta"))
        mixed = random_gaussians(1, 4, seed=0)
        mixed.colors = mixed.colors.float()  # fields can be reassigned after validation
        with pytest.raises(ValueError, match="share one dtype"):
            render(mixed, camera)
    with pytest.raises(ValueError, match="needs CUDA"):
        rasterize(g, camera, config=RenderConfig(backend="gsplat"))


def test_camera_dtype_follows_gaussians() -> None:
    """A float64 camera renders float32 Gaussians in float32; auto picks the torch path on CPU."""
    camera = ring_cameras(1, 8, 6)
    g = random_gaussians(1, 10, seed=0, dtype=torch.float32)
    auto = rasterize(g, camera)
    assert auto.rgb.dtype == torch.float32
    assert_outputs_close(auto, rasterize(g, camera, config=TORCH), rtol=0, atol=0)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"tile_size": 0}, "tile_size and depth_chunk"),
        ({"depth_chunk": 0}, "tile_size and depth_chunk"),
        ({"min_transmittance": 1.0}, "min_transmittance"),
        ({"min_transmittance": -0.1}, "min_transmittance"),
        ({"eps2d": -1.0}, "eps2d"),
        ({"near": 0.0}, "near > 0"),
        ({"alpha_min": 0.5, "alpha_max": 0.4}, "alpha_min < alpha_max"),
        ({"alpha_max": 1.0}, "alpha_max < 1"),
        ({"backend": "cuda"}, "backend must be one of"),
    ],
)
def test_render_config_validation(kwargs: dict, match: str) -> None:
    """Out-of-range options are refused with a message naming the option."""
    with pytest.raises(ValueError, match=match):
        RenderConfig(**kwargs)


@pytest.mark.cuda
@pytest.mark.skipif(
    not torch.cuda.is_available() or importlib.util.find_spec("gsplat") is None, reason="needs CUDA and gsplat"
)
def test_gsplat_matches_torch_on_cuda() -> None:
    """gsplat's CUDA path and the torch path agree on a scene whose alphas stay under both alpha caps."""
    camera = ring_cameras(2, 37, 29).to("cuda")
    g = random_gaussians(2, 200, seed=9, dtype=torch.float32).to("cuda")
    g.opacities = g.opacities.clamp(max=0.9)  # gsplat caps alpha at 0.999, the default config at 0.99
    out_gsplat, grads_gsplat = loss_and_grads(rasterize, g, camera, RenderConfig(backend="gsplat"))
    out_torch, grads_torch = loss_and_grads(rasterize, g, camera, TORCH)
    torch.testing.assert_close(out_gsplat.rgb, out_torch.rgb, rtol=0, atol=1e-3)
    torch.testing.assert_close(out_gsplat.alpha, out_torch.alpha, rtol=0, atol=1e-3)
    solid = out_torch.alpha > 0.1
    torch.testing.assert_close(out_gsplat.depth[solid], out_torch.depth[solid], rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(grads_gsplat[4], grads_torch[4], rtol=1e-2, atol=1e-3)  # d/dcolors
