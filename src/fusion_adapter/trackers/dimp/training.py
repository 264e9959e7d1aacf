"""DiMP's training objective (a ``fa.Objective``): score labels, IoU-Net proposals, the 3-train + 3-test pass.

``objective.loss(net, batch)`` takes the batch the library's contract describes (``fa.binding``: normalised crops
and crop-pixel boxes) and returns ``{"total", "loss_iou", "loss_clf", "loss_clf_init", "loss_clf_iter",
"mean_iou"}``; ``objective.forward(net, batch)`` is the training pass alone, ``objective.loss_of(outputs, batch)``
its loss, ``objective.targets(boxes)`` the label and proposal generation alone, and
``objective.distillation(student, teacher, keep)`` compares two passes' final score maps and IoU predictions (the
trainer's ``distill_weight``). DiMP's crop geometry (:func:`dimp_crop`) is the binding's. ``mean_iou`` is
the true IoU of the proposal the IoU-Net ranks highest in each test frame, averaged (how good a box it would pick).

The loss is pytracking's (released DiMP-18/50 weights): LBHinge (threshold 0.05) of the test-frame scores of the
final filter (weight 100), of the initial filter (100) and the mean over the intermediate iterates (400), plus the
MSE of the IoU-Net's predictions against the proposals' IoU mapped to [-1, 1] (weight 1).

Score labels (:func:`score_labels`) live on the classifier's output grid of ``feature_sz + (filter_size + 1) % 2``
cells (19 for a 4x4 filter on 18x18 features; pytracking's ``gaussian_label_function`` with ``end_pad_if_even``).
Output cell ``j`` is centred at crop pixel ``j * stride`` for even filters and ``(j + 0.5) * stride`` for odd ones,
so a target centred at ``c`` peaks at cell ``c / stride - (filter_size % 2) / 2`` -- the convention the filter
optimizer's own label function uses.

Proposals (:func:`sample_proposals`, shared with ATOM in ``trackers.common.proposals``): 8 per test box, as
pytracking's DiMP training, jittered with sigma factors (0.01, 0.05, 0.1, 0.2, 0.3) and redrawn until their IoU with
the box is above 0.1. The random generator is seeded from the batch's boxes and ``meta`` (:func:`batch_seed`), so the
same batch gets the same proposals in any process: a resumed training run stays bit-identical to an uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from ...binding import CropSettings
from ...errors import FusionAdapterError
from ...nn.losses import lbhinge_loss
from ..common.objective import FamilyObjective, kept_mean
from ..common.proposals import (
    PROPOSAL_MIN_IOU,
    PROPOSAL_SIGMA_FACTORS,
    best_proposal_iou,
    box_iou,
    sample_proposals,
)
from ..common.proposals import batch_seed as common_batch_seed

__all__ = [
    "CENTER_JITTER",
    "LOSS_WEIGHTS",
    "OUTPUT_SIGMA_FACTOR",
    "PROPOSAL_MIN_IOU",
    "PROPOSAL_SIGMA_FACTORS",
    "PROPOSALS_PER_FRAME",
    "SCALE_JITTER",
    "SEARCH_AREA_FACTOR",
    "DiMPObjective",
    "batch_seed",
    "box_iou",
    "dimp_crop",
    "sample_proposals",
    "score_labels",
]

SEARCH_AREA_FACTOR = 5.0
OUTPUT_SIGMA_FACTOR = 0.25
CENTER_JITTER = {"train": 3.0, "test": 4.5}
SCALE_JITTER = {"train": 0.25, "test": 0.5}
PROPOSALS_PER_FRAME = 8
LOSS_WEIGHTS = {"iou": 1.0, "test_clf": 100.0, "test_init_clf": 100.0, "test_iter_clf": 400.0}
_SEED_NAMESPACE = "dimp"  # salts batch_seed: changing it changes every DiMP training run's proposals


def dimp_crop(crop_size: int) -> CropSettings:
    """DiMP's training crops: search area 5; centre jitter 3 / 4.5 and scale jitter 0.25 / 0.5 (train / test)."""
    return CropSettings(crop_size, SEARCH_AREA_FACTOR, CENTER_JITTER, SCALE_JITTER)


def score_labels(boxes: torch.Tensor, feature_sz: int, stride: int, sigma: float, filter_size: int) -> torch.Tensor:
    """Gaussian target labels (..., n, n), n = feature_sz + (filter_size + 1) % 2, for boxes (..., 4) in crop pixels.

    Peak at cell ``centre / stride - (filter_size % 2) / 2`` (see the module docstring); sigma in cells.
    """
    size = feature_sz + (filter_size + 1) % 2
    cells = torch.arange(size, dtype=boxes.dtype, device=boxes.device)
    offset = (filter_size % 2) / 2.0
    cx = ((boxes[..., 0] + 0.5 * boxes[..., 2]) / stride - offset).unsqueeze(-1)
    cy = ((boxes[..., 1] + 0.5 * boxes[..., 3]) / stride - offset).unsqueeze(-1)
    gx = torch.exp(-0.5 * ((cells - cx) / sigma) ** 2)
    gy = torch.exp(-0.5 * ((cells - cy) / sigma) ** 2)
    return gy.unsqueeze(-1) * gx.unsqueeze(-2)


