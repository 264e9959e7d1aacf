"""Long-term tracking precision, recall and F-score, computed as the VOT toolkit's long-term analysis does.

The VOT toolkit (``vot-toolkit``, ``vot.analysis.longterm``: ``determine_thresholds``,
``compute_tpr_curves`` and the ``pr_curve`` / ``f_curve`` / ``average_tpr`` analyses) scores a tracker that
reports a box and a confidence on every frame:

- thresholds: every sequence's confidences (NaN left out) sorted from high to low; with more than
  ``resolution - 2`` of them, ``resolution - 2`` are picked at the indices
  ``round(linspace(d, n - d, resolution - 2))`` with ``d = floor(n / (resolution - 2))``, else all of them
  (ties are kept, as the toolkit keeps them: a repeated threshold repeats a curve point); then +inf first
  and -inf last;
- per sequence and threshold t, the frames with confidence >= t are the ones the tracker reports:
  Pr(t) = mean IoU over them (absent-target frames included, where a box scores 0), 1 when there are none;
  Re(t) = sum of those IoUs / number of frames where the target is visible;
- the curves are averaged over sequences with equal weight; F(t) = 2 Pr Re / (Pr + Re) and the scores
  are Pr, Re, F at the first threshold where F is largest.

IoU is the toolkit's raster overlap: coordinates rounded to whole pixels, a box covering the pixels
x .. x+w-1, and, when the image sizes are given (the toolkit's default ``bounded``), only the pixels
inside the image counted. A NaN row is an empty region (target absent in the ground truth, no box in
the prediction): two empty regions overlap 1, an empty and a box 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import FusionAdapterError
from .metrics import iou_pixel_inclusive

FIRST_FRAME_RULES: tuple[str, ...] = ("keep", "vot")

ArrayLike = np.ndarray | Sequence[Sequence[float]] | Sequence[float]


@dataclass(frozen=True, eq=False)
class LongTermResult:
    """Long-term scores (fractions in [0, 1], as the VOT toolkit reports them) and their curves.

    ``thresholds`` run from +inf down to -inf; the curves hold one value per threshold. The
    ``sequence_*`` arrays are S x T (one row per sequence); a sequence whose target is never visible has
    a NaN recall row and is left out of the recall average.
    """

    precision: float
    recall: float
    fscore: float
    threshold: float
    thresholds: np.ndarray
    precision_curve: np.ndarray
    recall_curve: np.ndarray
    fscore_curve: np.ndarray
    sequence_precision: np.ndarray
    sequence_recall: np.ndarray
    num_sequences: int
    first_frame: str = "keep"

    @property
    def best_index(self) -> int:
        """Index of the chosen threshold in ``thresholds`` (the first where F is largest)."""
        return int(np.argmax(self.fscore_curve))

    def as_dict(self) -> dict[str, float]:
        """The headline numbers, e.g. for a table row."""
        return {"precision": self.precision, "recall": self.recall, "fscore": self.fscore, "threshold": self.threshold}


def longterm_thresholds(confidences: Sequence[ArrayLike] | np.ndarray, resolution: int = 100) -> np.ndarray:
    """The toolkit's thresholds: all sequences' confidences subsampled to ``resolution`` values, +inf and -inf."""
    _check_resolution(resolution)
    scores = np.concatenate([np.asarray(c, dtype=np.float64).reshape(-1) for c in confidences] or [np.empty(0)])
    scores = np.sort(scores[~np.isnan(scores)])[::-1]
    inner = resolution - 2
    if len(scores) > inner:
        delta = len(scores) // inner
        scores = scores[np.round(np.linspace(delta, len(scores) - delta, num=inner)).astype(int)]
    return np.concatenate([[math.inf], scores, [-math.inf]])


def longterm(
    preds: Sequence[ArrayLike],
    confidences: Sequence[ArrayLike],
    gts: Sequence[ArrayLike],
    image_sizes: Sequence[tuple[int, int]] | None = None,
    resolution: int = 100,
    *,
    first_frame: Literal["keep", "vot"] = "keep",
) -> LongTermResult:
    """Tracking precision, recall and F-score over a list of sequences, as the VOT toolkit computes them.

    ``preds`` and ``gts``: one N x 4 array (x, y, w, h) per sequence, NaN rows meaning no box / target
    absent; ``confidences``: one length-N array per sequence (NaN: the frame is never reported);
    ``image_sizes``: one ``(width, height)`` per sequence, bounding the IoU by the image (the toolkit's
    default), or None for unbounded boxes. ``first_frame="vot"`` scores frame 0 as the toolkit stores it
    (an initialisation marker, an empty region, at the confidence the tracker reported: a miss), while
    ``"keep"`` (default) scores the given row, usually the initial box. Where the toolkit divides by
    zero (a sequence without a visible frame) that sequence is left out of the recall average, and F is
    0 where Pr + Re = 0. Quirks of the toolkit's rasteriser are not reproduced: regions whose joint bounding
    box is one pixel wide or tall score 1 there, and 0 when that happens after clipping to the image; unbounded,
    boxes reaching negative coordinates lose rows or columns there. Here they get their true overlap.
    """
    _check_resolution(resolution)
    if first_frame not in FIRST_FRAME_RULES:
        raise FusionAdapterError(f"first_frame must be one of {', '.join(FIRST_FRAME_RULES)}, got {first_frame!r}")
    sequences = _checked_sequences(preds, confidences, gts, image_sizes)
    if first_frame == "vot":
        for pred, _, _, _ in sequences:
            pred[0] = np.nan
    thresholds = longterm_thresholds([confidence for _, confidence, _, _ in sequences], resolution)
    precision_rows, recall_rows = [], []
    for pred, confidence, gt, size in sequences:
        overlaps = vot_overlaps(pred, gt, size)
        with np.errstate(invalid="ignore"):
            reported = confidence[:, None] >= thresholds[None, :]
        count = reported.sum(0)
        total = (overlaps[:, None] * reported).sum(0)
        with np.errstate(invalid="ignore", divide="ignore"):
            precision_rows.append(np.where(count > 0, total / np.maximum(count, 1), 1.0))
        visible = int((~np.isnan(gt).any(1)).sum())
        recall_rows.append(total / visible if visible else np.full(len(thresholds), np.nan))
    sequence_precision = np.stack(precision_rows)
    sequence_recall = np.stack(recall_rows)
    has_target = ~np.isnan(sequence_recall[:, 0])
    if not has_target.any():
        raise FusionAdapterError(
            "no sequence has a frame where the target is visible (every ground-truth row is NaN), so recall "
            "is undefined; score at least one sequence with the target in view"
        )
    precision = sequence_precision.mean(0)
    recall = sequence_recall[has_target].mean(0)
    denominator = precision + recall
    with np.errstate(invalid="ignore", divide="ignore"):
        fscore = np.where(denominator > 0, 2 * precision * recall / np.where(denominator > 0, denominator, 1), 0.0)
    best = int(np.argmax(fscore))
    return LongTermResult(
        precision=float(precision[best]),
        recall=float(recall[best]),
        fscore=float(fscore[best]),
        threshold=float(thresholds[best]),
        thresholds=thresholds,
        precision_curve=precision,
        recall_curve=recall,
        fscore_curve=fscore,
        sequence_precision=sequence_precision,
        sequence_recall=sequence_recall,
        num_sequences=len(sequences),
        first_frame=first_frame,
    )


def vot_overlaps(pred: np.ndarray, gt: np.ndarray, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Per-frame overlap of N x 4 boxes as the VOT toolkit rasterises them (see the module docstring)."""
    pred, gt = _boxes(pred, "pred"), _boxes(gt, "gt")
    if len(pred) != len(gt):
        raise FusionAdapterError(f"pred has {len(pred)} rows and gt {len(gt)}; give one box per frame in each")
    pred_empty = np.isnan(pred).any(1)
    gt_empty = np.isnan(gt).any(1)
    a = _pixel_box(pred, image_size)
    b = _pixel_box(gt, image_size)
    with np.errstate(invalid="ignore", divide="ignore"):
        overlap = iou_pixel_inclusive(a, b)
    overlap = np.nan_to_num(overlap, nan=0.0)
    overlap[pred_empty | gt_empty] = 0.0
    overlap[pred_empty & gt_empty] = 1.0
    return overlap


