"""OSTrack's training objective (a ``fa.Objective``): one template + one search frame, focal + 2 x GIoU + 5 x L1.

``objective.loss(net, batch)`` runs the network on the batch's template and search crops and returns
``{"total", "loss_giou", "loss_l1", "loss_focal", "mean_iou"}``; :func:`ostrack_losses` is OSTrack's actor
``compute_losses`` on a network's outputs and boxes in search-crop fractions; ``objective.targets(boxes)`` the
CenterNet heatmap alone (:func:`generate_heatmap`).

Crops: the library's data pipeline cuts every frame of a sample at one crop setting, so the train frame is cut like
the search frame (``search_factor`` times the target, ``search_size`` pixels) without jitter, and the template is its
central ``template_factor / search_factor`` part resized to ``template_size`` (for 128 / 256 px at factors 2 / 4 the
central 128 pixels as they are): OSTrack's template crop of the unjittered target. The search frame gets OSTrack's
jitter (centre 3, scale 0.25). With CE the template mask is ``CTR_POINT`` and the keep ratio the network's own.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import kornia
import torch
import torch.nn.functional as F
from torch import nn

from ...binding import CropSettings
from ...errors import FusionAdapterError
from ..common.objective import FamilyObjective, kept_mean
from .network import ctr_point_mask

__all__ = [
    "CENTER_JITTER",
    "MIN_OVERLAP",
    "SCALE_JITTER",
    "OSTrackObjective",
    "focal_loss",
    "gaussian_radius",
    "generate_heatmap",
    "giou_loss",
    "ostrack_crop",
    "ostrack_losses",
]

CENTER_JITTER = {"train": 0.0, "test": 3.0}
SCALE_JITTER = {"train": 0.0, "test": 0.25}
#: CenterNet's minimum overlap for the Gaussian radius of the heatmap target.
MIN_OVERLAP = 0.7


def ostrack_crop(search_size: int, search_factor: float = 4.0) -> CropSettings:
    """OSTrack's training crops (both frames cut as search regions; see the module docstring)."""
    return CropSettings(search_size, search_factor, CENTER_JITTER, SCALE_JITTER)


def gaussian_radius(wh: torch.Tensor, min_overlap: float = MIN_OVERLAP) -> torch.Tensor:
    """CornerNet's Gaussian radius (in cells) of boxes (..., 2) w, h in cells, in the form OSTrack (and CenterNet)
    use: the smallest of the three quadratic solutions, without CornerNet's later correction."""
    width, height = wh[..., 0], wh[..., 1]
    b1 = height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + torch.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + torch.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return torch.minimum(r1, torch.minimum(r2, r3))


def generate_heatmap(boxes: torch.Tensor, feat_sz: int) -> torch.Tensor:
    """CenterNet heatmaps (..., F, F) of boxes (..., 4) x, y, w, h in crop fractions, as OSTrack makes its targets:
    a Gaussian of sigma ``(2r + 1) / 6`` at the rounded centre cell (exactly 1 there), cut at ``r`` cells (r the
    truncated :func:`gaussian_radius`) and where it falls below float64's epsilon."""
    cells = boxes.detach() * feat_sz
    wh = cells[..., 2:]
    centre = (cells[..., :2] + wh / 2).round().double()
    radius = gaussian_radius(wh).clamp(min=0).trunc().double()
    sigma = (2 * radius + 1) / 6
    grid = torch.arange(feat_sz, dtype=torch.float64, device=boxes.device)
    dx = grid - centre[..., 0, None]
    dy = grid - centre[..., 1, None]
    r, s = radius[..., None, None], sigma[..., None, None]
    gauss = torch.exp(-(dx[..., None, :] ** 2 + dy[..., :, None] ** 2) / (2 * s * s))
    inside = (dx[..., None, :].abs() <= r) & (dy[..., :, None].abs() <= r) & (gauss >= torch.finfo(torch.float64).eps)
    return torch.where(inside, gauss, 0.0).to(boxes.dtype)


