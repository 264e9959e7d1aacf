"""ToMP's online tracking procedure behind ``initialize(image, box)`` / ``track(image) -> (box, score)``.

Per frame: crop a square search region of ``search_area_scale`` times the target's size (moved and
shrunk to stay inside the image), run the backbone once, then the head on the memory and the new crop:
the memory keeps the *backbone* (layer3) features of the first frame and of the latest confident
frames, and the head's feature extractor runs on them again every frame, as pytracking's tracker does
(so a fusion adapter hooked onto ``head.feature_extractor`` sees the memory frames' features each
frame). The classification filter is predicted from every memory frame, the box-regression filter
from the first frame only. The box is read from the dense ltrb map at the score peak; a peak below
``target_not_found_threshold`` keeps the previous box and widens the search area to the recent
larger target scales; frames whose peak exceeds ``conf_ths`` (and that show no distractor) enter the
memory.

Images are HxWx3 uint8 RGB numpy arrays; grayscale (HxW or HxWx1) frames are replicated to three
channels and RGBA frames lose their alpha channel. Boxes are x, y, w, h in pixels (continuous
coordinates: the box covers [x, x+w) x [y, y+h)). Building a tracker puts the network (and an
attached adapter) in eval mode. After each ``track`` call ``search_area_box`` holds the searched
region (x, y, w, h) and ``last_flag`` the localisation outcome (normal / hard_negative / uncertain /
not_found).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from ...attach import check_attached
from ...binding import IMAGENET, label_sigma
from ...errors import FusionAdapterError, StateError
from ..common.frames import check_box, check_frame_size, frame_to_tensor
from ..common.localization import DEFAULT_LOCALIZATION, LocalizationParams, localize
from ..common.patches import sample_patch
from ..common.tracker import FamilyTracker
from .training import SEARCH_AREA_FACTOR, gaussian_labels, ltrb_targets


@dataclass
class ToMPTrackerParams:
    """Online-tracking settings (defaults = pytracking's ToMP-50 parameters)."""

    search_area_scale: float = SEARCH_AREA_FACTOR
    sample_memory_size: int = 2
    conf_ths: float = 0.9
    target_not_found_threshold: float = DEFAULT_LOCALIZATION.target_not_found_threshold
    distractor_threshold: float = DEFAULT_LOCALIZATION.distractor_threshold
    hard_negative_threshold: float = DEFAULT_LOCALIZATION.hard_negative_threshold
    target_neighborhood_scale: float = DEFAULT_LOCALIZATION.target_neighborhood_scale
    displacement_scale: float = DEFAULT_LOCALIZATION.displacement_scale
    search_area_rescaling_at_occlusion: bool = True
    border_mode: str = "inside_major"
    patch_max_scale_change: float = 1.5
    output_sigma_factor: float = 0.25
    min_box_size: float = 10.0
    device: str | None = None

    def __post_init__(self) -> None:
        if self.border_mode not in ("inside_major", "replicate"):
            raise FusionAdapterError(f"border_mode must be 'inside_major' or 'replicate', got {self.border_mode!r}")
        if self.sample_memory_size < 1:
            raise FusionAdapterError("sample_memory_size must be at least 1 (the first frame)")
        if self.search_area_scale <= 0 or self.patch_max_scale_change < 1:
            raise FusionAdapterError("search_area_scale must be > 0 and patch_max_scale_change >= 1")


class ToMPTracker(FamilyTracker):
    """Single-object online tracker for a (plain or fused) ToMP network; see the module docstring."""

    params_class = ToMPTrackerParams
    family = "ToMP"
    network_attributes = ("feature_extractor", "head")

    def __init__(self, net: nn.Module, params: ToMPTrackerParams | None = None, **overrides: Any) -> None:
        super().__init__(net, params, **overrides)
        self.backbone, self.head = self.inner.feature_extractor, self.inner.head
        self.head_layer = self.config.head_layer
        self.stride = self.config.stride
        self.feature_sz = self.config.feature_sz
        self.crop_size = self.config.crop_size
        self.sigma = label_sigma(self.params.output_sigma_factor, self.params.search_area_scale, self.feature_sz)
        self.frame_num = 0

    # ------------------------------------------------------------------ input checks
    def _to_tensor(self, image: np.ndarray) -> torch.Tensor:
        """A checked frame as a float tensor (1, 3 + aux channels, H, W), values 0..255, on the tracker's device."""
        return frame_to_tensor(image, self.device, self.aux_channels)

    def _check_box(self, box: Sequence[float], width: int, height: int) -> torch.Tensor:
        """The checked box x, y, w, h as float64 (see trackers.common.frames.check_box)."""
        return check_box(box, width, height)

    # ------------------------------------------------------------------ geometry
    def _crop(self, image: torch.Tensor, center: torch.Tensor, side: float) -> tuple[torch.Tensor, torch.Tensor, float]:
        """Square crop (1, 3, S, S) of ``side`` image pixels around ``center`` (x, y); returns it, its
        top-left corner (x, y) in image coordinates and its side after the border handling."""
        patch = sample_patch(image, center, side, self.crop_size, self.params.border_mode,
                             self.params.patch_max_scale_change)
        return patch.image, patch.tl, patch.size[0]

    def _sample_center(self) -> torch.Tensor:
        """Crop centre: the target centre, moved half a cell for even grids so the target sits on a cell centre."""
        offset = ((self.feature_sz + 1) % 2) * self.target_scale * self.stride / 2
        return self.center + offset

    def _box_in_crop(self, tl: torch.Tensor, side: float) -> torch.Tensor:
        scale = side / self.crop_size
        xy = (self.center - self.target_sz / 2 - tl) / scale
        return torch.cat([xy, self.target_sz / scale]).float()

    # ------------------------------------------------------------------ network
    @torch.no_grad()
    def _backbone(self, patch: torch.Tensor) -> torch.Tensor:
        return self.backbone(IMAGENET.stacked(patch / 255.0), [self.head_layer])[self.head_layer]

    @torch.no_grad()
    def _classify(self, test_x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.num_stored
        train_feat = self.head.extract_head_feat(self.memory[:n])
        test_feat = self.head.extract_head_feat(test_x)
        ltrb, _ = ltrb_targets(self.memory_boxes[:n], self.feature_sz, self.stride, self.crop_size)
        cls_w, breg_w, cls_enc, breg_enc = self.head.get_filter_and_features_in_parallel(
            train_feat, test_feat, self.memory_labels[:n].unsqueeze(1), 1, ltrb
        )
        return self.head.classifier(cls_enc, cls_w), self.head.bb_regressor(breg_enc, breg_w)

    # ------------------------------------------------------------------ protocol
    def initialize(self, image: np.ndarray, box: Sequence[float]) -> None:
        """Start tracking the object in ``box`` (x, y, w, h) of the first frame."""
        check_attached(self.net)
        tensor = self._to_tensor(image)
        self.image_hw = tuple(tensor.shape[-2:])
        box = self._check_box(box, self.image_hw[1], self.image_hw[0])
        self.center = box[:2] + box[2:] / 2
        self.target_sz = box[2:].clone()
        self.target_scale = math.sqrt(float((self.target_sz * self.params.search_area_scale).prod())) / self.crop_size
        self.base_target_sz = self.target_sz / self.target_scale
        self.target_scales: list[float] = []
        self.not_found_count = 0
        self.frame_num = 1

        patch, tl, side = self._crop(tensor, self.center, self.target_scale * self.crop_size)
        self.search_area_box = [float(tl[0]), float(tl[1]), side, side]
        self.last_flag = "normal"
        feat = self._backbone(patch)
        size = self.params.sample_memory_size
        self.memory = feat.new_zeros(size, *feat.shape[1:])
        self.memory_labels = feat.new_zeros(size, self.feature_sz, self.feature_sz)
        self.memory_boxes = feat.new_zeros(size, 4)
        self.num_stored = 0
        self._next_slot = 1
        self._store(feat, tl, side)

    def _store(self, feat: torch.Tensor, tl: torch.Tensor, side: float) -> None:
        if self.num_stored < self.params.sample_memory_size:
            slot = self.num_stored
            self.num_stored += 1
        elif self.params.sample_memory_size == 1:
            return  # the first frame alone is the memory
        else:
            slot = self._next_slot
            self._next_slot = 1 + self._next_slot % (self.params.sample_memory_size - 1)
        box = self._box_in_crop(tl, side).to(feat.device)
        self.memory[slot] = feat[0]
        self.memory_boxes[slot] = box
        self.memory_labels[slot] = gaussian_labels(box, self.feature_sz, self.stride, self.sigma)

    def track(self, image: np.ndarray) -> tuple[list[float], float]:
        """Locate the target in the next frame; returns (box x, y, w, h, peak score)."""
        check_attached(self.net)
        if self.frame_num == 0:
            raise StateError("call initialize(image, box) before track(image)")
        tensor = self._to_tensor(image)
        check_frame_size(tensor, self.image_hw)
        self.frame_num += 1
        patch, tl, side = self._crop(tensor, self._sample_center(), self.target_scale * self.crop_size)
        self.search_area_box = [float(tl[0]), float(tl[1]), side, side]
        test_x = self._backbone(patch)
        scores, bbox_preds = self._classify(test_x)
        score_map = scores[0, 0].float().cpu()
        scale = side / self.crop_size
        flag, peak = self._localize(score_map, tl, scale)
        self.last_flag = flag
        max_score = float(score_map.max())

        if flag != "not_found":
            ltrb = bbox_preds[0, 0, :, peak[0], peak[1]].double().cpu() * self.crop_size
            cell = (torch.tensor([peak[1], peak[0]], dtype=torch.float64) + 0.5) * self.stride
            x1y1 = tl + (cell - ltrb[:2]) * scale
            x2y2 = tl + (cell + ltrb[2:]) * scale
            box = self._clip(torch.cat([x1y1, x2y2 - x1y1]))
            self.center = box[:2] + box[2:] / 2
            self.target_sz = box[2:]
            self.target_scale = math.sqrt(float(self.target_sz.prod() / self.base_target_sz.prod()))
            self.target_scales.append(self.target_scale)
        elif self.params.search_area_rescaling_at_occlusion:
            self._rescale_search_area()

        if flag in ("normal", "hard_negative") and max_score > self.params.conf_ths:
            self._store(test_x, tl, side)
        out = torch.cat([self.center - self.target_sz / 2, self.target_sz])
        return [float(v) for v in out], max_score

    def _clip(self, box: torch.Tensor) -> torch.Tensor:
        """Keep the box inside the image with at least ``min_box_size`` pixels per side (less for tiny images)."""
        height, width = self.image_hw
        min_w = min(self.params.min_box_size, width)
        min_h = min(self.params.min_box_size, height)
        x1 = box[0].clamp(0, width - min_w)
        y1 = box[1].clamp(0, height - min_h)
        x2 = torch.maximum(x1 + min_w, (box[0] + box[2]).clamp(max=width))
        y2 = torch.maximum(y1 + min_h, (box[1] + box[3]).clamp(max=height))
        return torch.stack([x1, y1, x2 - x1, y2 - y1])

    def _rescale_search_area(self) -> None:
        """While the target is lost, search at the mean of recent target scales at least as large as the last."""
        if not self.target_scales:
            return
        self.not_found_count += 1
        count = max(2, min(30, self.not_found_count))
        history = torch.tensor(self.target_scales[-60:])
        history = history[history >= history[-1]][-count:]
        self.target_scale = float(history.mean())

    def _localize(self, scores: torch.Tensor, tl: torch.Tensor, scale: float) -> tuple[str, tuple[int, int]]:
        """Classify the frame as normal / hard_negative / uncertain / not_found and pick the peak cell (row, col)."""
        p = self.params
        previous = (self.center - tl) / scale / self.stride - 0.5  # previous target centre in cell indices (x, y)
        result = localize(
            scores,
            self.target_sz / scale,
            (float(previous[1]), float(previous[0])),
            self.stride,
            LocalizationParams.of(p),
        )
        return result.flag, result.peak


def create_tomp_tracker(net: nn.Module, **params: Any) -> ToMPTracker:
    """The binding's ``tracker_factory``: ``ToMPTracker(net, **params)`` with ToMPTrackerParams fields."""
    return ToMPTracker(net, **params)
