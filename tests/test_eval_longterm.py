"""fa.eval.longterm (VOT long-term precision / recall / F-score), confidence files and ``eval --metric longterm``."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from fusion_adapter.data import load_totb
from fusion_adapter.errors import FusionAdapterError
from fusion_adapter.eval import cli as eval_cli
from fusion_adapter.eval import (
    confidence_path,
    evaluate_longterm,
    longterm,
    read_confidences,
    run_tracker,
    write_results,
)
from fusion_adapter.eval.longterm import longterm_thresholds, vot_overlaps
from tests.helpers import make_totb

NAN = [math.nan] * 4
GT = [0, 0, 10, 10]
HALF = [0, 0, 10, 5]  # IoU 1/2 with GT
SHIFTED = [5, 0, 10, 10]  # IoU 1/3 (pixel-inclusive: 50 shared pixels of 150)
FAR = [30, 30, 5, 5]  # IoU 0


def two_sequences():
    """A: 5 frames, frame 3 absent (a box there scores 0), a confidence tie at 0.5; B: 4 frames, no box on the last."""
    preds = [np.array([GT, HALF, SHIFTED, FAR, GT], float), np.array([GT, GT, HALF, NAN], float)]
    gts = [np.array([GT, GT, GT, NAN, GT], float), np.array([GT, GT, GT, GT], float)]
    confidences = [np.array([1.0, 0.8, 0.5, 0.5, 0.2]), np.array([1.0, 0.9, 0.5, 0.1])]
    return preds, confidences, gts


def test_hand_computed_curves_and_scores():
    result = longterm(*two_sequences())
    # all nine confidences (fewer than resolution - 2), ties kept, between +inf and -inf
    assert result.thresholds.tolist() == [math.inf, 1, 1, 0.9, 0.8, 0.5, 0.5, 0.5, 0.2, 0.1, -math.inf]
    # per threshold: A's and B's Pr / Re (A has 4 visible frames, B 4), averaged
    a_pr = [1, 1, 1, 1, 0.75, 11 / 24, 11 / 24, 11 / 24, 17 / 30, 17 / 30, 17 / 30]
    a_re = [0, 0.25, 0.25, 0.25, 0.375, 11 / 24, 11 / 24, 11 / 24, 17 / 24, 17 / 24, 17 / 24]
    b_pr = [1, 1, 1, 1, 1, 5 / 6, 5 / 6, 5 / 6, 5 / 6, 0.625, 0.625]
    b_re = [0, 0.25, 0.25, 0.5, 0.5, 0.625, 0.625, 0.625, 0.625, 0.625, 0.625]
    np.testing.assert_allclose(result.sequence_precision, [a_pr, b_pr])
    np.testing.assert_allclose(result.sequence_recall, [a_re, b_re])
    np.testing.assert_allclose(result.precision_curve, (np.array(a_pr) + b_pr) / 2)
    np.testing.assert_allclose(result.recall_curve, (np.array(a_re) + b_re) / 2)
    assert result.fscore_curve[0] == 0  # Pr 1, Re 0 at +inf
    assert result.threshold == 0.2 and result.best_index == 8
    assert result.precision == pytest.approx(0.7) and result.recall == pytest.approx(2 / 3)
    assert result.fscore == pytest.approx(2 * 0.7 * (2 / 3) / (0.7 + 2 / 3))
    assert result.num_sequences == 2 and set(result.as_dict()) == {"precision", "recall", "fscore", "threshold"}


def test_absent_target_and_empty_predictions():
    present = (np.array([GT, GT], float), np.array([1.0, 1.0]), np.array([GT, GT], float))
    boxes_on_absent = (np.array([GT, GT], float), np.array([0.5, 0.5]), np.array([NAN, NAN]))
    result = longterm(*zip(present, boxes_on_absent))
    assert result.thresholds.tolist() == [math.inf, 1, 1, 0.5, 0.5, -math.inf]
    assert np.isnan(result.sequence_recall[1]).all()  # never visible: left out of the recall average
    np.testing.assert_allclose(result.sequence_precision[1], [1, 1, 1, 0, 0, 0])  # a box on an absent frame: 0
    np.testing.assert_allclose(result.recall_curve, result.sequence_recall[0])
    assert (result.fscore, result.threshold) == (1.0, 1.0)
    no_box = (np.array([NAN, NAN]), np.array([0.5, 0.5]), np.array([NAN, NAN]))
    np.testing.assert_allclose(longterm(*zip(present, no_box)).sequence_precision[1], 1.0)  # empty on empty: 1
    with pytest.raises(FusionAdapterError, match="no sequence has a frame where the target is visible"):
        longterm(*zip(boxes_on_absent))


def test_nan_confidence_never_reported_and_first_frame_rule():
    pred, gt = np.array([GT, GT], float), np.array([GT, GT], float)
    result = longterm([pred], [np.array([1.0, math.nan])], [gt])
    assert result.thresholds.tolist() == [math.inf, 1, -math.inf]
    assert result.recall_curve[-1] == 0.5  # the NaN frame is not reported even at -inf
    assert longterm([pred], [[1.0, 1.0]], [gt]).fscore == 1.0
    vot = longterm([pred], [[1.0, 1.0]], [gt], first_frame="vot")  # frame 0: the toolkit's empty init marker
    assert (vot.precision, vot.recall, vot.fscore, vot.first_frame) == (0.5, 0.5, 0.5, "vot")


def test_image_bounds_and_rounding():
    gt = np.array([GT, GT, NAN], float)
    pred = np.array([[-10, 0, 20, 10], [0.4, 0.2, 10.4, 9.6], [40, 40, 5, 5]], float)
    np.testing.assert_allclose(vot_overlaps(pred, gt), [0.5, 1, 0])
    np.testing.assert_allclose(vot_overlaps(pred, gt, (10, 10)), [1, 1, 0])  # clipped to the 10 x 10 image
    bounded = longterm([pred], [[1, 1, 1]], [gt], image_sizes=[(10, 10)])
    unbounded = longterm([pred], [[1, 1, 1]], [gt])
    assert bounded.recall == 1 and unbounded.recall == 0.75
    # a prediction outside the image and a ground truth outside it cover no pixel: overlap 0
    assert vot_overlaps(np.array([[20, 20, 5, 5]], float), np.array([[20, 20, 5, 5]], float), (10, 10)) == 0


def test_threshold_subsampling():
    scores = [np.arange(10, dtype=float), [math.nan]]
    # 10 scores, 3 inner thresholds: d = 3, indices round(linspace(3, 7, 3)) = 3, 5, 7 of 9..0
    assert longterm_thresholds(scores, resolution=5).tolist() == [math.inf, 6, 4, 2, -math.inf]
    assert len(longterm_thresholds([np.linspace(0, 1, 1000)])) == 100


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: longterm([np.zeros((3, 4))], [np.ones(2)], [np.zeros((3, 4))]), r"sequence 0: preds has 3 rows, conf"),
        (lambda: longterm([np.zeros((3, 4))], [np.ones(3)], [np.zeros((3, 4))] * 2), "hold 1, 1 and 2 sequences"),
        (lambda: longterm([np.zeros((3, 5))], [np.ones(3)], [np.zeros((3, 4))]), r"preds\[0\] must be an N x 4"),
        (lambda: longterm(np.zeros((3, 4)), [np.ones(3)], [np.zeros((3, 4))]), r"wrap a single sequence as \[preds\]"),
        (lambda: longterm([np.zeros((2, 4))], [np.ones((2, 2))], [np.zeros((2, 4))]), "one score per frame"),
        (lambda: longterm([np.zeros((0, 4))], [[]], [np.zeros((0, 4))]), "sequence 0 has no frames"),
        (lambda: longterm([], [], []), "at least one sequence"),
        (lambda: longterm([[GT]], [[1]], [[GT]], image_sizes=[(10, 10)] * 2), "image_sizes has 2 entries"),
        (lambda: longterm([[GT]], [[1]], [[GT]], image_sizes=[(0, 10)]), "positive whole pixels"),
        (lambda: longterm([[GT]], [[1]], [[GT]], resolution=3), "resolution must be an integer >= 4"),
        (lambda: longterm([[GT]], [[1]], [[GT]], first_frame="drop"), "first_frame must be one of keep, vot"),
    ],
)
def test_bad_input(call, message):
    with pytest.raises(FusionAdapterError, match=message):
        call()


def _random_case(rng, n_sequences):
    preds, confidences, gts, sizes = [], [], [], []
    for _ in range(n_sequences):
        n = int(rng.integers(5, 30))
        gt = np.c_[rng.uniform(0, 50, n), rng.uniform(0, 30, n), rng.uniform(2.6, 30, n), rng.uniform(2.6, 20, n)]
        pred = gt + rng.normal(0, 4, gt.shape)
        pred[:, :2], pred[:, 2:] = np.abs(pred[:, :2]), np.abs(pred[:, 2:]) + 2.6  # no one-pixel regions
        gt[rng.random(n) < 0.2] = math.nan
        gt[0] = [10, 10, 10, 10]
        pred[rng.random(n) < 0.1] = math.nan
        confidence = np.round(rng.random(n), 1)  # ties
        confidence[rng.random(n) < 0.05] = math.nan
        preds.append(pred)
        confidences.append(confidence)
        gts.append(gt)
        sizes.append((60, 40))
    return preds, confidences, gts, sizes


def test_parity_with_the_vot_toolkit():
    toolkit = pytest.importorskip("vot.analysis.longterm")
    from vot.region import Special, calculate_overlaps
    from vot.region.shapes import Rectangle

    class Sequence:  # what compute_tpr_curves reads of a VOT sequence
        def __init__(self, regions, size):
            self.regions, self.size = regions, size

        def groundtruth(self):
            return self.regions

    def regions(boxes):
        return [Special(0) if np.isnan(row).any() else Rectangle(*row) for row in boxes]

    rng = np.random.default_rng(3)
    for trial in range(8):
        preds, confidences, gts, sizes = _random_case(rng, 3)
        bounded = trial % 2 == 0
        resolution = (5, 10, 100, 100)[trial % 4]
        ours = longterm(preds, confidences, gts, sizes if bounded else None, resolution)
        thresholds = toolkit.determine_thresholds(np.concatenate(confidences).tolist(), resolution)
        assert ours.thresholds.tolist() == thresholds
        curves = [
            toolkit.compute_tpr_curves(regions(p), c.tolist(), Sequence(regions(g), s), thresholds, bounded=bounded)
            for p, c, g, s in zip(preds, confidences, gts, sizes)
        ]
        precision, recall = np.mean([c[0] for c in curves], 0), np.mean([c[1] for c in curves], 0)
        np.testing.assert_allclose(ours.precision_curve, precision, atol=1e-12)
        np.testing.assert_allclose(ours.recall_curve, recall, atol=1e-12)
        fscore = [2 * p * r / (p + r) if p + r else 0.0 for p, r in zip(precision, recall)]  # f_curve, beta 1
        best = fscore.index(max(fscore))  # average_tpr takes the first maximum
        assert ours.best_index == best and ours.fscore == pytest.approx(fscore[best], abs=1e-12)
        assert (ours.precision, ours.recall) == pytest.approx((precision[best], recall[best]), abs=1e-12)
        overlaps = calculate_overlaps(regions(preds[0]), regions(gts[0]), sizes[0] if bounded else None)
        np.testing.assert_allclose(vot_overlaps(preds[0], gts[0], sizes[0] if bounded else None), overlaps)


# confidence files: runner, writer, reader


class ScoringTracker:
    """Follows the ground truth it is handed at construction, with a given score per frame."""

    def __init__(self, outputs):
        self.outputs = outputs

    def initialize(self, image, box):
        self.frame = 0

    def track(self, image):
        self.frame += 1
        return self.outputs[self.frame]


def test_runner_writes_confidences(tmp_path):
    dataset = load_totb(make_totb(tmp_path / "totb", classes=("Beaker",), per_class=2, n=4))
    box = (2.0, 3.0, 10.0, 8.0)
    outputs = [None, (box, 0.25), (box, np.float32(0.5)), box]  # a bare box scores 1, as the VOT server replies
    summary = run_tracker(lambda: ScoringTracker(outputs), dataset, tmp_path / "out", progress=False)
    assert summary.tracked == ["Beaker_1", "Beaker_2"]
    path = confidence_path(tmp_path / "out", "Beaker_1")
    assert path.name == "Beaker_1_confidence.txt" and read_confidences(path).tolist() == [1.0, 0.25, 0.5, 1.0]
    assert not list((tmp_path / "out").glob(".*.tmp"))  # written atomically
    write_results(tmp_path / "out", "Beaker_1", dataset[0].gt_boxes, [0.0] * 4)  # no confidences: stale one goes
    assert not path.exists()
    with pytest.raises(FusionAdapterError, match="3 confidences for 4 boxes"):
        write_results(tmp_path / "out", "Beaker_1", dataset[0].gt_boxes, [0.0] * 4, confidences=[1, 1, 1])
    bad = ScoringTracker([None, (box, "high"), (box, 1), (box, 1)])
    with pytest.raises(TypeError, match="returned the score 'high' on frame 1 of Beaker_1"):
        run_tracker(bad, dataset, tmp_path / "bad", progress=False)


def test_read_confidences_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"rerun the tracker .* <sequence>_confidence\.txt"):
        read_confidences(tmp_path / "a_confidence.txt")
    (tmp_path / "b.txt").write_text("1.0\n\n0.5\n")
    with pytest.raises(FusionAdapterError, match=r"b\.txt:2: empty line"):
        read_confidences(tmp_path / "b.txt")
    (tmp_path / "c.txt").write_text("1.0\nhigh\n")
    with pytest.raises(FusionAdapterError, match=r"c\.txt:2: not a number: 'high'"):
        read_confidences(tmp_path / "c.txt")
    (tmp_path / "d.txt").write_text("1\nnan\n0.5\n\n")
    assert np.array_equal(read_confidences(tmp_path / "d.txt"), [1, math.nan, 0.5], equal_nan=True)


# scoring result folders and the command line


@pytest.fixture()
def results(tmp_path):
    """TOTB layout, 4 sequences of 4 frames, frames 1 and 2 absent; an oracle and a half-failing result set."""
    dataset = load_totb(make_totb(tmp_path / "totb", classes=("Beaker", "Bulb"), per_class=2, n=4))
    oracle, half = tmp_path / "oracle", tmp_path / "half"
    scores = [1.0, 0.2, 0.2, 0.9]
    for sequence in dataset:
        write_results(oracle, sequence.name, sequence.gt_boxes, [0.01] * 4, confidences=scores)
        boxes = sequence.gt_boxes.copy()
        if sequence.class_name == "Bulb":
            boxes[1:] = [300, 300, 5, 5]
        write_results(half, sequence.name, boxes, [0.01] * 4, confidences=scores)
    return dataset, oracle, half, tmp_path


def test_evaluate_longterm(results):
    dataset, oracle, half, _ = results
    evaluation = evaluate_longterm(dataset, {"oracle": oracle, "half": half})
    assert evaluation.metric == "longterm" and evaluation.sequences == dataset.names
    assert evaluation["oracle"].as_dict() == {"precision": 1.0, "recall": 1.0, "fscore": 1.0, "threshold": 0.9}
    # half: Beaker as the oracle; Bulb hits frame 0 only. At 0.9 (frames 0 and 3 reported): Pr = Re = 0.75
    assert (evaluation["half"].precision, evaluation["half"].recall, evaluation["half"].fscore) == (0.75, 0.75, 0.75)
    vot = evaluate_longterm(dataset, {"oracle": oracle}, first_frame="vot")
    assert (vot["oracle"].fscore, vot["oracle"].threshold) == (0.5, 0.9)
    with pytest.raises(FusionAdapterError, match="no result set 'other'"):
        evaluation["other"]
    confidence_path(half, "Bulb_2").write_text("1\n1\n")
    with pytest.raises(FusionAdapterError, match=r"Bulb_2_confidence\.txt has 2 scores but Bulb_2\.txt has 4 boxes"):
        evaluate_longterm(dataset, {"half": half})


def test_cli_longterm(results, capsys):
    _, oracle, half, tmp_path = results
    parser = argparse.ArgumentParser()
    eval_cli.add_arguments(parser)
    args = parser.parse_args(
        ["--dataset-root", str(tmp_path / "totb"), "--results", f"oracle={oracle}", str(half), "--metric", "longterm",
         "--out", str(tmp_path / "report"), "--per-sequence"]
    )  # fmt: skip
    assert eval_cli.run(args) == 0
    output = capsys.readouterr().out
    assert "VOT long-term precision / recall / F-score" in output and "0.750" in output and "1.000" in output
    assert "Bulb_2" in output  # the per-sequence table
    report = tmp_path / "report"
    assert "| Tracker | Pr | Re | F | Threshold | Sequences |" in (report / "summary.md").read_text()
    assert (report / "summary.csv").read_text().splitlines()[2] == "half,0.75,0.75,0.75,0.9,4"
    assert (report / "precision_recall.png").stat().st_size > 0 and (report / "sequences.csv").is_file()
    confidence_path(half, "Beaker_1").unlink()
    from fusion_adapter.cli import main

    code = main(["eval", "--dataset-root", str(tmp_path / "totb"), "--results", str(half), "--metric", "longterm"])
    assert code == 1 and "Beaker_1_confidence.txt does not exist" in capsys.readouterr().err
    wrong = parser.parse_args(["--dataset-root", str(tmp_path / "totb"), "--results", str(oracle), "--metric",
                               "longterm", "--exclude-invalid-frames"])  # fmt: skip
    with pytest.raises(SystemExit):
        eval_cli.run(wrong)
