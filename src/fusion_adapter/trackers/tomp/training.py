"""ToMP's training objective (a ``fa.Objective``): labels, the 2-train + 1-test training pass, GIoU + LBHinge.

``objective.loss(net, batch)`` takes the batch the library's contract describes (``fa.binding``:
normalised crops and crop-pixel boxes) and returns ``{"total", "loss_giou", "loss_clf", "mean_iou"}``;
``objective.forward(net, batch)`` is the training pass alone,
``{"target_scores": (F_te, B, H, W), "bbox_preds": (1, F_te*B, 4, H, W)}``, ``objective.loss_of(outputs, batch)``
its loss, and ``objective.targets(boxes)`` the label generation alone (Gaussian centre labels, ltrb regression
targets, sample-region masks). ``objective.distillation(student, teacher, keep)`` compares two passes' score and
box maps (the trainer's ``distill_weight``). ToMP's crop geometry (:func:`tomp_crop`) is the binding's.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import nn

from ...binding import CropSettings
from ...errors import FusionAdapterError
from ...nn.losses import lbhinge_loss
from ..common.objective import FamilyObjective, kept_mean

SEARCH_AREA_FACTOR = 5.0
CENTER_JITTER = {"train": 0.0, "test": 4.5}
SCALE_JITTER = {"train": 0.0, "test": 0.5}


def tomp_crop(crop_size: int) -> CropSettings:
    """ToMP's training crops: search area 5, centre jitter 4.5 and scale jitter 0.5 on the test frame."""
    return CropSettings(crop_size, SEARCH_AREA_FACTOR, CENTER_JITTER, SCALE_JITTER)


def gaussian_labels(boxes: torch.Tensor, feature_sz: int, stride: int, sigma: float) -> torch.Tensor:
    """Gaussian centre labels (..., F, F) on the feature grid for boxes (..., 4) (x, y, w, h in crop pixels).

    Cell k's centre lies at crop pixel ``(k + 0.5) * stride``; sigma is in feature cells.
    """
    cells = (torch.arange(feature_sz, dtype=boxes.dtype, device=boxes.device) + 0.5) * stride
    cx = (boxes[..., 0] + 0.5 * boxes[..., 2]).unsqueeze(-1)
    cy = (boxes[..., 1] + 0.5 * boxes[..., 3]).unsqueeze(-1)
    gx = torch.exp(-0.5 * ((cells - cx) / (stride * sigma)) ** 2)
    gy = torch.exp(-0.5 * ((cells - cy) / (stride * sigma)) ** 2)
    return gy.unsqueeze(-1) * gx.unsqueeze(-2)


