"""EDM diffusion (Karras et al. 2022): preconditioning, the training loss, the Karras schedule and samplers.

Dimensions: B batch; the data ``x`` is any ``[B, ...]`` tensor (``[B, M, C]`` latent tokens in this package).
Noise levels ``sigma`` are standard deviations in the units of the (normalised) data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor, nn

from gwm_gym.models.noise import Generators, normal

SAMPLERS = ("euler", "heun")
PRECISIONS = ("float32", "bfloat16")

DenoiserFn = Callable[..., Tensor]  # (x [B, ...], sigma [B], **cond) -> denoised x [B, ...]
Callback = Callable[[int, float, Tensor], None]  # (step, sigma of the step, x after the step)


@dataclass(frozen=True)
class EDMConfig:
    """Training noise distribution and sampler settings (GWM appendix; the sampler as in DIAMOND).

    Attributes:
        sigma_data: standard deviation of the data, > 0.
        p_mean: mean of log sigma during training.
        p_std: standard deviation of log sigma during training, > 0.
        sigma_min: last nonzero noise level of the sampling schedule, > 0.
        sigma_max: first noise level of the sampling schedule, > sigma_min.
        rho: curvature of the Karras schedule, > 0.
        num_steps: sampler steps, >= 1 (Euler calls the denoiser once a step, Heun twice except the last).
        sampler: ``"euler"`` or ``"heun"``.
        precision: the arithmetic of the sampler's network calls: ``"float32"``, or ``"bfloat16"`` (under
            ``torch.autocast``; the sample itself stays float32), which CPUs with bfloat16 matrix units and GPUs
            run faster.
    """

    sigma_data: float = 0.5
    p_mean: float = -0.4
    p_std: float = 1.2
    sigma_min: float = 0.002
    sigma_max: float = 5.0
    rho: float = 7.0
    num_steps: int = 3
    sampler: Literal["euler", "heun"] = "euler"
    precision: Literal["float32", "bfloat16"] = "float32"

    def __post_init__(self) -> None:
        if self.sigma_data <= 0:
            raise ValueError(f"sigma_data must be > 0, got {self.sigma_data}")
        if self.p_std <= 0:
            raise ValueError(f"p_std must be > 0, got {self.p_std}")
        if not 0 < self.sigma_min < self.sigma_max:
            raise ValueError(f"need 0 < sigma_min < sigma_max, got {self.sigma_min} and {self.sigma_max}")
        if self.rho <= 0:
            raise ValueError(f"rho must be > 0, got {self.rho}")
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")


def preconditioning(sigma: Tensor, sigma_data: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """EDM preconditioning (Karras et al. 2022, Table 1) for noise levels ``sigma``.

    Args:
        sigma: ``[...]`` noise levels, > 0.
        sigma_data: standard deviation of the data.

    Returns:
        ``(c_skip, c_out, c_in, c_noise)``, each shaped like ``sigma``; ``c_noise = log(sigma) / 4``.

    Raises:
        ValueError: if some sigma is not > 0.
    """
    if not (sigma > 0).all():
        raise ValueError(f"sigma must be > 0, min is {sigma.min().item():.3g}")
    total = sigma**2 + sigma_data**2
    c_skip = sigma_data**2 / total
    c_out = sigma * sigma_data * total.rsqrt()
    c_in = total.rsqrt()
    c_noise = sigma.log() / 4
    return c_skip, c_out, c_in, c_noise


def _per_sample(sigma: Tensor, x: Tensor) -> Tensor:
    """``sigma [B]`` reshaped to ``[B, 1, ..., 1]`` so that it broadcasts over ``x [B, ...]``."""
    if sigma.shape != x.shape[:1]:
        raise ValueError(f"sigma must be [B={x.shape[0]}], got {tuple(sigma.shape)}")
    return sigma.reshape(-1, *([1] * (x.ndim - 1)))


class Denoiser(nn.Module):
    """The preconditioned denoiser D(x; sigma) = c_skip x + c_out F(c_in x, c_noise) (Karras et al. 2022, eq. 7).

    Args:
        network: the raw network ``F(x_in [B, ...], c_noise [B], **cond) -> [B, ...]``.
        sigma_data: standard deviation of the data the network is trained on.
    """

    def __init__(self, network: nn.Module, sigma_data: float = 0.5) -> None:
        super().__init__()
        if sigma_data <= 0:
            raise ValueError(f"sigma_data must be > 0, got {sigma_data}")
        self.network = network
        self.sigma_data = sigma_data

    def forward(self, x: Tensor, sigma: Tensor, **cond: Any) -> Tensor:
        """Denoise ``x [B, ...]`` at noise levels ``sigma [B]``; ``cond`` goes to the network as is."""
        c_skip, c_out, c_in, c_noise = preconditioning(sigma, self.sigma_data)
        c_skip, c_out, c_in = (_per_sample(c, x) for c in (c_skip, c_out, c_in))
        return c_skip * x + c_out * self.network(c_in * x, c_noise, **cond)


def edm_loss(denoiser: Denoiser, x0: Tensor, generator: Generators, config: EDMConfig, **cond: Any) -> Tensor:
    """EDM training loss (Karras et al. 2022, eq. 2 and 8) with log sigma ~ N(p_mean, p_std^2).

    The weighting lambda(sigma) = (sigma^2 + sigma_data^2) / (sigma sigma_data)^2 = 1 / c_out^2 turns
    ``lambda |D - x0|^2`` into ``|F - (x0 - c_skip x) / c_out|^2``, which is what is computed here: the
    network target has unit variance at every noise level.

    Args:
        denoiser: the preconditioned denoiser whose network is trained.
        x0: ``[B, ...]`` clean data.
        generator: source of the noise levels and of the noise; one per row draws row b's from generator b alone.
        config: noise distribution; its ``sigma_data`` must equal the denoiser's.
        **cond: conditioning passed to the network.

    Returns:
        Scalar mean over the batch and all elements.
    """
    if config.sigma_data != denoiser.sigma_data:
        raise ValueError(f"config.sigma_data {config.sigma_data} differs from the denoiser's {denoiser.sigma_data}")
    sigma = (config.p_mean + config.p_std * normal((x0.shape[0],), generator, x0.dtype).to(x0.device)).exp()
    noise = normal(x0.shape, generator, x0.dtype).to(x0.device)
    c_skip, c_out, c_in, c_noise = preconditioning(sigma, config.sigma_data)
    c_skip, c_out, c_in, sigma_b = (_per_sample(c, x0) for c in (c_skip, c_out, c_in, sigma))
    x_noisy = x0 + sigma_b * noise
    target = (x0 - c_skip * x_noisy) / c_out
    return (denoiser.network(c_in * x_noisy, c_noise, **cond) - target).square().mean()


class LatentNormalizer(nn.Module):
    """Per-channel affine map between raw latents and the diffusion's data scale.

    ``normalize(x) = (x - mean) / std * sigma_data``: each channel gets mean 0 and standard deviation
    ``sigma_data`` over the dataset, so the EDM preconditioning's assumption about the data holds. The dataset
    statistics are buffers, so they travel in the checkpoint's state dict.

    Args:
        channels: C, the last dimension of the latents.
        sigma_data: standard deviation of the normalised latents; pass the ``EDMConfig``'s.
    """

    def __init__(self, channels: int, sigma_data: float = 0.5) -> None:
        super().__init__()
        if channels < 1 or sigma_data <= 0:
            raise ValueError(f"need channels >= 1 and sigma_data > 0, got {channels} and {sigma_data}")
        self.sigma_data = sigma_data
        self.register_buffer("mean", torch.zeros(channels))
        self.register_buffer("std", torch.ones(channels))

    @torch.no_grad()
    def fit(self, latents: Tensor, min_std: float = 1e-6) -> LatentNormalizer:
        """Set the statistics from dataset latents ``[..., C]`` (std floored at ``min_std``); returns self."""
        if latents.shape[-1] != self.mean.numel() or latents[..., 0].numel() < 2:
            raise ValueError(f"latents must be [..., C={self.mean.numel()}] with >= 2 rows, got {list(latents.shape)}")
        flat = latents.reshape(-1, latents.shape[-1]).to(self.mean)
        self.mean.copy_(flat.mean(dim=0))
        self.std.copy_(flat.std(dim=0).clamp_min(min_std))
        return self

    def normalize(self, latents: Tensor) -> Tensor:
        """Raw ``[..., C]`` -> normalised ``[..., C]``."""
        return (latents - self.mean) / self.std * self.sigma_data

    def denormalize(self, latents: Tensor) -> Tensor:
        """Normalised ``[..., C]`` -> raw ``[..., C]``."""
        return latents / self.sigma_data * self.std + self.mean


def karras_sigmas(num_steps: int, sigma_min: float, sigma_max: float, rho: float = 7.0) -> Tensor:
    """Noise levels of Karras et al. 2022 (eq. 5): ``num_steps`` from sigma_max down to sigma_min, then 0.

    Returns:
        ``[num_steps + 1]`` float32, strictly decreasing, ``[sigma_max, ..., sigma_min, 0]`` (one step:
        ``[sigma_max, 0]``).
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if not 0 < sigma_min < sigma_max:
        raise ValueError(f"need 0 < sigma_min < sigma_max, got {sigma_min} and {sigma_max}")
    ramp = torch.linspace(0, 1, num_steps, dtype=torch.float64)
    max_inv, min_inv = sigma_max ** (1 / rho), sigma_min ** (1 / rho)
    sigmas = (max_inv + ramp * (min_inv - max_inv)) ** rho
    return torch.cat([sigmas, sigmas.new_zeros(1)]).float()


