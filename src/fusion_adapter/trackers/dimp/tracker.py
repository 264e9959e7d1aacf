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

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from ...attach import check_attached
from ...binding import IMAGENET
from ...errors import FusionAdapterError, StateError
from ..common.augmentation import DIMP_AUGMENTATION, AugmentationParams, augment_initial_patch, expanded_patch_size
from ..common.augmentation import feature_dropout as dropout_copies
from ..common.frames import check_box, check_frame_size, frame_to_tensor
from ..common.iou_refine import (
    IoUPredictor,
    iounet_modulation,
    iounet_predictor,
    refine_box,
)
from ..common.localization import Localization, localize, peak
from ..common.memory import SampleMemory
from ..common.params import OnlineTrackerParams
from ..common.patches import Patch, place_patch, sample_patch

__all__ = ["DiMPTracker", "DiMPTrackerParams", "create_dimp_tracker"]

_IOU_AUGMENTATION_KINDS = ("identity", "shift", "fliplr", "blur")  # samples whose box is exact for the IoU-Net


@dataclass
class DiMPTrackerParams(OnlineTrackerParams):
    """Online-tracking settings (defaults = pytracking's ``dimp50`` parameter file).

    The sampling, memory, localisation and IoU-Net settings are :class:`..common.params.OnlineTrackerParams`;
    ``image_sample_size`` None means the network's crop size (18 * 16 = 288 for DiMP-50/18). super-DiMP uses
    ``border_mode='inside_major'`` with ``patch_max_scale_change=1.5``.
    """

    augmentation: AugmentationParams = DIMP_AUGMENTATION
    train_skipping: int = 20
    sample_memory_size: int = 50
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


def _dimp_network(net: nn.Module) -> nn.Module:
    """The DiMP network itself, also through a wrapper that keeps it as an attribute (e.g. a FusedModel)."""
    for candidate in (net, *(getattr(net, n, None) for n in ("model", "net", "module"))):
        if isinstance(candidate, nn.Module) and all(
            hasattr(candidate, a) for a in ("feature_extractor", "classifier", "bb_regressor")
        ):
            return candidate
    raise TypeError(
        f"{type(net).__name__} is not a DiMP network (it needs .feature_extractor, .classifier and .bb_regressor)"
    )


