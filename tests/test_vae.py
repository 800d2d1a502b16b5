"""Tests for gwm_gym.models.vae and gwm_gym.models.chamfer: the Gaussian VAE, its loss and the Chamfer distance."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from gwm_gym.camera import Camera
from gwm_gym.metrics import psnr
from gwm_gym.models.chamfer import chamfer_distance
from gwm_gym.models.vae import (
    GaussianVAE,
    GaussianVAEConfig,
    VAELossConfig,
    fourier_embedding,
    vae_loss,
    valid_mask,
)
from gwm_gym.render import RenderConfig, rasterize
from gwm_gym.splats import Gaussians

TINY = GaussianVAEConfig(num_tokens=8, gaussians_per_token=32, latent_dim=8, width=64, heads=4, encoder_layers=1,
                         decoder_layers=2, scale_min=0.005, scale_max=0.08)
TORCH_RENDER = RenderConfig(backend="torch")


def toy_scene(gen: torch.Generator, n: int = 256) -> Gaussians:
    """One scene: a grey floor patch (half the splats) and a box of one random colour at a random place."""
    n_floor = n // 2
    floor = torch.rand(n_floor, 3, generator=gen) * torch.tensor([0.6, 0.6, 0.0]) - torch.tensor([0.3, 0.3, 0.0])
    centre = torch.rand(3, generator=gen) * torch.tensor([0.3, 0.3, 0.0]) + torch.tensor([-0.15, -0.15, 0.08])
    box = centre + (torch.rand(n - n_floor, 3, generator=gen) - 0.5) * 0.16
    colors = torch.cat([torch.full((n_floor, 3), 0.5), torch.rand(3, generator=gen).expand(n - n_floor, 3)])
    return Gaussians(
        means=torch.cat([floor, box])[None],
        scales=torch.full((1, n, 3), 0.03),
        quats=torch.tensor([1.0, 0, 0, 0]).expand(1, n, 4).contiguous(),
        opacities=torch.full((1, n), 0.9),
        colors=colors[None],
    )


def toy_scenes(num_scenes: int, n: int = 256, seed: int = 0) -> Gaussians:
    """``num_scenes`` independent toy scenes in one batch."""
    gen = torch.Generator().manual_seed(seed)
    return Gaussians.cat([toy_scene(gen, n) for _ in range(num_scenes)], dim=0)


def capture_cameras(size: int = 16) -> Camera:
    """Two views of the toy scenes, as the capture pipeline has (a front and a side camera)."""
    views = [Camera.look_at([0.0, -0.9, 0.7], [0, 0, 0.05], 60, size, size),
             Camera.look_at([0.8, 0.3, 0.6], [0, 0, 0.05], 60, size, size)]
    return Camera(torch.cat([v.K for v in views]), torch.cat([v.world_to_cam for v in views]), size, size).to(
        dtype=torch.float32
    )


def reference_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance by brute force over every pair, in float64."""
    a_to_b = [min(np.linalg.norm(p - q) for q in b) for p in a]
    b_to_a = [min(np.linalg.norm(q - p) for p in a) for q in b]
    return 0.5 * (float(np.mean(a_to_b)) + float(np.mean(b_to_a)))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_tokens": 0}, "num_tokens"),
        ({"width": 30, "heads": 4}, "multiple of heads"),
        ({"scale_min": 0.1, "scale_max": 0.05}, "scale_min < scale_max"),
        ({"fourier_frequencies": -1}, "fourier_frequencies"),
        ({"mlp_ratio": 0}, "mlp_ratio"),
    ],
)
def test_config_rejects_bad_values(kwargs: dict, message: str) -> None:
    """Each invalid GaussianVAEConfig raises a ValueError that names the problem."""
    with pytest.raises(ValueError, match=message):
        GaussianVAEConfig(**kwargs)


