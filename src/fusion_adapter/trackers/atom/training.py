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

``classifier_weight`` > 0 (not pytracking's: its ATOM trains the IoU-Net alone) adds a signal from the online
classifier, for adapters: ATOM's classifier is learnt at tracking time on the (fused) ``layer3`` of the frames being
tracked, so offline training otherwise tells an adapter nothing about it. In the training pass a correlation filter
of the tracker's size and regularisation is learnt on the train frames' ``layer3`` (normalised as the tracker
normalises it, against Gaussian labels at the targets) by ``classifier_iterations`` steepest-descent steps with exact
step lengths, differentiably, and its scores on the test frame enter the loss as LBHinge against the test labels
(``loss_clf``; ``outputs["classifier_scores"]``). ``objective.loss_of(outputs, batch)`` is the loss of a training pass
and ``objective.distillation(student, teacher, keep)`` compares two passes' IoU predictions (the trainer's
``distill_weight``).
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
from ..common.networks import inner_network
from ..common.objective import FamilyObjective, kept_mean
from ..common.proposals import PROPOSAL_MIN_IOU, PROPOSAL_SIGMA_FACTORS, best_proposal_iou, sample_proposals
from ..common.proposals import batch_seed as common_batch_seed
from .network import CLASSIFICATION_LAYER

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
    classifier_weight: float = 0.0
    classifier_iterations: int = 10
    hinge_threshold: float = 0.05

    family: ClassVar[str] = "ATOM"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.proposals_per_frame < 1:
            raise FusionAdapterError(f"proposals_per_frame must be positive, got {self.proposals_per_frame}")
        if not self.classifier_weight >= 0 or self.classifier_iterations < 1:
            raise FusionAdapterError(
                f"classifier_weight must be >= 0 and classifier_iterations >= 1, got {self.classifier_weight} and "
                f"{self.classifier_iterations}"
            )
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
        test frames. Returns the targets plus ``iou_pred`` (F_te, B, P), and with ``classifier_weight`` the online
        classifier's test-frame scores ``classifier_scores`` (F_te, B, h, w)."""
        self.check(net, batch)
        generator = torch.Generator().manual_seed(batch_seed(batch))
        test = self.targets(batch["test_boxes"], generator)
        layer3: list[torch.Tensor] = []  # the backbone's (fused) layer3 of the train frames, then the test frames'
        handle = None
        if self.classifier_weight > 0:
            extractor = inner_network(net, "feature_extractor").feature_extractor
            handle = extractor.register_forward_hook(lambda module, args, out: layer3.append(out[CLASSIFICATION_LAYER]))
        try:
            iou_pred = net(batch["train_images"], batch["test_images"], batch["train_boxes"], test["proposals"])
        finally:
            if handle is not None:
                handle.remove()
        if layer3:
            test["classifier_scores"] = self.online_classifier(layer3[0], layer3[1], batch["train_boxes"])
        expected = tuple(test["proposal_iou"].shape)
        if not isinstance(iou_pred, torch.Tensor) or tuple(iou_pred.shape) != expected:
            got = tuple(iou_pred.shape) if isinstance(iou_pred, torch.Tensor) else type(iou_pred).__name__
            raise FusionAdapterError(
                f"ATOM objective: the network must return IoUs {expected} (an ATOMnet's training forward), got {got}"
            )
        return {**test, "iou_pred": iou_pred}

    def loss_of(self, out: Mapping[str, torch.Tensor], batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """MSE of the predicted IoUs against ``2 * IoU - 1`` (pytracking's AtomActor); also ``mean_iou``; with
        ``classifier_weight`` plus that weight times the online classifier's LBHinge on the test frames."""
        iou_pred = out["iou_pred"]
        loss_iou = F.mse_loss(iou_pred, out["iou_target"])
        losses = {"loss_iou": loss_iou.detach(), "mean_iou": best_proposal_iou(iou_pred, out["proposal_iou"])}
        total = loss_iou
        if "classifier_scores" in out:
            scores = out["classifier_scores"]
            loss_clf = lbhinge_loss(scores, self.classifier_labels(batch["test_boxes"], scores.shape[-2:]),
                                    self.hinge_threshold)  # fmt: skip
            total = total + self.classifier_weight * loss_clf
            losses["loss_clf"] = loss_clf.detach()
        return {"total": total, **losses}

    def classifier_labels(self, boxes: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """Gaussian labels (frames, B, h, w) at the centres of boxes (frames, B, 4) in crop pixels, on the online
        classifier's score grid (cell j at ``(j + (filter_size % 2) / 2) * stride``) with the tracker's sigma."""
        from .tracker import ATOMTrackerParams, gaussian_labels

        params = ATOMTrackerParams()
        centres = (boxes[..., :2] + 0.5 * boxes[..., 2:]) / self.stride - (params.filter_size % 2) / 2
        sigma = self.label_sigma(params.output_sigma_factor)
        labels = gaussian_labels(centres.reshape(-1, 2), tuple(size), sigma)
        return labels.view(*boxes.shape[:2], *size).to(boxes.dtype)

    def online_classifier(self, train_x: torch.Tensor, test_x: torch.Tensor, train_boxes: torch.Tensor) -> torch.Tensor:
        """Test-frame scores (F_te, B, h, w) of a filter learnt on the train frames' features (frame-major
        (F_tr * B, C, h, w)) as the module docstring says; differentiable with respect to both feature maps."""
        from .tracker import ATOMTrackerParams, normalize_features

        params = ATOMTrackerParams()
        size, reg = params.filter_size, params.filter_reg
        frames, batch = train_boxes.shape[:2]
        channels, height, width = train_x.shape[1:]

        def scores(feat: torch.Tensor, filt: torch.Tensor) -> torch.Tensor:  # one filter per sequence
            maps = normalize_features(feat, params.normalize_power).reshape(-1, batch * channels, height, width)
            return F.conv2d(maps, filt, padding=size // 2, groups=batch)[..., :height, :width]

        labels = self.classifier_labels(train_boxes, (height, width))
        filt = train_x.new_zeros(batch, channels, size, size, requires_grad=True)
        with torch.enable_grad():
            for _ in range(self.classifier_iterations):
                residual = scores(train_x, filt) - labels
                loss = 0.5 * residual.pow(2).sum() + 0.5 * reg * filt.pow(2).sum()
                (grad,) = torch.autograd.grad(loss, filt, create_graph=True)
                along = scores(train_x, grad)
                curvature = along.pow(2).sum(dim=(0, 2, 3)) + reg * grad.pow(2).sum(dim=(1, 2, 3))
                step = grad.pow(2).sum(dim=(1, 2, 3)) / curvature.clamp(min=1e-12)
                filt = filt - step.view(-1, 1, 1, 1) * grad
            return scores(test_x, filt).view(-1, batch, height, width)

    def distillation(
        self, student: Mapping[str, torch.Tensor], teacher: Mapping[str, torch.Tensor], keep: torch.Tensor
    ) -> torch.Tensor:
        """How far one training pass's IoU predictions are from another's on the samples ``keep`` (B,) marks: their
        mean squared difference per sample, averaged over the kept ones."""
        return kept_mean((student["iou_pred"] - teacher["iou_pred"]).pow(2).mean(dim=(0, 2)), keep)

