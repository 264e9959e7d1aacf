"""DiMP's online tracking procedure behind ``initialize(image, box)`` / ``track(image) -> (box, score)``.

First frame: one patch of ``expansion_factor`` times the sample size is cut around the target and augmented
(shifts, flip, blurs, rotations: :mod:`..common.augmentation`); the backbone runs once on all augmented samples and
``net.extract_classification_feat`` turns them into classification features, so an attached fusion adapter fuses
every augmented crop with the side features of that crop; feature-dropout copies of the unaugmented sample are
appended. The classifier predicts the initial filter from these samples (``net_opt_iter`` steepest-descent steps)
and they fill the sample memory. The IoU-Net's modulation vector comes from the unaugmented sample's raw layer2 /
layer3 backbone features and the target box, and is kept.

Every frame: a square sample of ``target_scale * image_sample_size`` pixels around the target is resampled to
``image_sample_size``, the backbone and the classification features run once, the filter scores it, and the score
map is localised (:mod:`..common.localization`: normal / hard_negative / uncertain / not_found). Unless the target
was not found, the position moves to the peak and the IoU-Net refines position and size
(:mod:`..common.iou_refine`). Normal and hard-negative frames enter the memory (hard negatives at
``hard_negative_learning_rate``); the filter optimiser then runs ``net_opt_hn_iter`` steps after a hard negative
and ``net_opt_update_iter`` steps every ``train_skipping`` frames, on the memory's samples and weights.

The memory keeps *classification features* (already through ``classifier.feature_extractor``, so already fused
when an adapter is attached, each from its own frame's image), never backbone features: re-optimising the filter
needs no image and no second pass through the fusion hooks. Randomness (augmentation shifts, feature dropout, IoU
proposal jitter) comes from a generator seeded with ``seed`` at ``initialize``: a sequence tracks identically every
time, and a fused network inside ``fused.disabled()`` tracks bit-identically to the plain network.

Images are HxWx3 uint8 RGB numpy arrays (grayscale and RGBA converted); boxes are x, y, w, h in pixels, continuous
coordinates. After each ``track`` call ``search_area_box`` holds the searched region (x, y, w, h), ``last_flag`` the
localisation outcome and ``filter_update_frames`` the frames at which the filter optimiser ran. Defaults are
pytracking's ``dimp50`` parameter file; beyond it the tracker keeps the target scale within pytracking's scale
bounds and the box size within the image after the IoU-Net, and the position within ``target_inside_ratio`` of the
image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from ...binding import IMAGENET
from ...errors import FusionAdapterError
from ..common.memory import SampleMemory
from ..common.online import OnlineTracker
from ..common.params import OnlineTrackerParams
from ..common.patches import Patch

__all__ = ["DiMPTracker", "DiMPTrackerParams", "create_dimp_tracker"]

@dataclass
class DiMPTrackerParams(OnlineTrackerParams):
    """Online-tracking settings (defaults = pytracking's ``dimp50`` parameter file).

    The sampling, memory, localisation and IoU-Net settings are :class:`..common.params.OnlineTrackerParams`
    (whose defaults are dimp50's: its augmentation, ``train_skipping`` 20, ``sample_memory_size`` 50);
    ``image_sample_size`` None means the network's crop size (18 * 16 = 288 for DiMP-50/18). super-DiMP uses
    ``border_mode='inside_major'`` with ``patch_max_scale_change=1.5``.
    """

    net_opt_iter: int = 10
    net_opt_update_iter: int = 2
    net_opt_hn_iter: int = 1
    score_preprocess: str = "none"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.score_preprocess not in ("none", "exp"):
            raise FusionAdapterError(f"score_preprocess must be 'none' or 'exp', got {self.score_preprocess!r}")
        if min(self.net_opt_iter, self.net_opt_update_iter, self.net_opt_hn_iter) < 0:
            raise FusionAdapterError("net_opt_iter, net_opt_update_iter and net_opt_hn_iter must be >= 0")


class DiMPTracker(OnlineTracker):
    """Single-object online tracker for a (plain or fused) DiMP network; see the module docstring."""

    params_class = DiMPTrackerParams
    family = "DiMP"
    network_attributes = ("feature_extractor", "classifier", "bb_regressor")

    def __init__(self, net: nn.Module, params: DiMPTrackerParams | None = None, **overrides: Any) -> None:
        super().__init__(net, params, **overrides)
        self.classifier = self.inner.classifier
        self.filter_size = int(self.classifier.filter_size)

    # ------------------------------------------------------------------ network
    def _backbone(self, patches: torch.Tensor) -> dict[str, torch.Tensor]:
        """Backbone features (layer2, layer3) of 0..255 patches (N, 3, S, S), ImageNet-normalised first."""
        return self.inner.extract_backbone_features(IMAGENET.stacked(patches / 255.0))

    def _classification_features(self, backbone: dict[str, torch.Tensor]) -> torch.Tensor:
        """Classification features through ``classifier.feature_extractor`` (where a fusion adapter hooks in)."""
        self.num_classification_calls += 1
        return self.inner.extract_classification_feat(backbone)

    def _scores(self, test_x: torch.Tensor) -> torch.Tensor:
        """The filter's target score map (oH, oW) on one sample's classification features."""
        return self.classifier.classify(self.filter, test_x)[0, 0]

    # ------------------------------------------------------------------ geometry
    def _cell_offset(self) -> float:
        """Score cell j is centred at sample pixel (j + offset) * stride (the classifier's label convention)."""
        return (self.filter_size % 2) / 2

    def _score_grid(self) -> tuple[float, float]:
        return self.stride, self._cell_offset()

    def _sample_center(self) -> torch.Tensor:
        """Sample centre: the target, moved half a cell when the score grid has no cell at the sample centre."""
        shift = ((self.feature_sz + self.filter_size) % 2) * self.target_scale * self.stride / 2
        return self.pos + shift

    # ------------------------------------------------------------------ protocol
    def initialize(self, image: np.ndarray, box: Sequence[float]) -> None:
        """Start tracking the object in ``box`` (x, y, w, h) of the first frame."""
        tensor = self._start(image, box)
        p = self.params
        self.num_classification_calls = 0
        samples = self._initial_samples(tensor)
        with torch.no_grad():
            backbone = self._backbone(samples.images)
            feats = samples.with_dropout(self._classification_features(backbone), self._augmentation(), self.generator)
            boxes = samples.boxes.to(self.device)
            self.filter = self.classifier.get_filter(feats, boxes, num_iter=p.net_opt_iter, compute_losses=False)[0]
        self.memory: SampleMemory | None = None
        if p.update_classifier:
            self.memory = SampleMemory(p.sample_memory_size, p.learning_rate, p.init_samples_minimum_weight)
            self.memory.initialize(feats, boxes)
        self._learn_iou_modulation(backbone, samples)

    def track(self, image: np.ndarray) -> tuple[list[float], float]:
        """Locate the target in the next frame; returns (box x, y, w, h, peak score)."""
        patch = self._search_patch(image)
        with torch.no_grad():
            backbone = self._backbone(patch.image)
            test_x = self._classification_features(backbone)
            scores = self._scores(test_x)
        if self.params.score_preprocess == "exp":
            scores = scores.exp()
        result = self._locate(scores.float().cpu(), patch, backbone)
        if self.params.update_classifier and result.flag in ("normal", "hard_negative"):
            self._update_classifier(test_x, patch, hard_negative=result.flag == "hard_negative")
        return [float(v) for v in self._target_box()], result.max_score

    # ------------------------------------------------------------------ steps
    def _update_classifier(self, test_x: torch.Tensor, patch: Patch, hard_negative: bool) -> None:
        """Store the frame's sample and run the filter optimiser when it is due."""
        p = self.params
        assert self.memory is not None
        box = patch.box_to_patch(self._target_box()).float().to(self.device)
        self.memory.update(test_x, box, learning_rate=p.hard_negative_learning_rate if hard_negative else None)
        num_iter = self._due_iterations(hard_negative, p.net_opt_hn_iter, p.net_opt_update_iter)
        if num_iter > 0:
            weights = self.memory.weights.to(device=self.device, dtype=test_x.dtype)
            with torch.no_grad():
                self.filter = self.classifier.filter_optimizer(
                    self.filter, feat=self.memory.features, bb=self.memory.boxes, sample_weight=weights,
                    num_iter=num_iter, compute_losses=False,
                )[0]
            self.filter_update_frames.append(self.frame_num)


def create_dimp_tracker(net: nn.Module, **params: Any) -> DiMPTracker:
    """The binding's ``tracker_factory``: ``DiMPTracker(net, **params)`` with DiMPTrackerParams fields."""
    return DiMPTracker(net, **params)
