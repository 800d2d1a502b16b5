"""Tests for gwm_gym.models.edm: preconditioning, the training loss, the Karras schedule, samplers, normalisation."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn

from gwm_gym.config_json import with_given
from gwm_gym.models.edm import (
    Denoiser,
    EDMConfig,
    LatentNormalizer,
    edm_loss,
    karras_sigmas,
    preconditioning,
    sample,
)

SIGMA_DATA = 0.5


class TinyNet(nn.Module):
    """A non-trivial network F(x, c_noise) for the preconditioning tests."""

    def __init__(self, dim: int = 3) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim + 1, 16), nn.Tanh(), nn.Linear(16, dim))

    def forward(self, x: Tensor, c_noise: Tensor) -> Tensor:
        return self.mlp(torch.cat([x, c_noise[:, None].expand(-1, 1)], dim=-1))


class ZeroNet(nn.Module):
    """F = 0, recording the noise levels it is called at (sigma = exp(4 c_noise))."""

    def __init__(self) -> None:
        super().__init__()
        self.log_sigmas: list[Tensor] = []

    def forward(self, x: Tensor, c_noise: Tensor) -> Tensor:
        self.log_sigmas.append(4 * c_noise)
        return torch.zeros_like(x)


def gaussian_denoiser(mean: Tensor, std: Tensor):
    """The exact denoiser E[x0 | x0 + sigma n = x] of data x0 ~ N(mean, diag(std^2)): a shrink toward the mean."""

    def denoise(x: Tensor, sigma: Tensor) -> Tensor:
        s2, sig2 = std**2, sigma[:, None] ** 2
        return (s2 * x + sig2 * mean) / (s2 + sig2)

    return denoise


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"sigma_data": 0.0}, "sigma_data"),
        ({"p_std": -1.0}, "p_std"),
        ({"sigma_min": 0.0}, "sigma_min"),
        ({"sigma_min": 6.0, "sigma_max": 5.0}, "sigma_min < sigma_max"),
        ({"rho": 0.0}, "rho"),
        ({"num_steps": 0}, "num_steps"),
        ({"sampler": "ddim"}, "euler"),
        ({"precision": "float16"}, "precision must be one of"),
    ],
)
def test_config_rejects_bad_values(kwargs: dict, message: str) -> None:
    """Each invalid EDMConfig field raises a ValueError that names it (or the allowed values)."""
    with pytest.raises(ValueError, match=message):
        EDMConfig(**kwargs)


def test_config_defaults_are_the_papers() -> None:
    """The defaults are the GWM appendix's training values and DIAMOND's 3-step Euler sampler."""
    cfg = EDMConfig()
    assert (cfg.sigma_data, cfg.p_mean, cfg.p_std) == (0.5, -0.4, 1.2)
    assert (cfg.sigma_min, cfg.sigma_max, cfg.rho, cfg.num_steps, cfg.sampler) == (0.002, 5.0, 7.0, 3, "euler")


@pytest.mark.parametrize("sigma", [1e-3, 0.1, 0.5, 2.0, 80.0])
def test_preconditioning_gives_unit_variance_input_and_target(sigma: float) -> None:
    """For data of std sigma_data, c_in scales the noisy input and the network target to unit variance."""
    gen = torch.Generator().manual_seed(0)
    x0 = SIGMA_DATA * torch.randn(200_000, generator=gen, dtype=torch.float64)
    noisy = x0 + sigma * torch.randn(200_000, generator=gen, dtype=torch.float64)
    c_skip, c_out, c_in, c_noise = preconditioning(torch.tensor(sigma, dtype=torch.float64), SIGMA_DATA)
    target = (x0 - c_skip * noisy) / c_out
    assert (c_in * noisy).std().item() == pytest.approx(1.0, rel=0.01)
    assert target.std().item() == pytest.approx(1.0, rel=0.01)
    assert c_noise.item() == pytest.approx(math.log(sigma) / 4)


def test_preconditioning_rejects_nonpositive_sigma() -> None:
    """A zero noise level is refused instead of producing log(0)."""
    with pytest.raises(ValueError, match="sigma must be > 0"):
        preconditioning(torch.tensor([0.1, 0.0]), SIGMA_DATA)


@pytest.mark.parametrize("sigma", [1e-4, 1e-6])
def test_denoiser_returns_its_input_as_sigma_goes_to_zero(sigma: float) -> None:
    """D(x; sigma) -> x as sigma -> 0 whatever the network: c_skip -> 1 and c_out -> 0 like sigma."""
    torch.manual_seed(0)
    denoiser = Denoiser(TinyNet(), SIGMA_DATA).double()
    x = torch.randn(8, 3, dtype=torch.float64)
    out = denoiser(x, torch.full((8,), sigma, dtype=torch.float64))
    assert (out - x).abs().max().item() < 3 * sigma


def test_denoiser_with_zero_network_is_the_optimal_denoiser_of_its_data_scale() -> None:
    """With F = 0 the denoiser is sigma_data^2 / (sigma^2 + sigma_data^2) x, exact for N(0, sigma_data^2) data."""
    zero = Denoiser(ZeroNet(), SIGMA_DATA)
    x, sigma = torch.randn(5, 4), torch.tensor([0.01, 0.1, 0.5, 2.0, 10.0])
    expected = gaussian_denoiser(torch.zeros(4), torch.full((4,), SIGMA_DATA))(x, sigma)
    torch.testing.assert_close(zero(x, sigma), expected)


def test_edm_loss_is_the_lambda_weighted_denoising_error() -> None:
    """edm_loss equals mean of lambda(sigma) |D(x0 + sigma n) - x0|^2 with lambda = 1 / c_out^2, same draws."""
    torch.manual_seed(0)
    denoiser = Denoiser(TinyNet(), SIGMA_DATA).double()
    cfg = EDMConfig()
    x0 = SIGMA_DATA * torch.randn(64, 3, dtype=torch.float64)
    loss = edm_loss(denoiser, x0, torch.Generator().manual_seed(7), cfg)

    gen = torch.Generator().manual_seed(7)
    sigma = (cfg.p_mean + cfg.p_std * torch.randn(64, generator=gen, dtype=torch.float64)).exp()
    noise = torch.randn(64, 3, generator=gen, dtype=torch.float64)
    weight = (sigma**2 + SIGMA_DATA**2) / (sigma * SIGMA_DATA) ** 2
    error = (denoiser(x0 + sigma[:, None] * noise, sigma) - x0).square()
    torch.testing.assert_close(loss, (weight[:, None] * error).mean())


def test_edm_loss_draws_log_sigma_from_the_training_distribution() -> None:
    """The noise levels seen by the network follow log sigma ~ N(P_mean, P_std^2)."""
    spy = ZeroNet()
    edm_loss(Denoiser(spy, SIGMA_DATA), torch.zeros(100_000, 1, dtype=torch.float64), torch.Generator().manual_seed(0),
             EDMConfig())
    (log_sigma,) = spy.log_sigmas
    assert log_sigma.mean().item() == pytest.approx(-0.4, abs=0.02)
    assert log_sigma.std().item() == pytest.approx(1.2, rel=0.02)


def test_edm_loss_rejects_a_sigma_data_mismatch() -> None:
    """A config whose sigma_data differs from the denoiser's would train a mis-preconditioned network."""
    with pytest.raises(ValueError, match="sigma_data"):
        edm_loss(Denoiser(TinyNet(), 0.5), torch.zeros(2, 3), torch.Generator(), EDMConfig(sigma_data=1.0))


