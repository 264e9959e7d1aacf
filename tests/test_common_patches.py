"""Patch sampling (border modes, downsampling, rectangular patches) and the shared frame / box checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fusion_adapter.trackers.common import check_box, check_frame_size, frame_to_tensor, place_patch, sample_patch


def ramp(height: int = 60, width: int = 80) -> torch.Tensor:
    """An image (1, 3, H, W) whose every pixel has its own value."""
    values = torch.arange(height * width, dtype=torch.float32).reshape(1, 1, height, width)
    return torch.cat([values, values + 0.5, -values], dim=1)


def test_a_pixel_aligned_patch_is_an_exact_crop():
    image = torch.zeros(1, 3, 100, 120)
    image[0, :, 52, 37] = 255.0  # the known pixel, at x=37, y=52
    patch = sample_patch(image, torch.tensor([40.0, 60.0], dtype=torch.float64), 20, 20)
    torch.testing.assert_close(patch.tl, torch.tensor([30.0, 50.0], dtype=torch.float64))
    brightest = divmod(int(patch.image[0, 0].argmax()), 20)
    assert brightest == (52 - 50, 37 - 30)
    torch.testing.assert_close(patch.image, image[..., 50:70, 30:50], atol=1e-3, rtol=0)
    assert patch.region == [30.0, 50.0, 20.0, 20.0] and patch.output_size == (20, 20)


def test_large_regions_are_average_pooled_then_resampled():
    image = ramp()
    patch = sample_patch(image, torch.tensor([40.0, 30.0], dtype=torch.float64), (40, 20), (20, 10))  # 2 px/pixel
    torch.testing.assert_close(patch.image, F.avg_pool2d(image[..., 20:40, 20:60], 2), atol=1e-2, rtol=0)
    torch.testing.assert_close(patch.scale, torch.tensor([2.0, 2.0], dtype=torch.float64))


def test_inside_major_moves_the_region_inside_and_shrinks_it_at_most_by_the_limit():
    center = torch.tensor([5.0, 8.0], dtype=torch.float64)
    tl, size = place_patch(center, 40, (60, 80), "inside_major")
    assert tl.tolist() == [0.0, 0.0] and size == (40.0, 40.0)
    patch = sample_patch(ramp(), center, 40, 40, "inside_major")
    torch.testing.assert_close(patch.image, ramp()[..., :40, :40], atol=1e-2, rtol=0)
    # the region shrinks to fit the image's major axis: 90 px -> 80 (the width); 150 px would need 1.875 -> 1.5
    _, size = place_patch(center, 90, (60, 80), "inside_major", max_scale_change=1.5)
    assert size == (80.0, 80.0)
    tl, size = place_patch(center, 150, (60, 80), "inside_major", max_scale_change=1.5)
    assert size == (100.0, 100.0)
    assert tl.tolist() == [-10.0, -20.0]  # still larger than the image: centred on it along both axes
    # replicate mode keeps the requested region wherever it lies
    tl, size = place_patch(center, 40, (60, 80), "replicate")
    assert tl.tolist() == [-15.0, -12.0] and size == (40.0, 40.0)


def test_replicate_mode_repeats_the_border_outside_the_image():
    image = ramp()
    patch = sample_patch(image, torch.tensor([0.0, 30.0], dtype=torch.float64), 20, 20, "replicate")
    left = patch.image[..., :, :10]  # image x from -10 to 0: the first column repeated
    torch.testing.assert_close(left, image[..., 20:40, :1].expand(-1, -1, -1, 10), atol=1e-2, rtol=0)
    torch.testing.assert_close(patch.image[..., :, 10:], image[..., 20:40, :10], atol=1e-2, rtol=0)


def test_box_conversions_round_trip():
    patch = sample_patch(ramp(), torch.tensor([40.0, 30.0], dtype=torch.float64), (40, 20), (20, 10))
    box = torch.tensor([30.0, 25.0, 8.0, 6.0], dtype=torch.float64)
    inside = patch.box_to_patch(box)
    assert inside.tolist() == [5.0, 2.5, 4.0, 3.0]
    torch.testing.assert_close(patch.box_to_image(inside), box)
    torch.testing.assert_close(patch.center, torch.tensor([40.0, 30.0], dtype=torch.float64))


def test_bad_patch_requests():
    with pytest.raises(ValueError, match="border_mode"):
        place_patch(torch.zeros(2), 10, (20, 20), "zeros")
    with pytest.raises(ValueError, match="positive"):
        sample_patch(ramp(), torch.zeros(2), 0, 10)
    with pytest.raises(ValueError, match=r"\(1, C, H, W\)"):
        sample_patch(ramp()[0], torch.zeros(2), 10, 10)


def test_frames_are_converted_and_checked():
    rgb = np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)
    tensor = frame_to_tensor(rgb, "cpu")
    assert tensor.shape == (1, 3, 6, 8) and tensor.dtype == torch.float32 and float(tensor[0, 1, 2, 3]) == rgb[2, 3, 1]
    gray = frame_to_tensor(rgb[..., 0], "cpu")
    assert torch.equal(gray[0, 0], gray[0, 2])
    rgba = np.concatenate([rgb, np.zeros((6, 8, 1), np.uint8)], axis=2)
    assert torch.equal(frame_to_tensor(rgba, "cpu"), tensor)
    with pytest.raises(TypeError, match="uint8"):
        frame_to_tensor(rgb.astype(np.float32), "cpu")
    with pytest.raises(ValueError, match="HxWx3"):
        frame_to_tensor(rgb[None], "cpu")
    with pytest.raises(ValueError, match="differs"):
        check_frame_size(tensor, (6, 9))
    assert check_box((1, 2, 3, 4), 8, 6).tolist() == [1.0, 2.0, 3.0, 4.0]
    for bad, message in (((1, 2, 3), "four numbers"), ((1, 2, 0, 4), "positive"), ((9, 2, 3, 4), "outside"),
                         ((float("inf"), 2, 3, 4), "NaN")):
        with pytest.raises(ValueError, match=message):
            check_box(bad, 8, 6)