def focal_loss(prediction: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CenterNet's focal loss of a score map against a Gaussian heatmap (peaks exactly 1), over the peak count."""
    positive = target.eq(1).to(prediction.dtype)
    negative = target.lt(1).to(prediction.dtype)
    prediction = prediction.clamp(min=1e-12)
    positive_loss = (torch.log(prediction) * (1 - prediction) ** alpha * positive).sum()
    negative_loss = (torch.log(1 - prediction) * prediction**alpha * (1 - target) ** beta * negative).sum()
    count = positive.sum()
    return -negative_loss if count == 0 else -(positive_loss + negative_loss) / count


def giou_loss(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (1 - GIoU) of boxes (N, 4) x1, y1, x2, y2, and the IoUs (N,)."""
    area_p = (pred[:, 2] - pred[:, 0]) * (pred[:, 3] - pred[:, 1])
    area_t = (target[:, 2] - target[:, 0]) * (target[:, 3] - target[:, 1])
    wh = (torch.minimum(pred[:, 2:], target[:, 2:]) - torch.maximum(pred[:, :2], target[:, :2])).clamp(min=0)
    inter = wh[:, 0] * wh[:, 1]
    union = area_p + area_t - inter
    iou = inter / union
    hull_wh = (torch.maximum(pred[:, 2:], target[:, 2:]) - torch.minimum(pred[:, :2], target[:, :2])).clamp(min=0)
    hull = hull_wh[:, 0] * hull_wh[:, 1]
    return (1 - (iou - (hull - union) / hull)).mean(), iou


def _cxcywh_to_xyxy(boxes: torch.Tensor) -> torch.Tensor:
    cx, cy, w, h = boxes.unbind(-1)
    return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)


def _xywh_to_xyxy(boxes: torch.Tensor) -> torch.Tensor:
    x, y, w, h = boxes.unbind(-1)
    return torch.stack([x, y, x + w, y + h], dim=-1)


def ostrack_losses(
    outputs: Mapping[str, Any],
    search_boxes: torch.Tensor,
    giou_weight: float = 2.0,
    l1_weight: float = 5.0,
    focal_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """OSTrack's ``compute_losses``: GIoU and L1 between ``pred_boxes`` and the ground truth (B, 4) x, y, w, h in
    search-crop fractions (clamped to [0, 1] as corners), focal loss of ``score_map`` against its heatmap."""
    pred = outputs["pred_boxes"]
    if torch.isnan(pred).any():
        raise FloatingPointError("the network's pred_boxes hold NaN; lower the learning rate")
    queries = pred.shape[1]
    pred_xyxy = _cxcywh_to_xyxy(pred).reshape(-1, 4)
    target = _xywh_to_xyxy(search_boxes)[:, None, :].repeat(1, queries, 1).reshape(-1, 4).clamp(0.0, 1.0)
    loss_giou, iou = giou_loss(pred_xyxy, target)
    loss_l1 = F.l1_loss(pred_xyxy, target)
    score_map = outputs["score_map"]
    heatmap = generate_heatmap(search_boxes, score_map.shape[-1]).unsqueeze(1)
    loss_focal = focal_loss(score_map, heatmap)
    return {
        "total": giou_weight * loss_giou + l1_weight * loss_l1 + focal_weight * loss_focal,
        "loss_giou": loss_giou.detach(),
        "loss_l1": loss_l1.detach(),
        "loss_focal": loss_focal.detach(),
        "mean_iou": iou.detach().mean(),
    }


@dataclass
class OSTrackObjective(FamilyObjective):
    """OSTrack's training objective for a network of the given geometry (see the module docstring)."""

    crop: CropSettings = field(default_factory=lambda: ostrack_crop(256))
    feature_sz: int = 16
    template_size: int = 128
    template_factor: float = 2.0
    giou_weight: float = 2.0
    l1_weight: float = 5.0
    focal_weight: float = 1.0

    family: ClassVar[str] = "OSTrack"
    geometry: ClassVar[tuple[str, ...]] = ("search_size", "template_size", "stride")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.template_size % self.stride:
            raise FusionAdapterError(
                f"template_size ({self.template_size}) must be a multiple of the stride ({self.stride})"
            )
        if self.template_factor > self.crop.search_area_factor:
            raise FusionAdapterError(
                f"template_factor ({self.template_factor}) must not exceed the search factor "
                f"({self.crop.search_area_factor}): the template is cut out of the train frame's search crop"
            )
        if (self.num_train_frames, self.num_test_frames) != (1, 1):
            raise FusionAdapterError("OSTrack trains on one template and one search frame per sample")

    @property
    def search_size(self) -> int:
        """Side of the search crops in pixels (the crop size)."""
        return self.crop_size

    def targets(self, boxes: torch.Tensor) -> dict[str, torch.Tensor]:
        """The heatmap (frames, B, F, F) of boxes (frames, B, 4) in crop pixels."""
        return {"heatmap": generate_heatmap(boxes / self.crop_size, self.feature_sz)}

    def template(self, train_images: torch.Tensor) -> torch.Tensor:
        """The template crops (B, 3, T, T): the central ``template_factor / search_factor`` of the train frame's
        search crop (its RGB channels), resized to ``template_size``."""
        images = train_images[0, :, :3]
        side = self.crop_size * self.template_factor / self.crop.search_area_factor
        start = (self.crop_size - side) / 2
        if side == self.template_size and start == int(start):
            first = int(start)
            return images[..., first : first + self.template_size, first : first + self.template_size]
        # output pixel u samples the continuous point start + (u + 0.5) * side / T, i.e. pixel index that - 0.5
        first = start + side / (2 * self.template_size) - 0.5
        last = start + side - side / (2 * self.template_size) - 0.5
        corners = torch.tensor(
            [[first, first], [last, first], [last, last], [first, last]], dtype=images.dtype, device=images.device
        ).expand(images.shape[0], -1, -1)
        return kornia.geometry.transform.crop_and_resize(images, corners, (self.template_size, self.template_size))

    def forward(self, net: nn.Module, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The training pass: OSTrack's network on the template and the search crop (aux channels kept for the
        hooks), with the CTR_POINT template mask unless the network is known not to eliminate candidates."""
        self.check(net, batch)
        config = self.network_config(net)
        search = batch["test_images"][0]
        mask = None
        if config is None or config.candidate_elimination:
            mask = ctr_point_mask(self.template_size // self.stride, 1, search.device)
        return net(template=self.template(batch["train_images"]), search=search, ce_template_mask=mask)

    def loss_of(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Focal + 2 x GIoU + 5 x L1 on the search frame (see :func:`ostrack_losses`)."""
        boxes = batch["test_boxes"][0] / self.crop_size
        return ostrack_losses(outputs, boxes, self.giou_weight, self.l1_weight, self.focal_weight)

    def distillation(
        self, student: Mapping[str, torch.Tensor], teacher: Mapping[str, torch.Tensor], keep: torch.Tensor
    ) -> torch.Tensor:
        """How far one training pass's head outputs are from another's on the samples ``keep`` (B,) marks: the mean
        squared difference of the score maps plus the mean absolute difference of the boxes (in search-crop
        fractions), per sample, averaged over the kept ones (the trainer's ``distill_weight``)."""
        scores = (student["score_map"] - teacher["score_map"]).pow(2).flatten(1).mean(1)
        boxes = (student["pred_boxes"] - teacher["pred_boxes"]).abs().flatten(1).mean(1)
        return kept_mean(scores + boxes, keep)
