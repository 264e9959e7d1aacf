"""OPE metrics on hand-computed cases, one rule per test, for each convention."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_adapter.eval import aggregate_ope, ope
from fusion_adapter.eval.metrics import iou_continuous, iou_pixel_inclusive

GT = np.array([[10, 10, 20, 20]] * 4, dtype=float)
ALL_T = 21  # success thresholds 0, 0.05, ..., 1


def test_perfect_prediction_scores_all_but_the_iou_1_threshold():
    result = ope(GT, GT)
    # IoU 1 is > every threshold except 1.0 itself: 20 of 21 points.
    assert result.success_auc == pytest.approx(100 * 20 / 21)
    assert result.precision == 100 and result.norm_precision == 100
    assert result.success_curve.shape == (21,) and result.precision_curve.shape == (51,)
    assert result.norm_precision_curve.shape == (51,)
    assert result.success_auc == pytest.approx(result.success_curve.mean())


def test_iou_by_hand():
    a = np.array([[0, 0, 10, 10]], float)
    b = np.array([[5, 0, 10, 10]], float)
    # overlap 5 x 10 = 50, union 100 + 100 - 50 = 150
    assert iou_pixel_inclusive(a, b)[0] == pytest.approx(50 / 150)
    assert iou_continuous(a, b)[0] == pytest.approx(50 / 150)
    disjoint = np.array([[30, 30, 5, 5]], float)
    assert iou_pixel_inclusive(a, disjoint)[0] == 0 and iou_continuous(a, disjoint)[0] == 0


def test_success_curve_counts_iou_strictly_above_threshold():
    pred = GT.copy()
    pred[1:] = [20, 10, 20, 20]  # overlap 10 x 20 = 200, union 600: IoU 1/3
    result = ope(pred, GT)
    # frame 0 (forced to gt): 20 thresholds; frames 1-3: IoU 0.333 > t for t = 0 .. 0.30 (7 thresholds)
    assert result.success_auc == pytest.approx(100 * (20 + 3 * 7) / (4 * ALL_T))
    assert result.frames is not None and result.frames.iou[1] == pytest.approx(1 / 3)


def test_precision_counts_centre_error_at_most_threshold():
    gt = np.array([[0, 0, 100, 100]] * 2, float)
    pred = gt.copy()
    pred[1, 0] = 20  # centre 20 px off: a hit at exactly 20 px
    result = ope(pred, gt)
    assert result.precision == 100
    assert result.precision_curve[19] == 50 and result.precision_curve[20] == 100
    # normalised: 20 / 100 = 0.2 in x; frame 0 exact
    pred[1, 0] = 15
    result = ope(pred, gt)
    assert result.norm_precision_curve[14] == 50 and result.norm_precision_curve[15] == 100


def test_first_frame_prediction_is_the_ground_truth():
    pred = GT.copy()
    pred[0] = [500, 500, 3, 3]
    assert ope(pred, GT).success_auc == pytest.approx(100 * 20 / 21)


def test_invalid_ground_truth_fails_suc_and_pre_but_hits_npre():
    gt = GT.copy()
    gt[2] = [10, 10, 0, 20]  # zero width: not a valid frame
    result = ope(GT, gt)
    assert result.success_auc == pytest.approx(100 * 3 * 20 / (4 * ALL_T))
    assert result.precision == 75
    assert result.norm_precision == 100  # normalised error -1 counts as a hit (pytracking)
    assert result.frames.iou[2] == -1 and np.isinf(result.frames.center_error[2])
    assert result.frames.norm_center_error[2] == -1


def test_ground_truth_validity_needs_positive_width_and_height_only():
    gt = GT.copy()
    gt[:, 0] = 0  # a box touching the left border stays valid in pytracking
    assert ope(gt, gt).precision == 100


def test_exclude_invalid_frames_drops_them_from_all_curves():
    gt = GT.copy()
    gt[2] = [10, 10, 20, 0]
    result = ope(GT, gt, exclude_invalid_frames=True)
    assert result.success_auc == pytest.approx(100 * 20 / 21)
    assert result.precision == 100 and result.norm_precision == 100
    with pytest.raises(ValueError, match="no valid frame"):
        ope(GT, np.zeros((3, 4)) + [0, 0, 0, 5], exclude_invalid_frames=True)


def test_absent_target_is_a_failure_in_all_three_measures():
    valid = np.array([True, True, False, True])
    result = ope(GT, GT, valid=valid)
    assert result.success_auc == pytest.approx(100 * 3 * 20 / (4 * ALL_T))
    assert result.precision == 75 and result.norm_precision == 75
    excluded = ope(GT, GT, valid=valid, exclude_invalid_frames=True)
    assert excluded.precision == 100 and excluded.frames.num_frames == 3


def test_zero_size_prediction_takes_the_previous_box():
    pred = GT.copy()
    pred[1] = [30, 10, 20, 20]  # IoU 0
    pred[2] = [10, 10, 0, 0]  # would be a perfect centre, but takes frame 1's box
    pred[3] = [10, 10, 20, 0]  # chains: also frame 1's box
    held = pred.copy()
    held[2] = held[3] = pred[1]
    result, expected = ope(pred, GT), ope(held, GT)
    np.testing.assert_allclose(result.success_curve, expected.success_curve)
    np.testing.assert_allclose(result.precision_curve, expected.precision_curve)
    assert result.success_auc == pytest.approx(100 * 20 / (4 * ALL_T))


def test_nan_or_negative_prediction_is_an_error():
    pred = GT.copy()
    pred[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN in rows 2"):
        ope(pred, GT)
    pred = GT.copy()
    pred[3, 2] = -4
    with pytest.raises(ValueError, match=r"negative width or height in rows 3"):
        ope(pred, GT)
    gt = GT.copy()
    gt[1, 0] = np.nan
    with pytest.raises(ValueError, match="gt_boxes has NaN.*mark those frames valid=False"):
        ope(GT, gt)


@pytest.mark.parametrize("convention", ["pytracking", "got10k", "lasot"])
def test_nan_ground_truth_rows_of_absent_frames_score_as_absent_frames(convention):
    """DepthTrack's NaN rows (the target is absent) score as the same frames with any box marked invisible."""
    visible = np.array([True, False, True, True])
    gt = GT.copy()
    gt[1] = np.nan
    absent_nan, absent_box = (ope(GT, g, valid=visible, convention=convention) for g in (gt, GT))
    for curve in ("success_curve", "precision_curve", "norm_precision_curve"):
        np.testing.assert_allclose(getattr(absent_nan, curve), getattr(absent_box, curve))