@pytest.mark.parametrize("num_steps", [1, 3, 18])
def test_karras_sigmas_follow_the_schedule(num_steps: int) -> None:
    """The schedule runs from sigma_max to sigma_min, strictly decreasing, with a final 0 (Karras eq. 5)."""
    sigmas = karras_sigmas(num_steps, 0.002, 5.0, rho=7.0)
    assert sigmas.shape == (num_steps + 1,)
    assert sigmas[0].item() == pytest.approx(5.0)
    assert sigmas[-1].item() == 0.0
    assert (sigmas[1:] < sigmas[:-1]).all()
    if num_steps > 1:
        assert sigmas[-2].item() == pytest.approx(0.002)
    if num_steps == 3:  # the middle level is the rho-mean of the ends
        assert sigmas[1].item() == pytest.approx(((5.0 ** (1 / 7) + 0.002 ** (1 / 7)) / 2) ** 7, rel=1e-5)


@pytest.mark.parametrize("sampler, num_steps", [("euler", 256), ("heun", 32)])
def test_sampler_with_the_exact_denoiser_recovers_a_gaussian(sampler: str, num_steps: int) -> None:
    """Solving the probability-flow ODE with the exact denoiser of N(mu, s^2) yields samples of N(mu, s^2)."""
    mean = torch.tensor([-1.0, 0.0, 0.3, 2.0], dtype=torch.float64)
    std = torch.tensor([0.1, 0.5, 1.0, 2.0], dtype=torch.float64)
    cfg = EDMConfig(sigma_max=80.0, num_steps=num_steps, sampler=sampler)
    x = sample(gaussian_denoiser(mean, std), (20_000, 4), cfg, torch.Generator().manual_seed(0), dtype=torch.float64)
    # sigma_max = 80 makes the mismatch of the N(0, sigma_max^2) start with N(mu, s^2 + sigma_max^2) negligible.
    torch.testing.assert_close(x.mean(0), mean, atol=0.04 * std.max().item(), rtol=0)
    torch.testing.assert_close(x.std(0), std, rtol=0.035, atol=0)