class DiMPTracker:
    """Single-object online tracker for a (plain or fused) DiMP network; see the module docstring."""

    def __init__(self, net: nn.Module, params: DiMPTrackerParams | None = None, **overrides: Any) -> None:
        valid = [f.name for f in fields(DiMPTrackerParams)]
        unknown = sorted(set(overrides) - set(valid))
        if unknown:
            raise TypeError(f"unknown DiMP tracker parameter(s) {unknown}; valid: {valid}")
        self.params = replace(params if params is not None else DiMPTrackerParams(), **overrides)
        self.net = net
        net.eval()  # tracking runs the network (and any attached adapter) in inference mode
        self.inner = _dimp_network(net)
        self.classifier = self.inner.classifier
        self.bb_regressor = self.inner.bb_regressor
        config = getattr(self.inner, "config", None)
        if config is None:
            raise TypeError("the DiMP network has no .config (build it with fa.trackers.create)")
        self.stride = int(config.stride)
        self.filter_size = int(self.classifier.filter_size)
        self.sample_size = int(self.params.image_sample_size or config.crop_size)
        if self.sample_size % self.stride:
            raise FusionAdapterError(
                f"image_sample_size {self.sample_size} must be a multiple of the network's stride {self.stride}"
            )
        self.feature_sz = self.sample_size // self.stride
        first = next(iter(net.parameters()), None)
        default = first.device if first is not None else torch.device("cpu")
        self.device = torch.device(self.params.device) if self.params.device else default
        self.frame_num = 0

    # ------------------------------------------------------------------ network
    def _backbone(self, patches: torch.Tensor) -> dict[str, torch.Tensor]:
        """Backbone features (layer2, layer3) of 0..255 patches (N, 3, S, S), ImageNet-normalised first."""
        return self.inner.extract_backbone_features(IMAGENET(patches / 255.0))

    def _classification_features(self, backbone: dict[str, torch.Tensor]) -> torch.Tensor:
        """Classification features through ``classifier.feature_extractor`` (where a fusion adapter hooks in)."""
        self.num_classification_calls += 1
        return self.inner.extract_classification_feat(backbone)

    def _scores(self, test_x: torch.Tensor) -> torch.Tensor:
        """The filter's target score map (oH, oW) on one sample's classification features."""
        return self.classifier.classify(self.filter, test_x)[0, 0]

    def _iou_predictor(self, backbone: dict[str, torch.Tensor]) -> IoUPredictor:
        """Predicted IoU of proposals (1, P, 4) in this sample with the first frame's target."""
        with torch.no_grad():
            iou_feat = self.bb_regressor.get_iou_feat(self.inner.get_backbone_bbreg_feat(backbone))
        return iounet_predictor(self.bb_regressor, self.iou_modulation, iou_feat)

    # ------------------------------------------------------------------ geometry
    def _cell_offset(self) -> float:
        """Score cell j is centred at sample pixel (j + offset) * stride (the classifier's label convention)."""
        return (self.filter_size % 2) / 2

    def _sample_center(self) -> torch.Tensor:
        """Sample centre: the target, moved half a cell when the score grid has no cell at the sample centre."""
        shift = ((self.feature_sz + self.filter_size) % 2) * self.target_scale * self.stride / 2
        return self.pos + shift

    def _target_box(self) -> torch.Tensor:
        """The current estimate x, y, w, h in image pixels (float64)."""
        return torch.cat([self.pos - self.target_sz / 2, self.target_sz])

    def _set_position(self, pos: torch.Tensor) -> None:
        """Move the target, keeping at least ``target_inside_ratio`` of it inside the image."""
        offset = (self.params.target_inside_ratio - 0.5) * self.target_sz
        height, width = self.image_hw
        upper = torch.tensor([width, height], dtype=torch.float64) - offset
        self.pos = torch.maximum(torch.minimum(pos, upper), offset)

    # ------------------------------------------------------------------ protocol
    def initialize(self, image: np.ndarray, box: Sequence[float]) -> None:
        """Start tracking the object in ``box`` (x, y, w, h) of the first frame."""
        check_attached(self.net)
        p = self.params
        tensor = frame_to_tensor(image, self.device)
        self.image_hw = (int(tensor.shape[-2]), int(tensor.shape[-1]))
        box_t = check_box(box, self.image_hw[1], self.image_hw[0])
        self.pos = box_t[:2] + box_t[2:] / 2
        self.target_sz = box_t[2:].clone()
        size = self.sample_size
        self.target_scale = math.sqrt(float((self.target_sz * p.search_area_scale).prod())) / size
        self.base_target_sz = self.target_sz / self.target_scale
        image_wh = torch.tensor([self.image_hw[1], self.image_hw[0]], dtype=torch.float64)
        self.min_scale_factor = float((10 / self.base_target_sz).max())
        self.max_scale_factor = float((image_wh / self.base_target_sz).min())
        self.generator = torch.Generator().manual_seed(p.seed)
        self.frame_num = 1
        self.num_classification_calls = 0
        self.filter_update_frames: list[int] = []
        self.last_flag = "normal"
        self.last_localization: Localization | None = None

        # The sample the first frame would be tracked in (border handling included) fixes scale and offset.
        tl, (side, _) = place_patch(self.pos, self.target_scale * size, self.image_hw, p.border_mode,
                                    p.patch_max_scale_change)
        self.search_area_box = [float(tl[0]), float(tl[1]), side, side]
        scale = side / size
        offset = (self.pos - (tl + side / 2)) / scale  # target centre relative to the sample centre (x, y)
        global_shift = (round(float(offset[1])), round(float(offset[0])))
        augmentation = p.augmentation if p.use_augmentation else AugmentationParams()
        big_h, big_w = expanded_patch_size((size, size), augmentation.expansion_factor)
        expanded = sample_patch(tensor, self.pos, (big_w * scale, big_h * scale), (big_w, big_h), "replicate")
        samples, transforms = augment_initial_patch(expanded.image, (size, size), augmentation, self.generator,
                                                    global_shift=global_shift)
        box_sz = (self.target_sz / scale).float()
        shifts = torch.tensor([[t.shift[1], t.shift[0]] for t in transforms], dtype=torch.float32)
        boxes = torch.cat([size / 2 + shifts - box_sz / 2, box_sz.expand(len(transforms), 2)], dim=1)

        with torch.no_grad():
            backbone = self._backbone(samples)
            feats = self._classification_features(backbone)
            if augmentation.dropout is not None and augmentation.dropout[0] > 0:
                num, prob = augmentation.dropout
                feats = torch.cat([feats, dropout_copies(feats, num, prob, self.generator)])
                boxes = torch.cat([boxes, boxes[:1].expand(num, 4)])
            boxes = boxes.to(self.device)
            self.filter = self.classifier.get_filter(feats, boxes, num_iter=p.net_opt_iter, compute_losses=False)[0]
        self.memory: SampleMemory | None = None
        if p.update_classifier:
            self.memory = SampleMemory(p.sample_memory_size, p.learning_rate, p.init_samples_minimum_weight)
            self.memory.initialize(feats, boxes)
        if p.use_iou_net:
            count = 1
            if p.iounet_augmentation:
                while count < len(transforms) and transforms[count].kind in _IOU_AUGMENTATION_KINDS:
                    count += 1
            self.iou_modulation = iounet_modulation(
                self.bb_regressor, self.inner.get_backbone_bbreg_feat(backbone), boxes[:count]
            )

    def track(self, image: np.ndarray) -> tuple[list[float], float]:
        """Locate the target in the next frame; returns (box x, y, w, h, peak score)."""
        check_attached(self.net)
        if self.frame_num == 0:
            raise StateError("call initialize(image, box) before track(image)")
        p = self.params
        tensor = frame_to_tensor(image, self.device)
        check_frame_size(tensor, self.image_hw)
        self.frame_num += 1
        patch = sample_patch(tensor, self._sample_center(), self.target_scale * self.sample_size, self.sample_size,
                             p.border_mode, p.patch_max_scale_change)
        self.search_area_box = patch.region
        with torch.no_grad():
            backbone = self._backbone(patch.image)
            test_x = self._classification_features(backbone)
            scores = self._scores(test_x)
        if p.score_preprocess == "exp":
            scores = scores.exp()
        result = self._localize(scores.float().cpu(), patch)
        self.last_localization = result
        self.last_flag = result.flag

        if result.flag != "not_found":
            self._set_position(self._cell_to_image(result.peak, patch))
            if p.use_iou_net:
                update_scale = p.update_scale_when_uncertain or result.flag != "uncertain"
                self._refine(backbone, patch, update_scale)

        if p.update_classifier and result.flag in ("normal", "hard_negative"):
            self._update_classifier(test_x, patch, hard_negative=result.flag == "hard_negative")
        return [float(v) for v in self._target_box()], result.max_score

    # ------------------------------------------------------------------ steps
    def _cell_to_image(self, cell: tuple[int, int], patch: Patch) -> torch.Tensor:
        """Image position (x, y) of score cell (row, col)."""
        offset = self._cell_offset()
        sample_xy = (torch.tensor([cell[1], cell[0]], dtype=torch.float64) + offset) * self.stride
        return patch.tl + sample_xy * patch.scale

    def _localize(self, scores: torch.Tensor, patch: Patch) -> Localization:
        if not self.params.advanced_localization:
            max_score, cell = peak(scores)
            return Localization("normal", cell, max_score)
        previous = (self.pos - patch.tl) / patch.scale / self.stride - self._cell_offset()  # (x, y) in cells
        return localize(scores, self.target_sz / patch.scale, (float(previous[1]), float(previous[0])), self.stride,
                        self.params.localization)

    def _refine(self, backbone: dict[str, torch.Tensor], patch: Patch, update_scale: bool) -> None:
        """IoU-Net refinement of the box around the current estimate (position, size and, if asked, scale)."""
        estimate = patch.box_to_patch(self._target_box())
        predict = self._iou_predictor(backbone)
        refined = refine_box(predict, estimate, self.params.box_refinement, self.generator, self.device)
        if refined is None:
            return
        box = patch.box_to_image(refined.box)
        height, width = self.image_hw
        size = torch.minimum(box[2:], torch.tensor([width, height], dtype=torch.float64))
        self.target_sz = size
        self._set_position(box[:2] + box[2:] / 2)
        if update_scale:
            scale = math.sqrt(float(size.prod() / self.base_target_sz.prod()))
            self.target_scale = min(max(scale, self.min_scale_factor), self.max_scale_factor)

    def _update_classifier(self, test_x: torch.Tensor, patch: Patch, hard_negative: bool) -> None:
        """Store the frame's sample and run the filter optimiser when it is due."""
        p = self.params
        assert self.memory is not None
        box = patch.box_to_patch(self._target_box()).float().to(self.device)
        self.memory.update(test_x, box, learning_rate=p.hard_negative_learning_rate if hard_negative else None)
        if hard_negative:
            num_iter = p.net_opt_hn_iter
        elif (self.frame_num - 1) % p.train_skipping == 0:
            num_iter = p.net_opt_update_iter
        else:
            num_iter = 0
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