def batch_seed(batch: Mapping[str, Any]) -> int:
    """A 63-bit seed from the batch's train/test boxes (their float32 bytes) and its ``meta``: equal batches, equal
    seeds, in every process and on every device (:func:`fusion_adapter.trackers.common.batch_seed`, namespace
    'dimp')."""
    return common_batch_seed(batch, _SEED_NAMESPACE)


@dataclass
class DiMPObjective(FamilyObjective):
    """DiMP's training objective for a network of the given geometry (see the module docstring)."""

    crop: CropSettings = field(default_factory=lambda: dimp_crop(288))
    num_train_frames: int = 3
    num_test_frames: int = 3
    filter_size: int = 4
    output_sigma_factor: float = OUTPUT_SIGMA_FACTOR
    proposals_per_frame: int = PROPOSALS_PER_FRAME
    proposal_min_iou: float = PROPOSAL_MIN_IOU
    proposal_sigma_factors: tuple[float, ...] = PROPOSAL_SIGMA_FACTORS
    iou_weight: float = LOSS_WEIGHTS["iou"]
    clf_weight: float = LOSS_WEIGHTS["test_clf"]
    clf_init_weight: float = LOSS_WEIGHTS["test_init_clf"]
    clf_iter_weight: float = LOSS_WEIGHTS["test_iter_clf"]
    hinge_threshold: float = 0.05

    family: ClassVar[str] = "DiMP"
    geometry: ClassVar[tuple[str, ...]] = ("feature_sz", "stride", "filter_size")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.filter_size < 1 or self.proposals_per_frame < 1:
            raise FusionAdapterError(
                f"filter_size and proposals_per_frame must be positive, got {self.filter_size}, "
                f"{self.proposals_per_frame}"
            )
        self.proposal_sigma_factors = tuple(float(s) for s in self.proposal_sigma_factors)

    @property
    def sigma(self) -> float:
        """Label standard deviation in cells (0.9 for DiMP's 288 px crops)."""
        return self.label_sigma(self.output_sigma_factor)

    @property
    def score_sz(self) -> int:
        """Side of the classifier's score map (and of the labels)."""
        return self.feature_sz + (self.filter_size + 1) % 2

    def targets(self, boxes: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Targets of boxes (frames, B, 4) in crop pixels: ``label`` (frames, B, n, n) on the score grid,
        ``proposals`` (frames, B, P, 4), their ``proposal_iou`` (frames, B, P) in [0, 1] and ``iou_target``
        (2 * IoU - 1, what the IoU-Net regresses). Without ``generator`` the proposals are seeded from ``boxes``."""
        if generator is None:
            generator = torch.Generator().manual_seed(batch_seed({"train_boxes": boxes[:0], "test_boxes": boxes}))
        proposals, ious = sample_proposals(
            boxes, generator, self.proposals_per_frame, self.proposal_min_iou, self.proposal_sigma_factors
        )
        return {
            "label": score_labels(boxes, self.feature_sz, self.stride, self.sigma, self.filter_size),
            "proposals": proposals,
            "proposal_iou": ious,
            "iou_target": 2.0 * ious - 1.0,
        }

    def forward(self, net: nn.Module, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The training pass: test-frame targets (proposals seeded by :func:`batch_seed`), then the network on
        3 train + 3 test frames. Returns the targets plus ``target_scores`` (list over filter iterates, each
        (F_te, B, n, n)) and ``iou_pred`` (F_te, B, P)."""
        self.check(net, batch)
        generator = torch.Generator().manual_seed(batch_seed(batch))
        test = self.targets(batch["test_boxes"], generator)
        target_scores, iou_pred = net(
            batch["train_images"], batch["test_images"], batch["train_boxes"], test["proposals"]
        )
        return {**test, "target_scores": list(target_scores), "iou_pred": iou_pred}

    def loss_of(self, out: Mapping[str, Any], batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """IoU-Net MSE (weight 1) + LBHinge of the final (100), initial (100) and intermediate (400, mean) iterates."""
        scores = out["target_scores"]
        clf = [lbhinge_loss(s, out["label"], self.hinge_threshold) for s in scores]
        loss_clf, loss_clf_init = clf[-1], clf[0]
        loss_clf_iter = torch.stack(clf[1:-1]).mean() if len(clf) > 2 else loss_clf.new_zeros(())
        iou_pred = out["iou_pred"]
        loss_iou = F.mse_loss(iou_pred, out["iou_target"])
        total = (
            self.iou_weight * loss_iou
            + self.clf_weight * loss_clf
            + self.clf_init_weight * loss_clf_init
            + self.clf_iter_weight * loss_clf_iter
        )
        return {
            "total": total,
            "loss_iou": loss_iou.detach(),
            "loss_clf": loss_clf.detach(),
            "loss_clf_init": loss_clf_init.detach(),
            "loss_clf_iter": loss_clf_iter.detach(),
            "mean_iou": best_proposal_iou(iou_pred, out["proposal_iou"]),
        }

    def distillation(self, student: Mapping[str, Any], teacher: Mapping[str, Any], keep: torch.Tensor) -> torch.Tensor:
        """How far one training pass's outputs are from another's on the samples ``keep`` (B,) marks: the mean squared
        difference of the final filter's test-frame scores plus that of the IoU predictions, per sample, averaged
        over the kept ones."""
        scores = (student["target_scores"][-1] - teacher["target_scores"][-1]).pow(2).mean(dim=(0, 2, 3))
        ious = (student["iou_pred"] - teacher["iou_pred"]).pow(2).mean(dim=(0, 2))
        return kept_mean(scores + ious, keep)