def test_loss_config_rejects_negative_weights() -> None:
    """Loss weights must be >= 0; a zero KL weight is allowed."""
    VAELossConfig(kl_weight=0.0)
    with pytest.raises(ValueError, match="depth_weight"):
        VAELossConfig(depth_weight=-1.0)


def test_fourier_embedding_layout() -> None:
    """The position embedding is xyz, then sin and cos of 2^j pi xyz."""
    xyz = torch.tensor([[0.25, -0.5, 1.0]])
    emb = fourier_embedding(xyz, 2)
    angles = torch.pi * torch.tensor([[0.25, 0.5, -0.5, -1.0, 1.0, 2.0]])
    torch.testing.assert_close(emb, torch.cat([xyz, angles.sin(), angles.cos()], dim=-1))


@pytest.mark.parametrize("M, k, C", [(4, 8, 3), (8, 32, 8), (16, 4, 16)])
def test_shapes_of_encoding_and_decoding(M: int, k: int, C: int) -> None:
    """N Gaussians encode to [B, M, C] tokens at M anchors and decode to M k Gaussians per scene."""
    vae = GaussianVAE(GaussianVAEConfig(num_tokens=M, gaussians_per_token=k, latent_dim=C, width=32, heads=2))
    scenes = toy_scenes(2, n=100)
    enc = vae.encode(scenes)
    assert enc.mean.shape == enc.logvar.shape == enc.latents.shape == (2, M, C)
    assert enc.anchors.shape == (2, M, 3)
    torch.testing.assert_close(enc.latents, enc.mean)  # no generator: the posterior mean
    sampled = vae.encode(scenes, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(sampled.latents, sampled.mean)
    decoded = vae.decode(enc.latents)
    assert (decoded.batch_size, decoded.num_splats) == (2, M * k)


def test_decoded_attributes_stay_bounded_for_extreme_latents() -> None:
    """Whatever the latents, scales stay in [scale_min, scale_max], opacities and colours in [0, 1], and
    quaternions have unit norm (the Gaussians container validates them too)."""
    vae = GaussianVAE(TINY)
    latents = 1e3 * torch.randn(3, TINY.num_tokens, TINY.latent_dim, generator=torch.Generator().manual_seed(0))
    g = vae.decode(latents)
    assert g.scales.min() >= TINY.scale_min * (1 - 1e-5) and g.scales.max() <= TINY.scale_max * (1 + 1e-5)
    assert 0 <= g.opacities.min() and g.opacities.max() <= 1 and 0 <= g.colors.min() and g.colors.max() <= 1
    torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(3, g.num_splats))


def test_anchors_are_a_farthest_point_sample_of_the_valid_centres() -> None:
    """Default anchors are M distinct centres of the scene, spread out, never a masked Gaussian."""
    vae = GaussianVAE(TINY)
    scenes = toy_scenes(2, n=64)
    mask = torch.rand(2, 64, generator=torch.Generator().manual_seed(1)) > 0.3
    mask[:, 0] = False  # the first Gaussian is masked: the sample must start elsewhere
    anchors = vae.anchors(scenes, mask)
    for b in range(2):
        dist = (anchors[b][:, None] - scenes.means[b][None]).norm(dim=-1)  # [M, N]
        hit = dist.argmin(dim=1)
        assert (dist.min(dim=1).values < 1e-6).all() and mask[b, hit].all() and hit.unique().numel() == TINY.num_tokens


