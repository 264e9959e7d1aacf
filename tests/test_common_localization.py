"""localize(): the normal / hard_negative / uncertain / not_found flags on constructed score maps."""

from __future__ import annotations

import pytest
import torch

from fusion_adapter.trackers.common import LocalizationParams, localize, peak

PARAMS = LocalizationParams()
TARGET = (32.0, 32.0)  # 2 x 2 cells of 16 pixels: the neighbourhood masked around a peak is about 4.4 cells wide


def score_map(*peaks: tuple[int, int, float], size: int = 18) -> torch.Tensor:
    scores = torch.zeros(size, size)
    for row, col, value in peaks:
        scores[row, col] = value
    return scores


def run(scores: torch.Tensor, previous=(9.0, 9.0)):
    return localize(scores, TARGET, previous, 16.0, PARAMS)


def test_a_single_clear_peak_is_normal():
    result = run(score_map((9, 10, 0.9), (10, 10, 0.6)))  # the second value lies in the target neighbourhood
    assert (result.flag, result.peak, result.max_score) == ("normal", (9, 10), pytest.approx(0.9))


def test_a_low_peak_is_not_found():
    result = run(score_map((3, 4, 0.2)))
    assert result.flag == "not_found" and result.peak == (3, 4) and result.distractor is None


def test_a_moderate_second_peak_is_a_hard_negative():
    result = run(score_map((9, 9, 1.0), (2, 2, 0.6)))
    assert (result.flag, result.peak, result.distractor) == ("hard_negative", (9, 9), (2, 2))
    # below the not-found threshold a second peak does not count, however strong relative to the first
    assert run(score_map((9, 9, 0.3), (2, 2, 0.2))).flag == "normal"


def test_a_strong_distractor_far_from_the_previous_position_keeps_the_near_peak():
    # threshold: 0.8 * sqrt(18 * 18) / 2 = 7.2 cells from the previous target position (9, 9)
    near, far = (10, 9, 0.95), (0, 0, 1.0)
    result = run(score_map(near, far))
    assert (result.flag, result.peak) == ("hard_negative", (10, 9))  # the far maximum is the distractor
    result = run(score_map((10, 9, 1.0), (0, 0, 0.95)))
    assert (result.flag, result.peak) == ("hard_negative", (10, 9))


def test_two_strong_peaks_both_near_or_both_far_are_uncertain():
    both_near = run(score_map((9, 5, 1.0), (9, 13, 0.9)))
    assert (both_near.flag, both_near.peak) == ("uncertain", (9, 5))
    both_far = run(score_map((0, 0, 1.0), (17, 17, 0.9)))
    assert (both_far.flag, both_far.peak) == ("uncertain", (0, 0))


def test_neighbourhood_follows_the_target_size_and_maps_may_be_rectangular():
    scores = score_map((9, 9, 1.0), (9, 14, 0.6))
    assert run(scores).flag == "hard_negative"
    wide = localize(scores, (160.0, 32.0), (9.0, 9.0), 16.0, PARAMS)  # 22 cells wide: the second peak is masked
    assert wide.flag == "normal"
    rect = torch.zeros(10, 20)
    rect[5, 15] = 1.0
    assert localize(rect, TARGET, (5.0, 15.0), 16.0, PARAMS).peak == (5, 15)
    assert peak(rect) == (1.0, (5, 15))
    with pytest.raises(ValueError, match="one map"):
        localize(rect[None], TARGET, (5.0, 5.0), 16.0, PARAMS)
