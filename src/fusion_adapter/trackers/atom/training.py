"""ATOM's offline training objective (a ``fa.Objective``): the IoU-Net on 1 train + 1 test frame per sequence.

``objective.loss(net, batch)`` takes the batch the library's contract describes (``fa.binding``: normalised crops
and crop-pixel boxes) and returns ``{"total", "loss_iou", "mean_iou"}``; ``objective.forward(net, batch)`` is the
training pass alone and ``objective.targets(boxes)`` the proposal generation alone. ``mean_iou`` is the true IoU of
the proposal the IoU-Net ranks highest in each test frame, averaged (how good a box it would pick).

The settings are pytracking's released ATOM (``ltr/train_settings/bbreg/atom.py``, ``ATOMProcessing``,
``AtomActor``): crops of 5 target sizes at 288 px (:func:`atom_crop`), no jitter on the train frame, centre jitter
4.5 and scale jitter 0.5 on the test frame; 16 proposals per test box with sigma factors (0.01, 0.05, 0.1, 0.2, 0.3)
and IoU above 0.1 (``trackers.common.proposals``); the loss is the MSE between the predicted IoU and the proposals'
IoU mapped to [-1, 1] (``2 * IoU - 1``: ``ATOMProcessing._generate_proposals`` maps it before the actor's
``nn.MSELoss``), exactly as DiMP's IoU-Net term. Proposals are seeded from the batch (:func:`batch_seed`), so the same
batch gets the same proposals in any process and a resumed run stays bit-identical to an uninterrupted one.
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
from ..common.objective import FamilyObjective
from ..common.proposals import PROPOSAL_MIN_IOU, PROPOSAL_SIGMA_FACTORS, best_proposal_iou, sample_proposals
from ..common.proposals import batch_seed as common_batch_seed

__all__ = [
    "CENTER_JITTER",
    "PROPOSALS_PER_FRAME",
    "SCALE_JITTER",
    "SEARCH_AREA_FACTOR",
    "ATOMObjective",
    "atom_crop",
    "batch_seed",
]

SEARCH_AREA_FACTOR = 5.0
CENTER_JITTER = {"train": 0.0, "test": 4.5}
SCALE_JITTER = {"train": 0.0, "test": 0.5}
PROPOSALS_PER_FRAME = 16
_SEED_NAMESPACE = "atom"  # salts batch_seed: changing it changes every ATOM training run's proposals


def atom_crop(crop_size: int) -> CropSettings:
    """ATOM's training crops: search area 5; centre jitter 0 / 4.5 and scale jitter 0 / 0.5 (train / test)."""
    return CropSettings(crop_size, SEARCH_AREA_FACTOR, CENTER_JITTER, SCALE_JITTER)


def batch_seed(batch: Mapping[str, Any]) -> int:
    """The proposal seed of a batch (:func:`fusion_adapter.trackers.common.batch_seed`, namespace 'atom')."""
    return common_batch_seed(batch, _SEED_NAMESPACE)


@dataclass
class ATOMObjective(FamilyObjective):
    """ATOM's IoU-Net training objective for a network of the given geometry (see the module docstring)."""

    crop: CropSettings = field(default_factory=lambda: atom_crop(288))
    proposals_per_frame: int = PROPOSALS_PER_FRAME
    proposal_min_iou: float = PROPOSAL_MIN_IOU
    proposal_sigma_factors: tuple[float, ...] = PROPOSAL_SIGMA_FACTORS

    family: ClassVar[str] = "ATOM"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.proposals_per_frame < 1:
            raise FusionAdapterError(f"proposals_per_frame must be positive, got {self.proposals_per_frame}")
        self.proposal_sigma_factors = tuple(float(s) for s in self.proposal_sigma_factors)

    def targets(self, boxes: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Proposals (frames, B, P, 4) around boxes (frames, B, 4) in crop pixels, their ``proposal_iou`` (frames, B, P)
        in [0, 1] and ``iou_target`` (2 * IoU - 1, what the IoU-Net regresses). Without ``generator`` the proposals
        are seeded from ``boxes``."""
        if boxes.dim() != 3 or boxes.shape[-1] != 4:
            raise FusionAdapterError(f"ATOM objective: boxes must be (frames, B, 4), got {tuple(boxes.shape)}")
        if generator is None:
            generator = torch.Generator().manual_seed(batch_seed({"train_boxes": boxes[:0], "test_boxes": boxes}))
        proposals, ious = sample_proposals(
            boxes, generator, self.proposals_per_frame, self.proposal_min_iou, self.proposal_sigma_factors
        )
        return {"proposals": proposals, "proposal_iou": ious, "iou_target": 2.0 * ious - 1.0}

    def forward(self, net: nn.Module, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """The training pass: test-frame proposals (seeded by :func:`batch_seed`), then the network on the train and
        test frames. Returns the targets plus ``iou_pred`` (F_te, B, P)."""
        self.check(net, batch)
        generator = torch.Generator().manual_seed(batch_seed(batch))
        test = self.targets(batch["test_boxes"], generator)
        iou_pred = net(batch["train_images"], batch["test_images"], batch["train_boxes"], test["proposals"])
        expected = tuple(test["proposal_iou"].shape)
        if not isinstance(iou_pred, torch.Tensor) or tuple(iou_pred.shape) != expected:
            got = tuple(iou_pred.shape) if isinstance(iou_pred, torch.Tensor) else type(iou_pred).__name__
            raise FusionAdapterError(
                f"ATOM objective: the network must return IoUs {expected} (an ATOMnet's training forward), got {got}"
            )
        return {**test, "iou_pred": iou_pred}

    def loss(self, net: nn.Module, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """MSE of the predicted IoUs against ``2 * IoU - 1`` (pytracking's AtomActor); also ``mean_iou``."""
        out = self.forward(net, batch)
        iou_pred = out["iou_pred"]
        loss_iou = F.mse_loss(iou_pred, out["iou_target"])
        return {
            "total": loss_iou,
            "loss_iou": loss_iou.detach(),
            "mean_iou": best_proposal_iou(iou_pred, out["proposal_iou"]),
        }

