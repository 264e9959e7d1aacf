"""RGB-T benchmark scores: LasHeR's PR / NPR / SR and RGBT234's MPR / MSR, as the ``rgbt`` toolkit computes them.

Both conventions follow the ``rgbt`` package on PyPI (``rgbt.metrics``: ``PR_LasHeR``, ``NPR``,
``SR_LasHeR``, ``MPR``, ``MSR``; its dataset classes round results to whole pixels when they read them, and
so do we). Boxes are pixel-inclusive (corners at x+w-1, centres at x+(w-1)/2, the helpers of
``eval.metrics``); every sequence gets a curve over its frames, the curves are averaged with equal weight;
PR / MPR is the precision curve at 20 px (thresholds 0..50 px), NPR the normalised curve at 0.2
(0..0.5), SR / MSR the mean of the success curve (IoU > t for t = 0, 0.05, .., 1).

- ``"lasher"``: one ground truth. The first frame's prediction is the ground truth; results longer than the
  ground truth are cut; from the second frame on, a prediction with w <= 0 or h <= 0 takes the previous
  box. A ground-truth row with any value <= 0 (an absent target is 0,0,0,0; note that x = 0 counts too)
  is a hit for PR and NPR and a miss for SR, as the toolkit scores it.
- ``"rgbt234"``: the visible and the infrared ground truth; per frame the smaller centre error (MPR) and
  the larger IoU (MSR) of the two. No first-frame replacement and no invalid-box rule (as the toolkit).

NaN ground-truth rows (the library's "target absent") are read as 0,0,0,0, the benchmarks' own marking.
The toolkit reads every file as float32 and computes per frame with numpy float32 scalars; we compute in
float32 in its order of operations (squares and roots with the same scalar power), so that an error that
falls exactly on a threshold (integer boxes make that common) is decided as the toolkit decides it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import FusionAdapterError
from .longterm import ArrayLike, _as_list, _boxes
from .metrics import (
    NORM_PRECISION_INDEX,
    PRECISION_INDEX,
    PRECISION_THRESHOLDS,
    SUCCESS_THRESHOLDS,
    _hold_previous,
    iou_pixel_inclusive,
)

RGBT_CONVENTIONS: tuple[str, ...] = ("lasher", "rgbt234")
#: The toolkit's NPR grid, ``linspace(0, 0.5, 51)``: it differs from ``NORM_PRECISION_THRESHOLDS`` in the last
#: bit at some thresholds (0.3 is 0.30000000000000004 here), which decides errors that fall exactly on them.
RGBT_NORM_PRECISION_THRESHOLDS: np.ndarray = np.linspace(0.0, 0.5, 51)
RGBT_NORM_PRECISION_THRESHOLDS.setflags(write=False)
_NORM_EPS = 1e-8  # the toolkit divides centres by (ground-truth size + 1e-8)


@dataclass(frozen=True, eq=False)
class RGBTResult:
    """RGB-T scores (fractions in [0, 1], as the toolkit reports them) and their curves.

    ``precision`` is LasHeR's PR or RGBT234's MPR, ``success`` SR or MSR, ``norm_precision`` LasHeR's NPR
    (None for RGBT234). Curves are over the thresholds stored beside them; ``sequence_*`` are S x T.
    """

    convention: str
    precision: float
    success: float
    norm_precision: float | None
    precision_curve: np.ndarray
    success_curve: np.ndarray
    norm_precision_curve: np.ndarray | None
    sequence_precision: np.ndarray
    sequence_success: np.ndarray
    sequence_norm_precision: np.ndarray | None
    num_sequences: int

    precision_thresholds = PRECISION_THRESHOLDS
    norm_precision_thresholds = RGBT_NORM_PRECISION_THRESHOLDS
    success_thresholds = SUCCESS_THRESHOLDS

    def as_dict(self) -> dict[str, float]:
        """The headline numbers under the benchmark's names (PR, NPR, SR or MPR, MSR)."""
        if self.convention == "rgbt234":
            return {"MPR": self.precision, "MSR": self.success}
        return {"PR": self.precision, "NPR": float(self.norm_precision), "SR": self.success}  # type: ignore[arg-type]


