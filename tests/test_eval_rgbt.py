"""fa.eval.rgbt (LasHeR PR / NPR / SR, RGBT234 MPR / MSR) and ``eval --metric lasher|rgbt234``."""

from __future__ import annotations

import argparse
import math

import cv2
import numpy as np
import pytest

from fusion_adapter.data import load_dataset
from fusion_adapter.errors import FusionAdapterError
from fusion_adapter.eval import cli as eval_cli
from fusion_adapter.eval import evaluate_rgbt, rgbt, write_results

NAN = [math.nan] * 4


def lasher_case():
    """A: frame 0 replaced by the ground truth, a 10 px shift, an absent frame, a w = 0 box (takes the previous one).
    B: a ground truth at x = 0 (the toolkit counts any value <= 0 as invalid) and a 30 px miss."""
    gts = [
        np.array([[10, 10, 20, 20], [10, 10, 20, 20], [0, 0, 0, 0], [12, 10, 20, 20]], float),
        np.array([[0, 5, 10, 10], [30, 30, 10, 10]], float),
    ]
    preds = [
        np.array([[50, 50, 5, 5], [20, 10, 20, 20], [5, 5, 5, 5], [12, 10, 0, 20]], float),
        np.array([[0, 5, 10, 10], [60, 30, 10, 10], [1, 1, 1, 1]], float),  # one row too many: cut
    ]
    return preds, gts


# A's IoUs: 1, 1/3, invalid (-1), 0 (the held box [5,5,5,5] misses); SR = (7 x 2/4 + 13 x 1/4 + 0) / 21
A_SUCCESS = (7 * 0.5 + 13 * 0.25) / 21


def test_lasher_hand_computed():
    result = rgbt(*lasher_case())
    assert result.convention == "lasher" and result.num_sequences == 2
    # A: centre errors 0, 10, invalid (a hit), 19.14 (the held box): PR 1; B: invalid (hit), 30: PR 1/2
    np.testing.assert_allclose(result.sequence_precision[:, 20], [1, 0.5])
    np.testing.assert_allclose(result.sequence_precision[0, [9, 10]], [0.5, 0.75])
    # NPR: A's errors 0, 0.5, invalid, 0.96: 2/4; B: invalid, 3: 1/2
    np.testing.assert_allclose(result.sequence_norm_precision[:, 20], [0.5, 0.5])
    np.testing.assert_allclose(result.sequence_success.mean(1), [A_SUCCESS, 0])
    assert result.precision == 0.75 and result.norm_precision == 0.5
    assert result.success == pytest.approx(A_SUCCESS / 2)
    np.testing.assert_allclose(result.success_curve, result.sequence_success.mean(0))
    assert result.as_dict() == {"PR": 0.75, "NPR": 0.5, "SR": result.success}
    assert len(result.precision_thresholds) == 51 and result.norm_precision_thresholds[20] == 0.2


def test_lasher_rounding_and_nan_ground_truth():
    preds, gts = lasher_case()
    preds[0][1] = [19.6, 10.4, 20.2, 19.5]  # rounded to [20, 10, 20, 20] as the toolkit reads results
    gts[0][2] = math.nan  # the library's "absent" reads as the benchmark's 0,0,0,0
    assert rgbt(preds, gts).as_dict() == rgbt(*lasher_case()).as_dict()


def rgbt234_case():
    visible = np.array([[10, 10, 20, 20]] * 4, float)
    infrared = np.array([[10, 10, 20, 20], [30, 10, 20, 20], [14, 10, 20, 20], [10, 10, 20, 20]], float)
    pred = np.array([[10, 10, 20, 20], [31, 10, 20, 20], [40, 10, 20, 20], [20, 10, 20, 20]], float)
    small = np.array([[5, 5, 10, 10], [5, 5, 10, 10]], float)
    return [pred, small], [visible, small], [infrared, np.array([[5, 5, 10, 10], NAN])]