def _pixel_box(boxes: np.ndarray, image_size: tuple[int, int] | None) -> np.ndarray:
    """Round to whole pixels (the toolkit rounds x, y, w, h) and clip the pixel range to the image."""
    rounded = np.round(np.nan_to_num(boxes, nan=0.0))
    left, top = rounded[:, 0], rounded[:, 1]
    right, bottom = left + rounded[:, 2] - 1, top + rounded[:, 3] - 1
    if image_size is not None:
        width, height = image_size
        left, top = np.maximum(left, 0), np.maximum(top, 0)
        right, bottom = np.minimum(right, width - 1), np.minimum(bottom, height - 1)
    w = np.maximum(right - left + 1, 0)
    h = np.maximum(bottom - top + 1, 0)
    return np.stack([left, top, w, h], axis=1)


def _check_resolution(resolution: int) -> None:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 4:
        raise FusionAdapterError(
            f"resolution must be an integer >= 4 (the number of thresholds, +inf and -inf included; the toolkit's "
            f"subsampling fails below 4), got {resolution!r}"
        )


def _as_list(value: object, name: str, single_ndim: int) -> list:
    """``value`` as a list of per-sequence entries; one sequence's array on its own (``single_ndim``) is refused."""
    if isinstance(value, np.ndarray) and value.ndim == single_ndim and value.dtype != object:
        raise FusionAdapterError(
            f"{name} must be a list with one array per sequence, got one array of shape {value.shape}; "
            f"wrap a single sequence as [{name}]"
        )
    try:
        return list(value)  # type: ignore[call-overload]
    except TypeError:
        kind = type(value).__name__
        raise FusionAdapterError(f"{name} must be a list with one array per sequence, got {kind}") from None


