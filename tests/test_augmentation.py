"""Initial-sample augmentation of trackers.common: geometry of each transform, channel independence, determinism."""

from __future__ import annotations

import pytest
import torch

from fusion_adapter.trackers.common import (
    ATOM_AUGMENTATION,
    DIMP_AUGMENTATION,
    AugmentationParams,
    augment_initial_patch,
    expanded_patch_size,
    feature_dropout,
)

SAMPLE = (16, 20)  # (h, w), deliberately not square
PATCH = expanded_patch_size(SAMPLE, 2.0)


def random_patch(channels: int = 3, seed: int = 0) -> torch.Tensor:
    return torch.rand(channels, *PATCH, generator=torch.Generator().manual_seed(seed))


def centre_crop(patch: torch.Tensor, size=SAMPLE) -> torch.Tensor:
    top, left = (patch.shape[-2] - size[0]) // 2, (patch.shape[-1] - size[1]) // 2
    return patch[..., top:top + size[0], left:left + size[1]]


def test_presets_and_count():
    assert DIMP_AUGMENTATION == AugmentationParams.dimp() and ATOM_AUGMENTATION == AugmentationParams.atom()
    assert DIMP_AUGMENTATION.dropout == (2, 0.2) and ATOM_AUGMENTATION.dropout == (7, 0.2)
    assert DIMP_AUGMENTATION.random_shift_factor == ATOM_AUGMENTATION.random_shift_factor == pytest.approx(1 / 3)
    assert PATCH == (32, 40) and expanded_patch_size((15, 16), 2.0) == (31, 32)  # H - h, W - w kept even
    for params in (DIMP_AUGMENTATION, ATOM_AUGMENTATION):
        samples, transforms = augment_initial_patch(random_patch(), SAMPLE, params)
        expected = 1 + len(params.relative_shift) + int(params.fliplr) + len(params.rotate) + len(params.blur)
        assert samples.shape == (expected, 3, *SAMPLE) and len(transforms) == expected == params.num_image_samples
        assert params.num_samples == expected + params.dropout[0]
        assert [t.kind for t in transforms][:6] == ["identity", "shift", "shift", "shift", "shift", "fliplr"]


def test_identity_is_the_exact_centre_crop():
    patch = random_patch()
    for shape in (patch, patch[None]):
        samples, transforms = augment_initial_patch(shape, SAMPLE, DIMP_AUGMENTATION)
        assert torch.equal(samples[0], centre_crop(patch))
        assert transforms[0].kind == "identity" and transforms[0].shift == (0, 0)


def test_flip_is_the_flipped_identity():
    samples, transforms = augment_initial_patch(random_patch(), SAMPLE, AugmentationParams(fliplr=True))
    assert transforms[1].kind == "fliplr"
    assert torch.equal(samples[1], samples[0].flip(-1))