def rgbt(
    preds: Sequence[ArrayLike],
    gts: Sequence[ArrayLike],
    gts_aux: Sequence[ArrayLike] | None = None,
    convention: Literal["lasher", "rgbt234"] = "lasher",
) -> RGBTResult:
    """Score a list of sequences (N x 4 x, y, w, h arrays) on LasHeR's or RGBT234's rules (see the module).

    ``gts_aux`` is RGBT234's infrared ground truth, one array per sequence beside ``gts`` (the visible
    one; ``sequence.meta["gt_aux"]`` from the reader); LasHeR has one ground truth and takes none.
    """
    if convention not in RGBT_CONVENTIONS:
        raise FusionAdapterError(f"unknown convention {convention!r}; choose one of {', '.join(RGBT_CONVENTIONS)}")
    pred_list, gt_list = _as_list(preds, "preds", 2), _as_list(gts, "gts", 2)
    if convention == "lasher" and gts_aux is not None:
        raise FusionAdapterError(
            "gts_aux is RGBT234's second (infrared) ground truth; LasHeR scores against one ground truth: drop "
            "gts_aux, or use convention='rgbt234'"
        )
    if convention == "rgbt234" and gts_aux is None:
        raise FusionAdapterError(
            "the rgbt234 convention scores each frame against the visible and the infrared ground truth: pass "
            "gts_aux (the infrared boxes, sequence.meta['gt_aux'] of an RGBT234 sequence)"
        )
    aux_list = None if gts_aux is None else _as_list(gts_aux, "gts_aux", 2)
    if not gt_list:
        raise FusionAdapterError("rgbt needs at least one sequence: gts is empty")
    if len(pred_list) != len(gt_list) or (aux_list is not None and len(aux_list) != len(gt_list)):
        counts = f"{len(pred_list)} and {len(gt_list)}" + ("" if aux_list is None else f" and {len(aux_list)}")
        raise FusionAdapterError(
            f"preds and gts{'' if aux_list is None else ' and gts_aux'} hold {counts} sequences; give one entry per "
            "sequence in each"
        )
    rows: dict[str, list[np.ndarray]] = {"precision": [], "norm": [], "success": []}
    for index, (pred, gt) in enumerate(zip(pred_list, gt_list)):
        pred_array = _boxes(pred, f"preds[{index}]")
        gt_array = _ground_truth(gt, f"gts[{index}]")
        if len(gt_array) == 0:
            raise FusionAdapterError(f"sequence {index} has no frames: gts[{index}] is empty")
        if len(pred_array) < len(gt_array):
            raise FusionAdapterError(
                f"sequence {index}: preds has {len(pred_array)} rows for {len(gt_array)} ground-truth frames; the "
                "toolkit needs a box for every frame (rerun the tracker on the whole sequence)"
            )
        pred_array = np.round(pred_array[: len(gt_array)].astype(np.float32))
        if convention == "lasher":
            center, norm, iou = _lasher_errors(pred_array, gt_array)
        else:
            aux_array = _ground_truth(aux_list[index], f"gts_aux[{index}]")  # type: ignore[index]
            if aux_array.shape != gt_array.shape:
                raise FusionAdapterError(
                    f"sequence {index}: gts_aux has {len(aux_array)} rows and gts {len(gt_array)}; the two ground "
                    "truths must pair up frame by frame"
                )
            center, norm, iou = _rgbt234_errors(pred_array, gt_array, aux_array)
        with np.errstate(invalid="ignore"):
            rows["precision"].append((center[:, None] <= PRECISION_THRESHOLDS[None]).mean(0))
            rows["success"].append((iou[:, None] > SUCCESS_THRESHOLDS[None]).mean(0))
            if norm is not None:
                rows["norm"].append((norm[:, None] <= RGBT_NORM_PRECISION_THRESHOLDS[None]).mean(0))
    sequence_precision = np.stack(rows["precision"])
    sequence_success = np.stack(rows["success"])
    sequence_norm = np.stack(rows["norm"]) if rows["norm"] else None
    precision_curve = sequence_precision.mean(0)
    success_curve = sequence_success.mean(0)
    norm_curve = None if sequence_norm is None else sequence_norm.mean(0)
    return RGBTResult(
        convention=convention,
        precision=float(precision_curve[PRECISION_INDEX]),
        success=float(success_curve.mean()),
        norm_precision=None if norm_curve is None else float(norm_curve[NORM_PRECISION_INDEX]),
        precision_curve=precision_curve,
        success_curve=success_curve,
        norm_precision_curve=norm_curve,
        sequence_precision=sequence_precision,
        sequence_success=sequence_success,
        sequence_norm_precision=sequence_norm,
        num_sequences=len(gt_list),
    )


def _ground_truth(value: ArrayLike, name: str) -> np.ndarray:
    boxes = _boxes(value, name)
    return np.where(np.isnan(boxes).any(1, keepdims=True), 0.0, boxes).astype(np.float32)


def _centres(boxes: np.ndarray) -> np.ndarray:
    return (boxes[:, 2:] - 1) / 2.0 + boxes[:, :2]


def _distance(delta: np.ndarray) -> np.ndarray:
    """Euclidean length of float32 (dx, dy) rows, squared and rooted with numpy's float32 scalar power as the
    toolkit does (it differs from ``x * x`` and ``np.sqrt`` in the last bit for some values)."""
    lengths = ((dx**2 + dy**2) ** 0.5 for dx, dy in zip(delta[:, 0], delta[:, 1]))
    return np.fromiter(lengths, dtype=np.float32, count=len(delta))


def _center_error(pred: np.ndarray, gt: np.ndarray, normalised: bool = False) -> np.ndarray:
    """Centre distance (pixel-inclusive centres), or with each centre divided by the ground truth's size."""
    pred_centre, gt_centre = _centres(pred), _centres(gt)
    if normalised:
        scale = gt[:, 2:] + _NORM_EPS
        pred_centre, gt_centre = pred_centre / scale, gt_centre / scale
    return _distance(pred_centre - gt_centre)


def _lasher_errors(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pred = pred.copy()
    pred[0] = gt[0]
    pred = _hold_previous(pred, (pred[:, 2] <= 0) | (pred[:, 3] <= 0))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        center = _center_error(pred, gt)
        norm = _center_error(pred, gt, normalised=True)
        iou = iou_pixel_inclusive(pred, gt)
    invalid = (gt <= 0).any(1)
    center[invalid], norm[invalid], iou[invalid] = -1.0, -1.0, -1.0
    return center, norm, iou


def _rgbt234_errors(pred: np.ndarray, visible: np.ndarray, infrared: np.ndarray) -> tuple[np.ndarray, None, np.ndarray]:
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        center = np.minimum(_center_error(pred, visible), _center_error(pred, infrared))
        iou = np.maximum(iou_pixel_inclusive(pred, visible), iou_pixel_inclusive(pred, infrared))
    return center, None, iou