def test_rgbt234_best_of_both_ground_truths():
    preds, visible, infrared = rgbt234_case()
    result = rgbt(preds, visible, infrared, convention="rgbt234")
    # frame 1 is 21 px from the visible box but 1 px from the infrared one; frame 2 misses both (26 px, IoU 0)
    np.testing.assert_allclose(result.sequence_precision[:, 20], [0.75, 1])
    # IoUs: 1, max(0, 380/420), 0, 1/3 -> SR (7 x 3/4 + 12 x 2/4 + 1/4 + 0) / 21; the second: 20/21
    first = (7 * 0.75 + 12 * 0.5 + 0.25) / 21
    np.testing.assert_allclose(result.sequence_success.mean(1), [first, 20 / 21])
    assert result.precision == 0.875 and result.success == pytest.approx((first + 20 / 21) / 2)
    assert result.norm_precision is None and result.norm_precision_curve is None
    assert set(result.as_dict()) == {"MPR", "MSR"}
    visible_only = rgbt(preds, visible, visible, convention="rgbt234")
    assert visible_only.sequence_precision[0, 20] == 0.5  # frame 1 now misses
    far_first = np.array([[60, 60, 5, 5]] + [[10, 10, 20, 20]] * 3, float)
    first_frame_kept = rgbt([far_first], visible[:1], visible[:1], convention="rgbt234")
    assert first_frame_kept.precision == 0.75  # no first-frame replacement in RGBT234's toolkit


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: rgbt([np.zeros((2, 4))], [np.ones((3, 4))]), "preds has 2 rows for 3 ground-truth frames"),
        (lambda: rgbt([np.ones((2, 4))], [np.ones((2, 4))] * 2), "preds and gts hold 1 and 2 sequences"),
        (lambda: rgbt([np.ones((2, 4))], [np.ones((2, 4))], [np.ones((2, 4))]), "LasHeR scores against one"),
        (lambda: rgbt([np.ones((2, 4))], [np.ones((2, 4))], convention="rgbt234"), "pass gts_aux"),
        (lambda: rgbt([np.ones((2, 4))], [np.ones((2, 4))], [np.ones((3, 4))], "rgbt234"), "must pair up"),
        (lambda: rgbt([np.ones((2, 4))], [np.ones((2, 4))], convention="gtot"), "unknown convention 'gtot'"),
        (lambda: rgbt([np.ones((2, 3))], [np.ones((2, 4))]), r"preds\[0\] must be an N x 4"),
        (lambda: rgbt(np.ones((2, 4)), [np.ones((2, 4))]), r"wrap a single sequence as \[preds\]"),
        (lambda: rgbt([], []), "at least one sequence"),
    ],
)
def test_bad_input(call, message):
    with pytest.raises(FusionAdapterError, match=message):
        call()


def test_parity_with_the_rgbt_toolkit():
    metrics = pytest.importorskip("rgbt.metrics.metrics")
    rng = np.random.default_rng(0)
    for _ in range(6):
        names, preds, visible, infrared = [], [], [], []
        for index in range(3):
            n = int(rng.integers(5, 30))
            gt = np.round(np.c_[rng.uniform(0, 80, n), rng.uniform(0, 60, n), rng.uniform(1, 40, (n, 2))])
            gt[rng.random(n) < 0.15] = 0
            gt[rng.random(n) < 0.05, 0] = 0
            pred = gt + rng.normal(0, 6, gt.shape)
            pred[rng.random(n) < 0.1, 2] = -1
            pred[rng.random(n) < 0.05] = math.nan
            names.append(f"s{index}")
            preds.append(np.concatenate([pred, rng.uniform(0, 50, (int(rng.integers(0, 3)), 4))]))
            visible.append(gt)
            infrared.append(gt + np.round(rng.normal(0, 2, gt.shape)))

        def results(names=names, preds=preds):  # the toolkit's loader: float32 rows, rounded (the metrics edit them)
            return {k: list(np.round(p.astype(np.float32))) for k, p in zip(names, preds)}

        single = {k: list(g.astype(np.float32)) for k, g in zip(names, visible)}
        both = {k: {"visible": list(v.astype(np.float32)), "infrared": list(i.astype(np.float32))}
                for k, v, i in zip(names, visible, infrared)}  # fmt: skip
        with np.errstate(all="ignore"):
            pr, pr_curves = metrics.PR_LasHeR()(single, results(), names)
            npr, npr_curves = metrics.NPR()(single, results(), names)
            sr, sr_curves = metrics.SR_LasHeR()(single, results(), names)
            mpr, mpr_curves = metrics.MPR()(both, results(), names)
            msr, msr_curves = metrics.MSR()(both, results(), names)
        lasher = rgbt(preds, visible, convention="lasher")
        assert (lasher.precision, lasher.norm_precision) == pytest.approx((pr, npr), abs=1e-12)
        assert lasher.success == pytest.approx(sr, abs=1e-12)
        np.testing.assert_array_equal(lasher.sequence_precision, pr_curves)
        np.testing.assert_array_equal(lasher.sequence_norm_precision, npr_curves)
        np.testing.assert_array_equal(lasher.sequence_success, sr_curves)
        rgbt234 = rgbt(preds, visible, infrared, convention="rgbt234")
        assert (rgbt234.precision, rgbt234.success) == pytest.approx((mpr, msr), abs=1e-12)
        np.testing.assert_array_equal(rgbt234.sequence_precision, mpr_curves)
        np.testing.assert_array_equal(rgbt234.sequence_success, msr_curves)


