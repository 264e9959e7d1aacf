"""One-pass evaluation (OPE) metrics: success, precision and normalized precision.

Three conventions, by name, so numbers can be compared with published tables:

- ``"pytracking"`` (default): pytracking's analysis code. Pixel-inclusive boxes (corners at x+w-1,
  centres at x+(w-1)/2); a ground-truth frame is valid when its width and height are > 0 and the
  target is visible; a zero-size prediction takes the previous frame's box; a NaN or negative-size
  prediction is an error; results are cut or zero-padded to the ground truth's length; the first
  frame's prediction is the ground truth. Invalid frames get IoU -1 and centre error +inf (failures).
  Their normalised centre error is -1, a hit in NPRE, when the ground-truth box is degenerate, and
  +inf when the target is marked absent (as pytracking scores TOTB and LaSOT).
- ``"got10k"``: the got10k toolkit's OTB/LaSOT experiments. Continuous boxes (corners at x+w), results
  and ground truth cut to the shorter length, NaN ground-truth rows dropped, NaN predictions fail.
- ``"lasot"``: the LaSOT MATLAB toolkit. Absent frames are dropped; NaN or non-positive predictions take
  the previous box; a ground-truth row is usable only when all four numbers are > 0 (otherwise IoU -1,
  centre errors -1); NPRE is the mean of its curve over 0..0.5.

Every convention averages per-sequence curves with equal weight; AUC is the mean of the success
curve, precision is read at 20 px and normalized precision at 0.2 (LaSOT: the curve's mean).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import FusionAdapterError

CONVENTIONS: tuple[str, ...] = ("pytracking", "got10k", "lasot")
SUCCESS_THRESHOLDS: np.ndarray = np.linspace(0.0, 1.0, 21)
PRECISION_THRESHOLDS: np.ndarray = np.arange(0, 51, dtype=np.float64)
NORM_PRECISION_THRESHOLDS: np.ndarray = np.arange(0, 51, dtype=np.float64) / 100.0
PRECISION_INDEX = 20  # 20 px
NORM_PRECISION_INDEX = 20  # 0.20 of the target size

for _array in (SUCCESS_THRESHOLDS, PRECISION_THRESHOLDS, NORM_PRECISION_THRESHOLDS):
    _array.setflags(write=False)


@dataclass(frozen=True)
class FrameErrors:
    """Per-frame IoU and centre errors of one sequence after a convention's rules were applied."""

    iou: np.ndarray
    center_error: np.ndarray
    norm_center_error: np.ndarray
    num_frames: int  # the denominator of the curves (frames that count)


@dataclass(frozen=True, eq=False)
class OPEResult:
    """OPE scores in percent and their curves (percent, over the thresholds stored beside them)."""

    success_auc: float
    precision: float
    norm_precision: float
    success_curve: np.ndarray
    precision_curve: np.ndarray
    norm_precision_curve: np.ndarray
    convention: str
    num_sequences: int = 1
    frames: FrameErrors | None = None  # per-frame errors, kept for a single sequence only

    success_thresholds = SUCCESS_THRESHOLDS
    precision_thresholds = PRECISION_THRESHOLDS
    norm_precision_thresholds = NORM_PRECISION_THRESHOLDS

    def as_dict(self) -> dict[str, float]:
        """The three headline numbers, e.g. for a table row."""
        return {"success_auc": self.success_auc, "precision": self.precision, "norm_precision": self.norm_precision}


def ope(
    pred_boxes: np.ndarray | Sequence[Sequence[float]],
    gt_boxes: np.ndarray | Sequence[Sequence[float]],
    *,
    valid: np.ndarray | Sequence[bool] | None = None,
    convention: str = "pytracking",
    exclude_invalid_frames: bool = False,
) -> OPEResult:
    """Score one sequence (N x 4 arrays of x, y, w, h) under a named convention.

    ``valid`` marks frames where the target is visible (False = fully occluded or out of view).
    ``exclude_invalid_frames`` (pytracking only) leaves invalid frames out instead of counting them as
    failures.
    """
    _check_convention(convention)
    if exclude_invalid_frames and convention != "pytracking":
        raise FusionAdapterError(
            f"exclude_invalid_frames is a pytracking option; the {convention!r} convention has its own "
            "rule for absent frames. Drop the flag or use convention='pytracking'."
        )
    pred = _as_boxes(pred_boxes, "pred_boxes")
    gt = _as_boxes(gt_boxes, "gt_boxes")
    if len(gt) == 0:
        raise FusionAdapterError("gt_boxes is empty: a sequence needs at least its first frame's box")
    visible = None
    if valid is not None:
        visible = np.asarray(valid, dtype=bool).reshape(-1)
        if len(visible) != len(gt):
            raise FusionAdapterError(
                f"valid has {len(visible)} entries but gt_boxes has {len(gt)} rows; give one flag per frame"
            )
    gt = _absent_rows_as_empty(gt, visible)
    if convention == "pytracking":
        errors = _pytracking_errors(pred, gt, visible, exclude_invalid_frames)
    elif convention == "got10k":
        errors = _got10k_errors(pred, gt, visible)
    else:
        errors = _lasot_errors(pred, gt, visible)
    return _result_from_curves(*_curves(errors), convention=convention, num_sequences=1, frames=errors)