def _checked_sequences(
    preds: Sequence[ArrayLike],
    confidences: Sequence[ArrayLike],
    gts: Sequence[ArrayLike],
    image_sizes: Sequence[tuple[int, int]] | None,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int] | None]]:
    pred_list, confidence_list, gt_list = (
        _as_list(preds, "preds", 2), _as_list(confidences, "confidences", 1), _as_list(gts, "gts", 2)
    )  # fmt: skip
    if not gt_list:
        raise FusionAdapterError("longterm needs at least one sequence: gts is empty")
    if not len(pred_list) == len(confidence_list) == len(gt_list):
        raise FusionAdapterError(
            f"preds, confidences and gts hold {len(pred_list)}, {len(confidence_list)} and {len(gt_list)} sequences; "
            "give one entry per sequence in each"
        )
    sizes: list[tuple[int, int] | None] = [None] * len(gt_list)
    if image_sizes is not None:
        size_list = _as_list(image_sizes, "image_sizes", 1)
        if len(size_list) != len(gt_list):
            raise FusionAdapterError(
                f"image_sizes has {len(size_list)} entries for {len(gt_list)} sequences; give one (width, height) each"
            )
        sizes = [_image_size(size, index) for index, size in enumerate(size_list)]
    checked = []
    for index, (pred, confidence, gt) in enumerate(zip(pred_list, confidence_list, gt_list)):
        pred_array = _boxes(pred, f"preds[{index}]")
        gt_array = _boxes(gt, f"gts[{index}]")
        confidence_array = np.array(confidence, dtype=np.float64)
        if confidence_array.ndim > 1 and confidence_array.size == len(confidence_array):
            confidence_array = confidence_array.reshape(-1)
        if confidence_array.ndim != 1:
            raise FusionAdapterError(
                f"confidences[{index}] must hold one score per frame (shape (N,)), got shape {confidence_array.shape}"
            )
        if len(gt_array) == 0:
            raise FusionAdapterError(f"sequence {index} has no frames: gts[{index}] is empty")
        if not len(pred_array) == len(confidence_array) == len(gt_array):
            raise FusionAdapterError(
                f"sequence {index}: preds has {len(pred_array)} rows, confidences {len(confidence_array)} and gts "
                f"{len(gt_array)}; give one box and one score per ground-truth frame"
            )
        checked.append((pred_array, confidence_array, gt_array, sizes[index]))
    return checked


def _boxes(value: ArrayLike, name: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FusionAdapterError(f"{name} must be an N x 4 array of numbers (x, y, w, h)") from None
    if array.size == 0:
        return array.reshape(0, 4)
    if array.ndim != 2 or array.shape[1] != 4:
        hint = " (one sequence's boxes? give a list with one N x 4 array per sequence)" * (array.ndim == 1)
        raise FusionAdapterError(f"{name} must be an N x 4 array of x, y, w, h rows, got shape {array.shape}{hint}")
    return array


def _image_size(size: object, index: int) -> tuple[int, int]:
    try:
        width, height = (float(v) for v in size)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise FusionAdapterError(f"image_sizes[{index}] must be (width, height), got {size!r}") from None
    if not (width > 0 and height > 0 and width == int(width) and height == int(height)):
        raise FusionAdapterError(f"image_sizes[{index}] must be positive whole pixels (width, height), got {size!r}")
    return int(width), int(height)