@torch.no_grad()
def sample(
    denoiser_fn: DenoiserFn,
    shape: tuple[int, ...],
    config: EDMConfig,
    generator: Generators,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    callback: Callback | None = None,
    **cond: Any,
) -> Tensor:
    """Solve the probability-flow ODE (Karras et al. 2022, Alg. 1) from noise down the Karras schedule.

    Euler takes one denoiser call a step; Heun adds the second-order correction on every step except the
    last one, to sigma = 0. The starting noise is N(0, sigma_max^2), drawn from ``generator``, so a fixed
    generator state gives the same sample.

    Args:
        denoiser_fn: any callable ``D(x [B, ...], sigma [B], **cond) -> [B, ...]``, e.g. a :class:`Denoiser`.
        shape: ``(B, ...)`` of the sample.
        config: schedule and sampler.
        generator: source of the starting noise (drawn on its own device, then moved to ``device``); a sequence
            of B generators draws row b's noise from generator b alone, as a sample of that row by itself would.
        device: where the sample lives; defaults to the generator's device.
        dtype: floating dtype of the sample.
        callback: called as ``callback(step, sigma, x)`` after each step with the step's starting sigma.
        **cond: conditioning passed to ``denoiser_fn``.

    Returns:
        ``[*shape]`` sample at sigma = 0.
    """
    noise = normal(shape, generator, dtype)
    device = noise.device if device is None else device
    sigmas = karras_sigmas(config.num_steps, config.sigma_min, config.sigma_max, config.rho).tolist()
    x = noise.to(device) * sigmas[0]
    ones = x.new_ones(shape[0])
    for step, (sigma, sigma_next) in enumerate(zip(sigmas[:-1], sigmas[1:])):
        slope = (x - denoiser_fn(x, sigma * ones, **cond)) / sigma
        x_next = x + (sigma_next - sigma) * slope
        if config.sampler == "heun" and sigma_next > 0:
            slope_next = (x_next - denoiser_fn(x_next, sigma_next * ones, **cond)) / sigma_next
            x_next = x + (sigma_next - sigma) * (slope + slope_next) / 2
        x = x_next
        if callback is not None:
            callback(step, sigma, x)
    return x