def aggregate_ope(results: Iterable[OPEResult]) -> OPEResult:
    """Combine per-sequence results the way all three toolkits do: each sequence's curve weighs the same."""
    results = list(results)
    if not results:
        raise FusionAdapterError("aggregate_ope needs at least one per-sequence OPEResult")
    conventions = {r.convention for r in results}
    if len(conventions) != 1:
        raise FusionAdapterError(
            f"cannot aggregate results of different conventions {sorted(conventions)}; score them alike"
        )
    weights = np.array([r.num_sequences for r in results], dtype=np.float64)

    def mean(name: str) -> np.ndarray:
        stacked = np.stack([getattr(r, name) for r in results]) / 100.0
        return (stacked * weights[:, None]).sum(0) / weights.sum()

    return _result_from_curves(
        mean("success_curve"),
        mean("precision_curve"),
        mean("norm_precision_curve"),
        convention=results[0].convention,
        num_sequences=int(weights.sum()),
        frames=None,
    )


def iou_pixel_inclusive(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of x,y,w,h boxes whose last pixel is x+w-1 (pytracking, OTB and LaSOT toolkits)."""
    tl = np.maximum(a[:, :2], b[:, :2])
    br = np.minimum(a[:, :2] + a[:, 2:] - 1.0, b[:, :2] + b[:, 2:] - 1.0)
    inter = np.clip(br - tl + 1.0, 0.0, None).prod(1)
    union = a[:, 2:].prod(1) + b[:, 2:].prod(1) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return inter / union


def iou_continuous(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of x,y,w,h boxes spanning [x, x+w) (got10k toolkit), clipped to [0, 1]."""
    tl = np.maximum(a[:, :2], b[:, :2])
    br = np.minimum(a[:, :2] + a[:, 2:], b[:, :2] + b[:, 2:])
    inter = np.clip(br - tl, 0.0, None).prod(1)
    union = a[:, 2:].prod(1) + b[:, 2:].prod(1) - inter
    with np.errstate(invalid="ignore"):
        return np.clip(inter / (union + np.finfo(np.float64).eps), 0.0, 1.0)


def center_errors(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre distance in pixels and normalised by the ground-truth width and height."""
    delta = (pred[:, :2] + (pred[:, 2:] - 1.0) / 2.0) - (gt[:, :2] + (gt[:, 2:] - 1.0) / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = np.sqrt(((delta / gt[:, 2:]) ** 2).sum(1))
    return np.sqrt((delta**2).sum(1)), norm


def _check_convention(convention: str) -> None:
    if convention not in CONVENTIONS:
        raise FusionAdapterError(f"unknown convention {convention!r}; choose one of {', '.join(CONVENTIONS)}")


def _as_boxes(boxes: np.ndarray | Sequence[Sequence[float]], name: str) -> np.ndarray:
    array = np.array(boxes, dtype=np.float64)
    if array.size == 0:
        return array.reshape(0, 4)
    if array.ndim != 2 or array.shape[1] != 4:
        raise FusionAdapterError(f"{name} must be an N x 4 array of x, y, w, h rows, got shape {array.shape}")
    return array


def _rows(mask: np.ndarray) -> str:
    rows = np.flatnonzero(mask)
    shown = ", ".join(str(r) for r in rows[:5])
    return shown + (f" (and {len(rows) - 5} more)" if len(rows) > 5 else "")


def _hold_previous(boxes: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """Replace each bad row (from the second on) by the last good row before it, or by row 0."""
    keep = ~bad
    keep[0] = True
    source = np.maximum.accumulate(np.where(keep, np.arange(len(boxes)), 0))
    return boxes[source]


def _absent_rows_as_empty(gt: np.ndarray, visible: np.ndarray | None) -> np.ndarray:
    """Ground truth whose NaN rows (the target is absent: DepthTrack, VOT long-term) hold a placeholder box; each
    such frame must be marked absent in ``visible``, which every convention scores without reading the box, so
    the frame counts exactly as an absent frame with a box does (and a damaged annotation file is refused)."""
    absent = np.isnan(gt).any(1)
    if not absent.any():
        return gt
    if visible is None or visible[absent].any():
        raise FusionAdapterError(
            f"gt_boxes has NaN in rows {_rows(absent)}; a NaN row means the target is absent, so mark those frames "
            "valid=False (the second-sensor readers do), or fix the annotation file"
        )
    gt = gt.copy()
    gt[absent] = (0.0, 0.0, 1.0, 1.0)
    return gt


def _pytracking_errors(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray | None, exclude: bool) -> FrameErrors:
    if np.isnan(gt).any():
        raise FusionAdapterError(f"gt_boxes has NaN in rows {_rows(np.isnan(gt).any(1))}; fix the annotation file")
    if np.isnan(pred).any():
        raise FusionAdapterError(
            f"pred_boxes has NaN in rows {_rows(np.isnan(pred).any(1))}; pytracking's analysis refuses such "
            "results: write a zero-size box (it takes the previous one) for frames without a prediction"
        )
    if (pred[:, 2:] < 0).any():
        raise FusionAdapterError(f"pred_boxes has a negative width or height in rows {_rows((pred[:, 2:] < 0).any(1))}")
    n = len(gt)
    if len(pred):
        pred = _hold_previous(pred, (pred[:, 2:] == 0).any(1))
    pred = pred[:n] if len(pred) >= n else np.concatenate([pred, np.zeros((n - len(pred), 4))])
    pred[0] = gt[0]
    box_valid = (gt[:, 2:] > 0).all(1)
    valid = box_valid if visible is None else box_valid & visible
    iou = iou_pixel_inclusive(pred, gt)
    center, norm = center_errors(pred, gt)
    iou[~valid] = -1.0
    center[~valid] = np.inf
    norm[~box_valid] = -1.0
    if visible is not None:
        norm[box_valid & ~visible] = np.inf
    if exclude:
        if not valid.any():
            raise FusionAdapterError(
                "no valid frame left with exclude_invalid_frames=True; this sequence cannot be scored"
            )
        return FrameErrors(iou[valid], center[valid], norm[valid], int(valid.sum()))
    return FrameErrors(iou, center, norm, n)


def _got10k_errors(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray | None) -> FrameErrors:
    if (pred[:, 2:] < 0).any():
        raise FusionAdapterError(f"pred_boxes has a negative width or height in rows {_rows((pred[:, 2:] < 0).any(1))}")
    n = min(len(pred), len(gt))
    if n == 0:
        raise FusionAdapterError("pred_boxes is empty; the got10k convention scores the frames both arrays cover")
    pred, gt = pred[:n].copy(), gt[:n]
    pred[0] = gt[0]
    keep = ~np.isnan(gt).any(1)
    iou = iou_continuous(pred, gt)
    center, norm = center_errors(pred, gt)
    norm[~(gt[:, 2:] > 0).all(1)] = np.inf
    if visible is not None:
        absent = ~visible[:n]
        iou[absent], center[absent], norm[absent] = -1.0, np.inf, np.inf
    return FrameErrors(iou[keep], center[keep], norm[keep], int(keep.sum()))


def _lasot_errors(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray | None) -> FrameErrors:
    if np.isnan(gt).any():
        raise FusionAdapterError(f"gt_boxes has NaN in rows {_rows(np.isnan(gt).any(1))}; fix the annotation file")
    n = len(gt)
    if len(pred) < n:
        raise FusionAdapterError(
            f"pred_boxes has {len(pred)} rows for {n} ground-truth frames; the LaSOT convention needs a "
            "prediction for every frame (rerun the tracker on the whole sequence)"
        )
    pred = pred[:n].copy()
    bad = np.isnan(pred).any(1) | (pred[:, 2:] <= 0).any(1)
    pred = _hold_previous(pred, bad)
    pred[0] = gt[0]
    present = np.ones(n, dtype=bool) if visible is None else visible
    pred, gt = pred[present], gt[present]
    usable = (gt > 0).all(1)
    iou = iou_pixel_inclusive(pred, gt)
    center, norm = center_errors(pred, gt)
    iou[~usable], center[~usable], norm[~usable] = -1.0, -1.0, -1.0
    return FrameErrors(iou, center, norm, int(present.sum()))


def _curves(errors: FrameErrors) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    denominator = max(errors.num_frames, 1)
    with np.errstate(invalid="ignore"):
        success = (errors.iou[:, None] > SUCCESS_THRESHOLDS[None]).sum(0) / denominator
        precision = (errors.center_error[:, None] <= PRECISION_THRESHOLDS[None]).sum(0) / denominator
        norm = (errors.norm_center_error[:, None] <= NORM_PRECISION_THRESHOLDS[None]).sum(0) / denominator
    return success, precision, norm


def _result_from_curves(
    success: np.ndarray,
    precision: np.ndarray,
    norm: np.ndarray,
    *,
    convention: str,
    num_sequences: int,
    frames: FrameErrors | None,
) -> OPEResult:
    norm_score = norm.mean() if convention == "lasot" else norm[NORM_PRECISION_INDEX]
    return OPEResult(
        success_auc=float(success.mean() * 100.0),
        precision=float(precision[PRECISION_INDEX] * 100.0),
        norm_precision=float(norm_score * 100.0),
        success_curve=success * 100.0,
        precision_curve=precision * 100.0,
        norm_precision_curve=norm * 100.0,
        convention=convention,
        num_sequences=num_sequences,
        frames=frames,
    )