@pytest.mark.parametrize("sampler", ["euler", "heun"])
def test_default_schedule_matches_the_exact_discrete_solution(sampler: str) -> None:
    """With the default 3 steps from sigma_max = 5, the sample's moments equal the sampler's own affine maths.

    For the Gaussian denoiser every step maps x - mu linearly, so x_0 - mu = G (x_start - mu) with the product
    G of the step factors, and x_start ~ N(0, sigma_max^2): this pins the starting-noise scale and each update.
    """
    mu, s = 0.7, 0.5
    cfg = EDMConfig(sampler=sampler)
    x = sample(gaussian_denoiser(torch.tensor([mu]), torch.tensor([s])), (200_000, 1), cfg,
               torch.Generator().manual_seed(1), dtype=torch.float64)

    def factor(sigma: float, sigma_next: float) -> float:
        """(x_next - mu) / (x - mu) for one Euler step."""
        return 1 + (sigma_next - sigma) * (sigma**2 / (s**2 + sigma**2)) / sigma

    sigmas = karras_sigmas(3, cfg.sigma_min, cfg.sigma_max, cfg.rho).double().tolist()
    G = 1.0
    for sigma, sigma_next in zip(sigmas[:-1], sigmas[1:]):
        euler = factor(sigma, sigma_next)
        if sampler == "heun" and sigma_next > 0:
            slope, slope_next = (1 - euler) / (sigma - sigma_next), (1 - factor(sigma_next, 0.0)) / sigma_next
            euler = 1 - (sigma - sigma_next) * (slope + slope_next * euler) / 2
        G *= euler
    assert x.mean().item() == pytest.approx(mu * (1 - G), abs=0.03)
    assert x.std().item() == pytest.approx(cfg.sigma_max * abs(G), rel=0.01)


@pytest.mark.parametrize("sampler, calls", [("euler", 3), ("heun", 5)])
def test_sampler_calls_the_denoiser_once_per_euler_step(sampler: str, calls: int) -> None:
    """Euler costs one denoiser call a step; Heun two, except on the last step to sigma = 0."""
    sigmas_seen: list[float] = []
    callbacks: list[tuple[int, float]] = []

    def denoise(x: Tensor, sigma: Tensor) -> Tensor:
        sigmas_seen.append(sigma[0].item())
        return torch.zeros_like(x)

    cfg = EDMConfig(sampler=sampler)
    sample(denoise, (2, 3), cfg, torch.Generator(), callback=lambda i, sigma, x: callbacks.append((i, sigma)))
    assert len(sigmas_seen) == calls
    expected = karras_sigmas(3, cfg.sigma_min, cfg.sigma_max, cfg.rho)[:-1].tolist()
    assert [i for i, _ in callbacks] == [0, 1, 2]
    assert [sigma for _, sigma in callbacks] == pytest.approx(expected)


def test_sampler_is_deterministic_for_a_generator_state() -> None:
    """The same generator seed gives the same sample, another seed another one."""
    denoise = gaussian_denoiser(torch.zeros(3), torch.ones(3))

    def run(seed: int) -> Tensor:
        return sample(denoise, (4, 3), EDMConfig(), torch.Generator().manual_seed(seed))

    torch.testing.assert_close(run(3), run(3), rtol=0, atol=0)
    assert not torch.allclose(run(3), run(4))


def test_sampler_passes_conditioning_through() -> None:
    """Keyword conditioning reaches the denoiser unchanged on every call."""
    seen = []

    def denoise(x: Tensor, sigma: Tensor, context: Tensor) -> Tensor:
        seen.append(context)
        return context.expand_as(x)

    context = torch.full((2, 1), 0.25)
    out = sample(denoise, (2, 5), EDMConfig(), torch.Generator(), context=context)
    assert all(c is context for c in seen)
    torch.testing.assert_close(out, torch.full((2, 5), 0.25))  # the last Euler step returns D exactly


def test_latent_normalizer_fits_inverts_and_travels_in_the_state_dict() -> None:
    """fit gives each channel mean 0 and std sigma_data, denormalize inverts, and the stats are saved buffers."""
    gen = torch.Generator().manual_seed(0)
    scale, offset = torch.tensor([0.1, 1.0, 3.0, 10.0]), torch.tensor([5.0, -1, 0, 2])
    latents = torch.randn(50, 16, 4, generator=gen) * scale + offset
    norm = LatentNormalizer(4, sigma_data=SIGMA_DATA).fit(latents)
    z = norm.normalize(latents)
    torch.testing.assert_close(z.mean(dim=(0, 1)), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.std(dim=(0, 1)), torch.full((4,), SIGMA_DATA), atol=1e-4, rtol=0)
    torch.testing.assert_close(norm.denormalize(z), latents, atol=1e-5, rtol=1e-5)

    restored = LatentNormalizer(4, sigma_data=SIGMA_DATA)
    restored.load_state_dict(norm.state_dict())
    torch.testing.assert_close(restored.normalize(latents), z)


def test_latent_normalizer_rejects_a_channel_mismatch() -> None:
    """Fitting statistics of latents with another channel count is refused."""
    with pytest.raises(ValueError, match="C=4"):
        LatentNormalizer(4).fit(torch.zeros(10, 3))


def test_with_given_replaces_only_the_fields_given_a_value() -> None:
    """``with_given`` keeps a config whose options are all unset, and replaces (and validates) the ones set."""
    config = EDMConfig()
    assert with_given(config, num_steps=None, precision=None) is config
    assert with_given(config, num_steps=1, precision=None) == EDMConfig(num_steps=1)
    with pytest.raises(ValueError, match="precision must be one of"):
        with_given(config, precision="float16")
