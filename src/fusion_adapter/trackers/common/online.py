"""What DiMP's and ATOM's online trackers share: target state, the first frame's augmented samples, the search
patch, localisation, IoU-Net refinement and the update schedule.

A family's tracker derives from :class:`OnlineTracker` and supplies its network (``network_attributes`` name what
it must have), its classifier (learning it in ``initialize``, scoring with ``_scores``) and its score grid
(``_score_grid``: the size of a score cell in sample pixels and where cell 0 sits). Everything geometric is here
once, so both families crop, localise, refine and bound the target identically.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from ...attach import check_attached
from ...errors import FusionAdapterError, StateError
from .augmentation import AugmentationParams, augment_initial_patch, expanded_patch_size
from .augmentation import feature_dropout as dropout_copies
from .frames import check_box, check_frame_size, frame_to_tensor
from .iou_refine import IoUPredictor, iounet_modulation, iounet_predictor, refine_box
from .localization import Localization, localize, peak
from .params import OnlineTrackerParams
from .patches import Patch, place_patch, sample_patch
from .tracker import FamilyTracker

__all__ = ["InitialSamples", "OnlineTracker"]

#: Augmentations whose target box is exact, so the IoU-Net may learn its modulation from them.
IOU_AUGMENTATION_KINDS = ("identity", "shift", "fliplr", "blur")


@dataclass
class InitialSamples:
    """The first frame's augmented samples (N, C, S, S), their transforms, target boxes (x, y, w, h) and centres
    (x, y) in sample pixels."""

    images: Tensor
    transforms: list
    boxes: Tensor
    centers: Tensor

    def with_dropout(self, feats: Tensor, augmentation: AugmentationParams, generator: torch.Generator) -> Tensor:
        """``feats`` with the feature-dropout copies of the unaugmented sample appended (boxes and centres too)."""
        if augmentation.dropout is None or augmentation.dropout[0] <= 0:
            return feats
        num, prob = augmentation.dropout
        self.boxes = torch.cat([self.boxes, self.boxes[:1].expand(num, 4)])
        self.centers = torch.cat([self.centers, self.centers[:1].expand(num, 2)])
        return torch.cat([feats, dropout_copies(feats, num, prob, generator)])


class OnlineTracker(FamilyTracker):
    """The online-tracking skeleton of DiMP and ATOM over a plain or fused network; see the module docstring."""

    params_class: ClassVar[type[OnlineTrackerParams]] = OnlineTrackerParams
    family: ClassVar[str] = "online"
    network_attributes: ClassVar[tuple[str, ...]] = ("feature_extractor", "bb_regressor")
    #: What the tracker computes gradients for (said when torch.inference_mode() is refused).
    gradient_steps: ClassVar[str] = "refines boxes by gradient ascent"

    def __init__(self, net: nn.Module, params: OnlineTrackerParams | None = None, **overrides: Any) -> None:
        super().__init__(net, params, **overrides)
        self.bb_regressor = self.inner.bb_regressor
        self.stride = int(self.config.stride)
        self.sample_size = int(self.params.image_sample_size or self.config.crop_size)
        if self.sample_size % self.stride:
            raise FusionAdapterError(
                f"image_sample_size {self.sample_size} must be a multiple of the network's stride {self.stride}"
            )
        self.feature_sz = self.sample_size // self.stride
        self.frame_num = 0

    # ------------------------------------------------------------------ family hooks
    def _scores(self, test_x: Tensor) -> Tensor:
        """The classifier's score map (h, w) on one sample's classification features."""
        raise NotImplementedError

    def _score_grid(self) -> tuple[float, float]:
        """(cell size in sample pixels, offset): score cell j is centred at sample pixel (j + offset) * cell size."""
        raise NotImplementedError

    def _sample_center(self) -> Tensor:
        """Where the search sample is centred (x, y): the target."""
        return self.pos

    # ------------------------------------------------------------------ first frame
    def _start(self, image: np.ndarray, box: Sequence[float]) -> Tensor:
        """Check the input, set the target state from the first frame's box; the frame as a tensor."""
        check_attached(self.net)
        self._refuse_inference_mode("initialize")
        p = self.params
        tensor = frame_to_tensor(image, self.device, self.aux_channels)
        self.image_hw = (int(tensor.shape[-2]), int(tensor.shape[-1]))
        box_t = check_box(box, self.image_hw[1], self.image_hw[0])
        self.pos = box_t[:2] + box_t[2:] / 2
        self.target_sz = box_t[2:].clone()
        self.target_scale = math.sqrt(float((self.target_sz * p.search_area_scale).prod())) / self.sample_size
        self.base_target_sz = self.target_sz / self.target_scale
        image_wh = torch.tensor([self.image_hw[1], self.image_hw[0]], dtype=torch.float64)
        self.min_scale_factor = float((10 / self.base_target_sz).max())
        self.max_scale_factor = float((image_wh / self.base_target_sz).min())
        self.generator = torch.Generator().manual_seed(p.seed)
        self.frame_num = 1
        self.filter_update_frames: list[int] = []
        self.last_flag = "normal"
        self.last_localization: Localization | None = None
        return tensor

    def _initial_samples(self, tensor: Tensor) -> InitialSamples:
        """The first frame's augmented samples, cut at the scale and offset the first search sample would have
        (border handling included)."""
        p, size = self.params, self.sample_size
        tl, (side, _) = place_patch(self.pos, self.target_scale * size, self.image_hw, p.border_mode,
                                    p.patch_max_scale_change)
        self.search_area_box = [float(tl[0]), float(tl[1]), side, side]
        scale = side / size
        offset = (self.pos - (tl + side / 2)) / scale  # target centre relative to the sample centre (x, y)
        global_shift = (round(float(offset[1])), round(float(offset[0])))
        augmentation = self._augmentation()
        big_h, big_w = expanded_patch_size((size, size), augmentation.expansion_factor)
        expanded = sample_patch(tensor, self.pos, (big_w * scale, big_h * scale), (big_w, big_h), "replicate")
        images, transforms = augment_initial_patch(expanded.image, (size, size), augmentation, self.generator,
                                                   global_shift=global_shift)
        box_sz = (self.target_sz / scale).float()
        shifts = torch.tensor([[t.shift[1], t.shift[0]] for t in transforms], dtype=torch.float32)
        centers = size / 2 + shifts
        boxes = torch.cat([centers - box_sz / 2, box_sz.expand(len(transforms), 2)], dim=1)
        return InitialSamples(images, transforms, boxes, centers)

    def _augmentation(self) -> AugmentationParams:
        return self.params.augmentation if self.params.use_augmentation else AugmentationParams()

    def _learn_iou_modulation(self, backbone: dict[str, Tensor], samples: InitialSamples) -> None:
        """The IoU-Net's modulation vector from the samples whose box is exact (the unaugmented one by default)."""
        if not self.params.use_iou_net:
            return
        count = 1
        if self.params.iounet_augmentation:
            while count < len(samples.transforms) and samples.transforms[count].kind in IOU_AUGMENTATION_KINDS:
                count += 1
        self.iou_modulation = iounet_modulation(
            self.bb_regressor, self.inner.get_backbone_bbreg_feat(backbone), samples.boxes[:count].to(self.device)
        )

    # ------------------------------------------------------------------ every frame
    def _search_patch(self, image: np.ndarray) -> Patch:
        """Check the frame and cut the search sample around the target (``search_area_box`` records it)."""
        check_attached(self.net)
        if self.frame_num == 0:
            raise StateError("call initialize(image, box) before track(image)")
        self._refuse_inference_mode("track")
        p = self.params
        tensor = frame_to_tensor(image, self.device, self.aux_channels)
        check_frame_size(tensor, self.image_hw)
        self.frame_num += 1
        patch = sample_patch(tensor, self._sample_center(), self.target_scale * self.sample_size, self.sample_size,
                             p.border_mode, p.patch_max_scale_change)
        self.search_area_box = patch.region
        return patch

    def _locate(self, scores: Tensor, patch: Patch, backbone: dict[str, Tensor]) -> Localization:
        """Localise the score map; unless the target was lost move to the peak and refine the box with the IoU-Net."""
        result = self._localize(scores, patch)
        self.last_localization = result
        self.last_flag = result.flag
        if result.flag != "not_found":
            self._set_position(self._peak_to_image(result.peak, patch))
            if self.params.use_iou_net:
                update_scale = self.params.update_scale_when_uncertain or result.flag != "uncertain"
                self._refine(backbone, patch, update_scale)
        return result

    def _localize(self, scores: Tensor, patch: Patch) -> Localization:
        """Flag and peak of a score map (normal / hard_negative / uncertain / not_found)."""
        if not self.params.advanced_localization:
            max_score, cell = peak(scores)
            return Localization("normal", cell, max_score)
        cell_size, offset = self._score_grid()
        previous = (self.pos - patch.tl) / patch.scale / cell_size - offset  # (x, y) in cells
        return localize(scores, self.target_sz / patch.scale, (float(previous[1]), float(previous[0])), cell_size,
                        self.params.localization)

    def _peak_to_image(self, cell: tuple[int, int], patch: Patch) -> Tensor:
        """Image position (x, y) of score cell (row, col)."""
        cell_size, offset = self._score_grid()
        sample_xy = (torch.tensor([cell[1], cell[0]], dtype=torch.float64) + offset) * cell_size
        return patch.tl + sample_xy * patch.scale

    def _iou_predictor(self, backbone: dict[str, Tensor]) -> IoUPredictor:
        """Predicted IoU of proposals (1, P, 4) in this sample with the first frame's target."""
        with torch.no_grad():
            iou_feat = self.bb_regressor.get_iou_feat(self.inner.get_backbone_bbreg_feat(backbone))
        return iounet_predictor(self.bb_regressor, self.iou_modulation, iou_feat)

    def _refine(self, backbone: dict[str, Tensor], patch: Patch, update_scale: bool) -> None:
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

    def _due_iterations(self, hard_negative: bool, hard_negative_iter: int, update_iter: int) -> int:
        """Optimiser steps this frame: after a hard negative, else every ``train_skipping`` frames."""
        if hard_negative:
            return hard_negative_iter
        return update_iter if (self.frame_num - 1) % self.params.train_skipping == 0 else 0

    # ------------------------------------------------------------------ state
    def _target_box(self) -> Tensor:
        """The current estimate x, y, w, h in image pixels (float64)."""
        return torch.cat([self.pos - self.target_sz / 2, self.target_sz])

    def _set_position(self, pos: Tensor) -> None:
        """Move the target, keeping at least ``target_inside_ratio`` of it inside the image."""
        offset = (self.params.target_inside_ratio - 0.5) * self.target_sz
        height, width = self.image_hw
        upper = torch.tensor([width, height], dtype=torch.float64) - offset
        self.pos = torch.maximum(torch.minimum(pos, upper), offset)

    def _refuse_inference_mode(self, who: str) -> None:
        if torch.is_inference_mode_enabled():
            raise StateError(
                f"{type(self).__name__}.{who} {self.gradient_steps}, which torch.inference_mode() forbids; run the "
                "tracker under torch.no_grad() (or neither) instead"
            )
