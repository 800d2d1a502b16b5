"""Tests for gwm_gym.metrics."""

import math

import pytest
import torch

from gwm_gym.metrics import psnr


@pytest.mark.parametrize("err", [0.1, 0.01])
def test_psnr_of_constant_error(err: float) -> None:
    """A constant error e over the whole image gives 20 log10(1 / e) dB."""
    a = torch.full((2, 8, 8, 3), 0.5)
    assert torch.allclose(psnr(a + err, a), torch.full((2,), 20 * math.log10(1 / err), dtype=torch.float64))


def test_psnr_mask_counts_only_selected_pixels() -> None:
    """Pixels outside the mask do not change the value; identical images give +inf."""
    a = torch.zeros(1, 4, 4, 3)
    b = a.clone()
    b[0, 0, 0] = 1.0
    mask = torch.ones(1, 4, 4, dtype=torch.bool)
    mask[0, 0, 0] = False
    assert psnr(b, a, mask).isinf().all()
    assert psnr(b, a).item() == pytest.approx(10 * math.log10(16))


def test_psnr_errors() -> None:
    """Mismatched shapes and empty masks raise ValueError naming the problem."""
    with pytest.raises(ValueError, match="shapes differ"):
        psnr(torch.zeros(1, 4, 4, 3), torch.zeros(1, 4, 5, 3))
    with pytest.raises(ValueError, match="no pixel"):
        psnr(torch.zeros(1, 4, 4, 3), torch.zeros(1, 4, 4, 3), torch.zeros(1, 4, 4, dtype=torch.bool))


def test_ssim_identity_noise_and_structure() -> None:
    """SSIM is 1 for identical images, below 1 with noise, and lower with more noise; one value per image."""
    from gwm_gym.metrics import ssim

    gen = torch.Generator().manual_seed(0)
    image = torch.rand(2, 32, 32, 3, generator=gen)
    assert torch.allclose(ssim(image, image), torch.ones(2, dtype=torch.float64))
    light = (image + 0.05 * torch.randn(image.shape, generator=gen)).clamp(0, 1)
    heavy = (image + 0.3 * torch.randn(image.shape, generator=gen)).clamp(0, 1)
    assert (ssim(heavy, image) < ssim(light, image)).all() and (ssim(light, image) < 1).all()
    assert ssim(image[None], image[None]).shape == (1, 2)