def test_encoder_output_does_not_depend_on_the_order_of_the_gaussians() -> None:
    """For fixed anchors the encoding is a function of the set of Gaussians, not of their order."""
    torch.manual_seed(0)
    vae = GaussianVAE(TINY)
    scenes = toy_scenes(2)
    anchors = vae.anchors(scenes)
    perm = torch.randperm(scenes.num_splats, generator=torch.Generator().manual_seed(3))
    shuffled = scenes.select(perm.expand(2, -1))
    torch.testing.assert_close(vae.encode(shuffled, anchors=anchors).mean, vae.encode(scenes, anchors=anchors).mean,
                               atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("explicit_mask", [False, True])
def test_padding_gaussians_are_ignored(explicit_mask: bool) -> None:
    """Transparent padding (as reconstruction appends) or masked-out Gaussians change neither the anchors nor the
    encoding, even when they sit far away with other colours."""
    vae = GaussianVAE(TINY)
    scenes = toy_scenes(2, n=128)
    pad = toy_scenes(2, n=32, seed=9)
    pad = Gaussians(pad.means + 5.0, pad.scales, pad.quats, torch.zeros_like(pad.opacities), 1 - pad.colors)
    if explicit_mask:  # opaque junk, excluded by the mask instead of by its opacity
        pad = Gaussians(pad.means, pad.scales, pad.quats, torch.full_like(pad.opacities, 0.9), pad.colors)
    padded = Gaussians.cat([scenes, pad], dim=1)
    mask = torch.cat([torch.ones(2, 128, dtype=torch.bool), torch.zeros(2, 32, dtype=torch.bool)], dim=1)
    enc = vae.encode(padded, mask=mask if explicit_mask else None)
    reference = vae.encode(scenes)
    torch.testing.assert_close(enc.anchors, reference.anchors)
    torch.testing.assert_close(enc.mean, reference.mean, atol=1e-5, rtol=1e-5)


def test_too_few_valid_gaussians_are_refused() -> None:
    """A scene with fewer than M valid Gaussians raises a ValueError naming the counts."""
    scenes = toy_scenes(1, n=16)
    with pytest.raises(ValueError, match="at least 8"):
        valid_mask(scenes, torch.arange(16)[None] < 5, min_valid=8)
    with pytest.raises(ValueError, match="anchors"):
        GaussianVAE(TINY).encode(scenes, anchors=torch.zeros(1, 3, 3))


@pytest.mark.parametrize("P, Q, masked", list(itertools.product([1, 7], [5, 12], [False, True])))
def test_chamfer_matches_brute_force(P: int, Q: int, masked: bool) -> None:
    """The batched Chamfer distance equals an all-pairs loop over the valid points."""
    gen = torch.Generator().manual_seed(P * 100 + Q)
    a = torch.randn(3, P, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(3, Q, 3, generator=gen, dtype=torch.float64)
    b_mask = (torch.arange(Q) < Q - 2).expand(3, Q) if masked else None
    got = chamfer_distance(a, b, target_mask=b_mask)
    for s in range(3):
        kept = b[s].numpy() if b_mask is None else b[s][b_mask[s]].numpy()
        assert got[s].item() == pytest.approx(reference_chamfer(a[s].numpy(), kept), rel=1e-12)


def test_chamfer_is_exact_at_millimetres_in_float32() -> None:
    """Nearest neighbours are found from differences, so float32 clouds a millimetre apart give 1 mm, not noise."""
    a = torch.rand(1, 500, 3, generator=torch.Generator().manual_seed(0)) + 0.5
    b = a + torch.tensor([1e-3, 0.0, 0.0])
    assert chamfer_distance(a, b).item() == pytest.approx(1e-3, rel=1e-3)


def test_chamfer_gradient_matches_finite_differences() -> None:
    """The Chamfer gradient with respect to both point sets is the analytic one (checked by gradcheck)."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(2, 6, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, 9, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: chamfer_distance(x, y), (a, b))


def test_gradients_reach_every_parameter() -> None:
    """One backward pass of the full loss (Chamfer, rgb, depth, KL, sampled latents) reaches every parameter."""
    torch.manual_seed(0)
    vae = GaussianVAE(TINY)
    cfg = VAELossConfig(depth_weight=0.1, kl_weight=1e-3, render=TORCH_RENDER)
    loss = vae_loss(vae, toy_scenes(2), capture_cameras(), torch.Generator().manual_seed(0), cfg)
    loss.total.backward()
    dead = [name for name, p in vae.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead
    assert all(torch.isfinite(t) for t in (loss.chamfer, loss.render, loss.depth, loss.kl))


def test_loss_with_precomputed_target_renders_is_the_same() -> None:
    """Passing the input's renders as ``target`` gives the loss the VAE computes by rendering them itself."""
    vae = GaussianVAE(TINY)
    scenes, cams = toy_scenes(2), capture_cameras()
    cfg = VAELossConfig(render=TORCH_RENDER)
    target = rasterize(scenes, cams, None, TORCH_RENDER)
    with_target = vae_loss(vae, scenes, cams, None, cfg, target=target)
    torch.testing.assert_close(with_target.total, vae_loss(vae, scenes, cams, None, cfg).total)


@pytest.mark.slow
def test_tiny_vae_overfits_a_few_scenes() -> None:
    """A tiny VAE trained for 150 steps on 3 scenes reconstructs them: the Chamfer distance of its centres and
    the PSNR of its renders beat both an untrained model and the best constant guesses by wide margins."""
    torch.manual_seed(0)
    vae = GaussianVAE(TINY)
    scenes, cams = toy_scenes(3), capture_cameras()
    cfg = VAELossConfig(kl_weight=1e-4, render=TORCH_RENDER)
    target = rasterize(scenes, cams, None, TORCH_RENDER)
    anchors = vae.anchors(scenes)

    def evaluate() -> tuple[float, float]:
        with torch.no_grad():
            decoded = vae.decode(vae.encode(scenes, anchors=anchors).mean)
            render = rasterize(decoded, cams, None, TORCH_RENDER)
        return chamfer_distance(decoded.means, scenes.means).mean().item(), psnr(render.rgb, target.rgb).mean().item()

    untrained_chamfer, untrained_psnr = evaluate()
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(150):
        loss = vae_loss(vae, scenes, cams, gen, cfg, anchors=anchors, target=target)
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    chamfer, trained_psnr = evaluate()

    # Baselines: every centre at the scene's centroid, and every pixel at the mean colour of all renders.
    centroid_chamfer = chamfer_distance(scenes.means.mean(dim=1, keepdim=True), scenes.means).mean().item()
    mean_image = target.rgb.mean(dim=(0, 1, 2, 3), keepdim=True).expand_as(target.rgb)
    mean_psnr = psnr(mean_image, target.rgb).mean().item()
    assert centroid_chamfer > 0.08 and untrained_chamfer > 0.06  # about 9 cm and 7.5 cm
    assert mean_psnr < 14 and untrained_psnr < 18
    assert chamfer < 0.03  # a third of the centroid guess, near the splats' own 2.2 cm nearest-neighbour spacing
    assert trained_psnr > 25


def test_temporal_term_is_the_scaled_change_of_paired_means() -> None:
    """With ``pairs`` the loss adds the squared change of the paired frames' posterior means, each channel divided
    by its variance over the batch, times ``temporal_weight``; without pairs the term is 0; bad pairs are named."""
    torch.manual_seed(0)
    vae = GaussianVAE(TINY)
    scenes, cams = toy_scenes(4), capture_cameras()
    anchors = vae.anchors(scenes)
    target = rasterize(scenes, cams, None, TORCH_RENDER)
    pairs = torch.tensor([[0, 1], [2, 3]])
    plain = vae_loss(vae, scenes, cams, None, VAELossConfig(render=TORCH_RENDER), anchors=anchors, target=target)
    weighted = vae_loss(vae, scenes, cams, None, VAELossConfig(temporal_weight=2.0, render=TORCH_RENDER),
                        anchors=anchors, target=target, pairs=pairs)
    mean = vae.encode(scenes, anchors=anchors).mean.detach()
    spread = mean.reshape(-1, TINY.latent_dim).var(dim=0)
    expected = torch.stack([((mean[b] - mean[a]).square() / spread).mean() for a, b in pairs.tolist()]).mean()
    assert plain.temporal.item() == 0
    torch.testing.assert_close(weighted.temporal, expected)
    torch.testing.assert_close(weighted.total, plain.total + 2.0 * expected)
    for bad in (torch.tensor([[0, 4]]), torch.tensor([[0.0, 1.0]]), torch.tensor([0, 1]), torch.zeros(0, 2).long()):
        with pytest.raises(ValueError, match="pairs must be a non-empty integer"):
            vae_loss(vae, scenes, cams, None, VAELossConfig(render=TORCH_RENDER), anchors=anchors, pairs=bad)
    with pytest.raises(ValueError, match="temporal_weight must be >= 0"):
        VAELossConfig(temporal_weight=-1.0)


@pytest.mark.slow
def test_temporal_term_keeps_codes_still_between_frames_that_barely_differ() -> None:
    """Two frames whose box moved 1 cm, trained as a pair: with the temporal term the posterior means change far
    less between them than a VAE trained the same way without it, and both still reconstruct the frames."""
    scene = toy_scenes(1, seed=3)
    moved_means = scene.means.clone()
    moved_means[:, 128:, 0] += 0.01
    frames = Gaussians.cat([scene, Gaussians(moved_means, scene.scales, scene.quats, scene.opacities, scene.colors)],
                           dim=0)
    cams = capture_cameras()
    target = rasterize(frames, cams, None, TORCH_RENDER)
    pairs = torch.tensor([[0, 1]])

    def train(weight: float) -> tuple[float, float]:
        torch.manual_seed(0)
        vae = GaussianVAE(TINY)
        anchors = vae.anchors(frames[:1]).expand(2, -1, -1)
        cfg = VAELossConfig(temporal_weight=weight, render=TORCH_RENDER)
        opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
        gen = torch.Generator().manual_seed(1)
        for _ in range(120):
            loss = vae_loss(vae, frames, cams, gen, cfg, anchors=anchors, target=target, pairs=pairs)
            opt.zero_grad()
            loss.total.backward()
            opt.step()
        with torch.no_grad():
            mean = vae.encode(frames, anchors=anchors).mean
            render = rasterize(vae.decode(mean), cams, None, TORCH_RENDER)
        change = ((mean[1] - mean[0]).square().mean() / mean.reshape(-1, TINY.latent_dim).var(dim=0).mean()).item()
        return change, psnr(render.rgb, target.rgb).min().item()

    free_change, free_psnr = train(0.0)
    still_change, still_psnr = train(1.0)
    assert still_change < 0.1 * free_change
    assert free_psnr > 22 and still_psnr > 22


def test_foreground_weight_weighs_the_pixels_that_are_not_the_background() -> None:
    """With ``foreground_weight`` w the rgb term is the mean error over pixels weighted 1 + w where the target
    differs from the background (by more than the moved threshold), 1 elsewhere; 0 leaves it the plain mean."""
    torch.manual_seed(0)
    vae = GaussianVAE(TINY)
    scenes, cams = toy_scenes(2), capture_cameras()
    background = torch.full((3,), 0.5)
    target = rasterize(scenes, cams, background, TORCH_RENDER)
    plain = vae_loss(vae, scenes, cams, None, VAELossConfig(render=TORCH_RENDER), background=background, target=target)
    weighted = vae_loss(vae, scenes, cams, None, VAELossConfig(foreground_weight=4.0, render=TORCH_RENDER),
                        background=background, target=target)
    error = (plain.prediction.rgb - target.rgb).abs().detach()
    weight = 1 + 4.0 * ((target.rgb - background).abs().amax(dim=-1) > 0.1).float()
    assert 0 < (weight > 1).float().mean() < 1  # some pixels show the scene, some the background
    torch.testing.assert_close(plain.render, error.mean())
    torch.testing.assert_close(weighted.render, (error * weight[..., None]).sum() / (3 * weight.sum()))
    assert weighted.render > plain.render  # the toy VAE errs most where the scene is