def test_relative_shift_moves_a_dot():
    patch = torch.zeros(1, *PATCH)
    patch[0, PATCH[0] // 2, PATCH[1] // 2] = 1.0
    params = AugmentationParams(relative_shift=[(0.6, 0.6), (-0.6, 0.6), (0.6, -0.6), (-0.6, -0.6)])
    samples, transforms = augment_initial_patch(patch, SAMPLE, params)
    centre = (SAMPLE[0] // 2, SAMPLE[1] // 2)
    assert samples[0, 0, centre[0], centre[1]] == 1.0
    for sample, t, rel in zip(samples[1:], transforms[1:], params.relative_shift):
        # Relative to half the sample size, truncated: 0.6 * 16 / 2 = 4.8 -> 4 rows, 0.6 * 20 / 2 = 6 columns.
        expected = (int(rel[0] * SAMPLE[0] / 2), int(rel[1] * SAMPLE[1] / 2))
        assert t.kind == "shift" and t.shift == expected and abs(expected[0]) == 4 and abs(expected[1]) == 6
        peak = divmod(int(sample[0].argmax()), SAMPLE[1])
        assert peak == (centre[0] + expected[0], centre[1] + expected[1]) and sample.sum() == 1.0


def test_large_shift_replicates_the_border():
    patch = random_patch(1)
    samples, _ = augment_initial_patch(patch, SAMPLE, AugmentationParams(relative_shift=[(0.0, 2.0)]))
    # dx = 2 * 20 / 2 = 20: the window starts 10 px before the patch, so columns 0..9 repeat the patch's column 0.
    assert torch.equal(samples[1, 0, :, :11], patch[0, 8:24, :1].expand(-1, 11))
    assert torch.equal(samples[1, 0, :, 11:], patch[0, 8:24, 1:10])


def test_rotation_by_zero_is_identity_and_positive_angles_turn_counter_clockwise():
    patch = random_patch()
    samples, transforms = augment_initial_patch(patch, SAMPLE, AugmentationParams(rotate=[0.0]))
    assert transforms[1].kind == "rotate" and transforms[1].angle == 0.0
    torch.testing.assert_close(samples[1], samples[0], rtol=0, atol=1e-5)

    dot = torch.zeros(1, *PATCH)
    dot[0, PATCH[0] // 2, PATCH[1] // 2 + 5] = 1.0  # right of the patch centre ((H - 1) / 2, (W - 1) / 2) + (0.5, 5.5)
    rotated, _ = augment_initial_patch(dot, SAMPLE, AugmentationParams(rotate=[90.0]))
    peak = divmod(int(rotated[1, 0].argmax()), SAMPLE[1])
    # (dx, dy) = (5.5, 0.5) from the centre turns to (0.5, -5.5): above the centre, as displayed (y down).
    assert peak == (SAMPLE[0] // 2 - 6, SAMPLE[1] // 2) and rotated[1, 0].max() > 0.99


def test_blur_keeps_a_constant_image_and_its_axes():
    const = torch.full((2, *PATCH), 0.7)
    samples, transforms = augment_initial_patch(const, SAMPLE, AugmentationParams(blur=[(3, 1), (0.2, 2)]))
    assert [t.sigma for t in transforms[1:]] == [(3.0, 1.0), (0.2, 2.0)]
    torch.testing.assert_close(samples[1:].mean(), torch.tensor(0.7), rtol=0, atol=1e-6)
    torch.testing.assert_close(samples[1:], torch.full_like(samples[1:], 0.7), rtol=0, atol=1e-6)

    line = torch.zeros(1, *PATCH)
    line[0, PATCH[0] // 2, :] = 1.0  # a horizontal line: sigma_y spreads it, sigma_x leaves it alone
    blurred, _ = augment_initial_patch(line, SAMPLE, AugmentationParams(blur=[(2.0, 0.5), (0.5, 2.0)]))
    rows_y, rows_x = blurred[1, 0, :, SAMPLE[1] // 2], blurred[2, 0, :, SAMPLE[1] // 2]
    assert rows_y.max() < 0.3 and rows_x.max() > 0.7


def test_extra_channels_are_augmented_like_the_separate_parts():
    rgbd = random_patch(4, seed=3)
    gen = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    both, t_both = augment_initial_patch(rgbd, SAMPLE, DIMP_AUGMENTATION, gen())
    rgb, t_rgb = augment_initial_patch(rgbd[:3], SAMPLE, DIMP_AUGMENTATION, gen())
    depth, t_depth = augment_initial_patch(rgbd[3:], SAMPLE, DIMP_AUGMENTATION, gen())
    assert t_both == t_rgb == t_depth
    torch.testing.assert_close(both, torch.cat([rgb, depth], dim=1), rtol=0, atol=1e-6)


def test_random_shifts_are_reproducible_and_spare_identity_and_translations():
    patch = random_patch()
    a, ta = augment_initial_patch(patch, SAMPLE, DIMP_AUGMENTATION, torch.Generator().manual_seed(1))
    b, tb = augment_initial_patch(patch, SAMPLE, DIMP_AUGMENTATION, torch.Generator().manual_seed(1))
    c, tc = augment_initial_patch(patch, SAMPLE, DIMP_AUGMENTATION, torch.Generator().manual_seed(2))
    d, td = augment_initial_patch(patch, SAMPLE, DIMP_AUGMENTATION)  # no generator: a fixed default seed
    e, te = augment_initial_patch(patch, SAMPLE, DIMP_AUGMENTATION)
    assert torch.equal(a, b) and ta == tb and torch.equal(d, e) and td == te
    assert [t.random_shift for t in ta] != [t.random_shift for t in tc]
    limit = (SAMPLE[0] / 6, SAMPLE[1] / 6)  # +- factor / 2 of the sample size, factor 1 / 3
    for t in ta:
        if t.kind in ("identity", "shift"):
            assert t.random_shift == (0, 0)
        assert abs(t.random_shift[0]) <= limit[0] and abs(t.random_shift[1]) <= limit[1]
    assert torch.equal(a[:5], c[:5])


def test_global_shift_moves_every_sample():
    patch = random_patch()
    base, _ = augment_initial_patch(patch, SAMPLE, AugmentationParams(relative_shift=[(0.6, 0.6)]))
    moved, transforms = augment_initial_patch(patch, SAMPLE, AugmentationParams(relative_shift=[(0.6, 0.6)]),
                                              global_shift=(2, -3))
    assert transforms[0].shift == (2, -3) and transforms[1].shift == (6, 3)
    assert torch.equal(moved[0, :, 2:, :-3], base[0, :, :-2, 3:])


def test_feature_dropout():
    feats = torch.rand(5, 64, 4, 4) + 0.1
    out = feature_dropout(feats, 7, 0.2, torch.Generator().manual_seed(0))
    assert out.shape == (7, 64, 4, 4)
    again = feature_dropout(feats, 7, 0.2, torch.Generator().manual_seed(0))
    assert torch.equal(out, again)
    ratio = out / feats[:1]
    per_channel = ratio[..., 0, 0]
    assert torch.allclose(ratio, per_channel[..., None, None].expand_as(ratio))  # whole channels kept or dropped
    kept = per_channel > 0
    torch.testing.assert_close(per_channel[kept], torch.full_like(per_channel[kept], 1 / 0.8))
    assert 0.6 < kept.float().mean() < 0.95
    assert torch.equal(feature_dropout(feats, 2, 0.0), feats[:1].expand(2, -1, -1, -1))
    assert feature_dropout(feats, 0, 0.2).shape == (0, 64, 4, 4)