def test_short_results_are_zero_padded_and_long_ones_cut():
    # padding comes after the zero-size rule, so padded frames fail like any far-away box
    padded = np.vstack([GT[:2], [[500, 500, 5, 5]] * 2])
    short = ope(GT[:2], GT)
    np.testing.assert_allclose(short.success_curve, ope(padded, GT).success_curve)
    assert short.precision == 50  # the padded frames fail
    long = ope(np.vstack([GT, [[0, 0, 1, 1]] * 3]), GT)
    assert long.success_auc == pytest.approx(100 * 20 / 21)


def test_got10k_convention():
    pred = GT.copy()
    pred[1] = [np.nan] * 4  # a NaN prediction fails instead of raising
    result = ope(pred, GT, convention="got10k")
    assert result.precision == 75
    assert result.success_auc == pytest.approx(100 * 3 * 20 / (4 * ALL_T))
    # results shorter than the ground truth: both are cut to the shorter length
    assert ope(GT[:2], GT, convention="got10k").frames.num_frames == 2
    assert ope(GT[:2], GT, convention="got10k").precision == 100
    # absent frames count as failures
    assert ope(GT, GT, valid=[True, False, True, True], convention="got10k").precision == 75
    with pytest.raises(ValueError, match="pytracking option"):
        ope(GT, GT, convention="got10k", exclude_invalid_frames=True)


def test_lasot_convention():
    gt = GT.copy()
    gt[3] = [0, 10, 20, 20]  # x = 0: the MATLAB toolkit needs all four numbers > 0
    pred = gt.copy()
    pred[1] = [np.nan] * 4  # takes frame 0's box: a perfect frame here
    valid = np.array([True, True, False, True])  # the absent frame is dropped
    result = ope(pred, gt, valid=valid, convention="lasot")
    assert result.frames.num_frames == 3
    # frames 0 and 1 perfect, frame 3 has IoU -1 but centre errors -1 (hits)
    assert result.success_auc == pytest.approx(100 * 2 * 20 / (3 * ALL_T))
    assert result.precision == 100
    assert result.norm_precision == pytest.approx(result.norm_precision_curve.mean())
    shifted = GT.copy()
    shifted[1:, 0] += 4  # normalised error 4 / 20 = 0.2: hit from 0.20 on (31 of 51 thresholds)
    lasot = ope(shifted, GT, convention="lasot")
    expected_curve = (1 + 3 * (np.arange(51) / 100 >= 0.2 - 1e-9)) / 4
    assert lasot.norm_precision == pytest.approx(100 * expected_curve.mean())
    with pytest.raises(ValueError, match="needs a prediction for every frame"):
        ope(GT[:2], GT, convention="lasot")