def ltrb_targets(boxes: torch.Tensor, feature_sz: int, stride: int, crop_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense regression targets for boxes (..., 4): distances from every cell centre to the box's
    left, top, right and bottom edges over the crop size (..., 4, F, F), and the mask (..., 1, F, F)
    of cells whose centre lies inside the box (where the box loss is computed)."""
    cells = (torch.arange(feature_sz, dtype=boxes.dtype, device=boxes.device) + 0.5) * stride
    x1, y1 = boxes[..., 0, None, None], boxes[..., 1, None, None]
    x2, y2 = x1 + boxes[..., 2, None, None], y1 + boxes[..., 3, None, None]
    xs, ys = cells.view(1, -1), cells.view(-1, 1)
    ltrb = torch.stack(torch.broadcast_tensors(xs - x1, ys - y1, x2 - xs, y2 - ys), dim=-3) / crop_size
    inside = (ltrb.min(dim=-3, keepdim=True).values > 0).to(boxes.dtype)
    return ltrb, inside


def giou_loss(
    pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None, smooth: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised-IoU loss of dense ltrb predictions; returns (mean loss over weighted cells, their IoUs).

    ``pred``/``target``: (..., 4, H, W) ltrb distances; ``weights``: (..., 1, H, W) sample-region mask.
    ``smooth`` is added to intersection and union as in ToMP's training (1.0); 0 gives the plain IoU.
    """
    if pred.shape[-3] != 4 or target.shape[-3:] != pred.shape[-3:]:
        raise FusionAdapterError(
            f"pred and target must be (..., 4, H, W); got {tuple(pred.shape)} and {tuple(target.shape)}"
        )
    p = pred.movedim(-3, -1).reshape(-1, 4)
    t = target.movedim(-3, -1).reshape(-1, 4)
    target_area = (t[:, 0] + t[:, 2]) * (t[:, 1] + t[:, 3])
    pred_area = (p[:, 0] + p[:, 2]) * (p[:, 1] + p[:, 3])
    w_inter = torch.minimum(p[:, 0], t[:, 0]) + torch.minimum(p[:, 2], t[:, 2])
    h_inter = torch.minimum(p[:, 1], t[:, 1]) + torch.minimum(p[:, 3], t[:, 3])
    w_hull = torch.maximum(p[:, 0], t[:, 0]) + torch.maximum(p[:, 2], t[:, 2])
    h_hull = torch.maximum(p[:, 1], t[:, 1]) + torch.maximum(p[:, 3], t[:, 3])
    hull = w_hull * h_hull + 1e-7
    inter = w_inter * h_inter
    union = target_area + pred_area - inter
    ious = (inter + smooth) / (union + smooth + 1e-7)
    losses = 1.0 - (ious - (hull - union) / hull)
    if weights is not None:
        selected = weights.movedim(-3, -1).reshape(-1) > 0
        if selected.any():
            return losses[selected].mean(), ious[selected]
    return losses.mean(), ious


@dataclass
class ToMPObjective(FamilyObjective):
    """ToMP's training objective for a network of the given geometry (see the module docstring)."""

    crop: CropSettings = field(default_factory=lambda: tomp_crop(288))
    num_train_frames: int = 2
    output_sigma_factor: float = 0.25
    giou_weight: float = 1.0
    clf_weight: float = 100.0
    hinge_threshold: float = 0.05
    giou_smooth: float = 1.0

    family: ClassVar[str] = "ToMP"

    @property
    def sigma(self) -> float:
        """Label standard deviation in feature cells."""
        return self.label_sigma(self.output_sigma_factor)

    def targets(self, boxes: torch.Tensor) -> dict[str, torch.Tensor]:
        """Labels of boxes (frames, B, 4) in crop pixels: ``label`` (frames, B, F, F), ``ltrb_target``
        (frames, B, 4, F, F) and ``sample_region`` (frames, B, 1, F, F)."""
        ltrb, region = ltrb_targets(boxes, self.feature_sz, self.stride, self.crop_size)
        return {
            "label": gaussian_labels(boxes, self.feature_sz, self.stride, self.sigma),
            "ltrb_target": ltrb,
            "sample_region": region,
        }

    def forward(self, net: nn.Module, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """The training pass: labels from the train boxes, the network on 2 train + 1 test frames."""
        self.check(net, batch)
        train = self.targets(batch["train_boxes"])
        target_scores, bbox_preds = net(
            batch["train_images"], batch["test_images"], batch["train_boxes"], train["label"], train["ltrb_target"]
        )
        return {"target_scores": target_scores, "bbox_preds": bbox_preds}

    def loss_of(self, outputs: Mapping[str, torch.Tensor], batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """GIoU on the test frame's in-box cells (weight 1) + LBHinge on its score map (weight 100)."""
        test = self.targets(batch["test_boxes"])
        bbox_preds = outputs["bbox_preds"].reshape(test["ltrb_target"].shape)
        loss_giou, ious = giou_loss(bbox_preds, test["ltrb_target"], test["sample_region"], self.giou_smooth)
        loss_clf = lbhinge_loss(outputs["target_scores"], test["label"], self.hinge_threshold)
        return {
            "total": self.giou_weight * loss_giou + self.clf_weight * loss_clf,
            "loss_giou": loss_giou.detach(),
            "loss_clf": loss_clf.detach(),
            "mean_iou": ious.detach().mean() if ious.numel() else loss_giou.new_zeros(()),
        }

    def distillation(
        self, student: Mapping[str, torch.Tensor], teacher: Mapping[str, torch.Tensor], keep: torch.Tensor
    ) -> torch.Tensor:
        """How far one training pass's head outputs are from another's on the samples ``keep`` (B,) marks: the
        mean squared difference of the test-frame score maps plus the mean absolute difference of the ltrb box
        maps (in crop sizes), per sample, averaged over the kept ones."""
        frames, batch = student["target_scores"].shape[:2]
        scores = (student["target_scores"] - teacher["target_scores"]).pow(2).mean(dim=(0, 2, 3))
        boxes = (student["bbox_preds"] - teacher["bbox_preds"]).abs().reshape(frames, batch, -1).mean(dim=(0, 2))
        return kept_mean(scores + boxes, keep)