# scoring result folders and the command line


def write_rgbt_benchmark(root, kind):
    """One 3-frame sequence in LasHeR's (init.txt) or RGBT234's (visible.txt + infrared.txt) layout."""
    sequence = root / "seqA"
    (sequence / "visible").mkdir(parents=True)
    (sequence / "infrared").mkdir()
    for i in range(1, 4):
        names = (f"v{i:06d}.jpg", f"i{i:06d}.jpg") if kind == "lasher" else (f"{i:05d}v.jpg", f"{i:05d}i.jpg")
        cv2.imwrite(str(sequence / "visible" / names[0]), np.zeros((24, 32, 3), np.uint8))
        cv2.imwrite(str(sequence / "infrared" / names[1]), np.zeros((24, 32), np.uint8))
    boxes = "2,3,10,8\n0,0,0,0\n4,3,10,8\n"
    if kind == "lasher":
        (sequence / "init.txt").write_text(boxes)
    else:
        (sequence / "visible.txt").write_text(boxes)
        (sequence / "infrared.txt").write_text("2,3,10,8\n0,0,0,0\n30,3,10,8\n")
    return root


@pytest.mark.parametrize("kind", ["lasher", "rgbt234"])
def test_cli_rgbt(tmp_path, capsys, kind):
    root = write_rgbt_benchmark(tmp_path / kind, kind)
    boxes = np.array([[2, 3, 10, 8], [9, 9, 4, 4], [30, 3, 10, 8]], float)  # frame 2 is on the infrared box only
    write_results(tmp_path / "mine", "seqA", boxes, [0.0] * 3)
    evaluation = evaluate_rgbt(load_dataset(kind, root), {"mine": tmp_path / "mine"}, convention=kind)
    # frame 1: LasHeR counts its 0,0,0,0 ground truth as a hit; RGBT234 measures to that box (15.6 px, a hit too)
    expected = {"PR": 2 / 3, "NPR": 2 / 3} if kind == "lasher" else {"MPR": 1.0}
    assert {k: v for k, v in evaluation["mine"].as_dict().items() if k in expected} == pytest.approx(expected)
    parser = argparse.ArgumentParser()
    eval_cli.add_arguments(parser)
    args = parser.parse_args(["--dataset-root", str(root), "--dataset", kind, "--results", str(tmp_path / "mine"),
                              "--metric", kind, "--out", str(tmp_path / "report"), "--per-sequence"])  # fmt: skip
    assert eval_cli.run(args) == 0
    output = capsys.readouterr().out
    header = "| Tracker | PR | NPR | SR | Sequences |" if kind == "lasher" else "| Tracker | MPR | MSR | Sequences |"
    assert header in (tmp_path / "report" / "summary.md").read_text() and "seqA" in output
    plots = {p.name for p in (tmp_path / "report").glob("*.png")}
    assert plots == ({"precision.png", "success.png"} | ({"norm_precision.png"} if kind == "lasher" else set()))


def test_cli_rgbt234_needs_the_infrared_ground_truth(tmp_path, capsys):
    root = write_rgbt_benchmark(tmp_path / "lasher", "lasher")
    write_results(tmp_path / "mine", "seqA", np.array([[2, 3, 10, 8]] * 3, float), [0.0] * 3)
    from fusion_adapter.cli import main

    command = ["eval", "--dataset-root", str(root), "--dataset", "lasher", "--results", str(tmp_path / "mine")]
    assert main([*command, "--metric", "rgbt234"]) == 1
    assert "no infrared ground truth (meta['gt_aux'])" in capsys.readouterr().err