def test_aggregation_weighs_sequences_equally():
    a = ope(GT[:2], GT[:2])
    pred = GT.copy()
    pred[1:] = [200, 200, 20, 20]
    b = ope(pred, GT)
    both = aggregate_ope([a, b])
    assert both.num_sequences == 2
    assert both.success_auc == pytest.approx((a.success_auc + b.success_auc) / 2)
    assert both.precision == pytest.approx((100 + 25) / 2)
    nested = aggregate_ope([both, a])  # an aggregate counts as many sequences as it holds
    assert nested.precision == pytest.approx((100 + 25 + 100) / 3)
    with pytest.raises(ValueError, match="different conventions"):
        aggregate_ope([a, ope(GT, GT, convention="lasot")])


def test_argument_errors_name_the_fix():
    with pytest.raises(ValueError, match="unknown convention 'otb'"):
        ope(GT, GT, convention="otb")
    with pytest.raises(ValueError, match="one flag per frame"):
        ope(GT, GT, valid=[True])
    with pytest.raises(ValueError, match="N x 4"):
        ope(np.zeros((3, 5)), GT)


def _pytracking_by_loop(pred, gt, visible):
    """The pytracking rules applied frame by frame in plain Python, as an independent check."""
    n = len(gt)
    boxes = [list(b) for b in pred]
    for i in range(1, len(boxes)):
        if boxes[i][2] == 0 or boxes[i][3] == 0:
            boxes[i] = list(boxes[i - 1])
    boxes = (boxes + [[0.0] * 4] * n)[:n]
    boxes[0] = list(gt[0])
    hits_iou, hits_ce, hits_nce = np.zeros(21), np.zeros(51), np.zeros(51)
    for (px, py, pw, ph), (gx, gy, gw, gh), seen in zip(boxes, gt, visible):
        box_ok = gw > 0 and gh > 0
        if not (box_ok and seen):
            if box_ok:
                continue  # absent target: every measure fails
            hits_nce += 1  # degenerate ground truth: normalised error -1 is a hit
            continue
        iw = max(0.0, min(px + pw - 1, gx + gw - 1) - max(px, gx) + 1)
        ih = max(0.0, min(py + ph - 1, gy + gh - 1) - max(py, gy) + 1)
        iou = iw * ih / (pw * ph + gw * gh - iw * ih)
        dx, dy = (px + (pw - 1) / 2) - (gx + (gw - 1) / 2), (py + (ph - 1) / 2) - (gy + (gh - 1) / 2)
        hits_iou += [iou > t for t in np.linspace(0, 1, 21)]
        hits_ce += [np.hypot(dx, dy) <= t for t in range(51)]
        hits_nce += [np.hypot(dx / gw, dy / gh) <= t / 100 for t in range(51)]
    return 100 * hits_iou / n, 100 * hits_ce / n, 100 * hits_nce / n


@pytest.mark.parametrize("seed", range(5))
def test_pytracking_convention_matches_a_frame_by_frame_loop(seed):
    rng = np.random.default_rng(seed)
    n = 40
    gt = np.column_stack([rng.uniform(0, 50, (n, 2)), rng.uniform(5, 40, (n, 2))]).round(1)
    gt[rng.random(n) < 0.1, 2] = 0  # some degenerate ground-truth rows
    visible = rng.random(n) > 0.15
    pred = gt + rng.normal(0, 6, (n, 4))
    pred[:, 2:] = np.abs(pred[:, 2:])
    pred[rng.random(n) < 0.15, 3] = 0  # lost frames written as zero-size boxes
    pred = pred[: rng.integers(n - 5, n + 5)] if seed % 2 else np.vstack([pred, pred[:3]])
    result = ope(pred, gt, valid=visible)
    success, precision, norm = _pytracking_by_loop(pred, gt, visible)
    np.testing.assert_allclose(result.success_curve, success)
    np.testing.assert_allclose(result.precision_curve, precision)
    np.testing.assert_allclose(result.norm_precision_curve, norm)
