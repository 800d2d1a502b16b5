"""Tests for gwm_gym.metrics."""

import math

import pytest
import torch

from gwm_gym.metrics import masked_squared_error, moved_mask, pooled_psnr, psnr, stale_pixels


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


def test_moved_mask_marks_pixels_changed_beyond_threshold() -> None:
    """A pixel moved when its largest channel change since the start frame exceeds the threshold, per frame."""
    start = torch.zeros(2, 2, 3)
    frames = torch.zeros(2, 2, 2, 3)
    frames[0, 0, 0] = torch.tensor([0.0, 0.3, 0.0])  # one channel changed a lot
    frames[0, 1, 1] = torch.tensor([0.05, 0.05, 0.05])  # below the threshold in every channel
    frames[1, 0, 1, 2] = -0.2  # a darker pixel moved as well
    mask = moved_mask(frames, start, threshold=0.1)
    assert mask.tolist() == [[[True, False], [False, False]], [[False, True], [False, False]]]
    assert moved_mask(frames, start, threshold=0.0).sum() == 3
    with pytest.raises(ValueError, match=r"threshold must lie in \[0, 1\)"):
        moved_mask(frames, start, threshold=1.0)
    with pytest.raises(ValueError, match="does not broadcast to frames"):
        moved_mask(frames, torch.zeros(3, 2, 3))


def test_pooled_psnr_pools_masked_errors_over_images() -> None:
    """Masked squared errors summed over images give one PSNR of all their moved pixels; no pixel gives NaN."""
    target = torch.zeros(2, 2, 2, 3)
    pred = target.clone()
    pred[0, 0, 0] = 0.1  # the one masked pixel of image 0
    pred[1, 1, 1] = 0.3  # one of the two masked pixels of image 1; the other is exact
    pred[1, 0, 0] = 1.0  # unmasked: must not count
    mask = torch.zeros(2, 2, 2, dtype=torch.bool)
    mask[0, 0, 0] = mask[1, 1, 1] = mask[1, 1, 0] = True
    sse, pixels = masked_squared_error(pred, target, mask)
    assert torch.allclose(sse, torch.tensor([0.03, 0.27], dtype=torch.float64)) and pixels.tolist() == [1, 2]
    pooled = pooled_psnr(sse.sum(), pixels.sum())
    assert pooled.item() == pytest.approx(10 * math.log10(3 * 3 / 0.30))
    assert pooled_psnr(torch.zeros(1), torch.zeros(1, dtype=torch.long)).isnan().all()
    with pytest.raises(ValueError, match="mask of it without channels"):
        masked_squared_error(pred, target, mask[0])


@pytest.mark.parametrize(("dream", "stale"), [("start", 4), ("real", 0), ("half", 2), ("near start", 4),
                                              ("near real", 0), ("tie", 0)])
def test_stale_pixels_counts_moved_pixels_the_dream_left_nearer_the_start(dream: str, stale: int) -> None:
    """Of the 4 pixels the real frame moved (0 -> 0.5 in every channel), a dream showing the start is stale on all,
    one showing the real frame on none, half of each on 2, and a nearer-start colour is stale where a tie is not;
    pixels that did not move count for neither, so a frame without motion gives 0 of 0."""
    start = torch.zeros(2, 2, 3)
    real = torch.stack([torch.full((2, 2, 3), 0.5), start])  # frame 0 moved everywhere, frame 1 not at all
    half = real.clone()
    half[0, 0] = 0.0  # the top row shows the start
    pred = {"start": torch.zeros(2, 2, 2, 3), "real": real, "half": half, "near start": torch.full((2, 2, 2, 3), 0.2),
            "near real": torch.full((2, 2, 2, 3), 0.3), "tie": torch.full((2, 2, 2, 3), 0.25)}[dream]
    counts = stale_pixels(pred, real, start)
    assert counts[0].tolist() == [stale, 0] and counts[1].tolist() == [4, 0]
    assert counts[0].sum() / counts[1].sum() == stale / 4


def test_stale_pixels_refuses_shapes_that_do_not_fit() -> None:
    """Prediction and real frames of other shapes, or a start frame that does not broadcast, are refused by shape."""
    frames = torch.zeros(2, 4, 4, 3)
    with pytest.raises(ValueError, match=r"pred and target shapes differ: \(2, 4, 4, 3\) vs \(2, 4, 5, 3\)"):
        stale_pixels(frames, torch.zeros(2, 4, 5, 3), frames[0])
    with pytest.raises(ValueError, match=r"start \(3, 4, 3\) does not broadcast to frames \(2, 4, 4, 3\)"):
        stale_pixels(frames, frames, torch.zeros(3, 4, 3))
