"""OSTrack's online tracker (``lib/test/tracker/ostrack.py``) behind ``initialize(image, box)`` / ``track(image)``.

The first frame gives the template: a square crop of ``template_factor`` (2) times the target's size, resized to
the network's template size; it is never updated. Every frame then crops a square of ``search_factor`` (4; 5 for
the 384 px network) times the previous box around its centre, resized to the search size, runs the network on
template and search, multiplies the score map by a centred 2-D Hann window, reads the box at its peak
(``box_head.cal_bbox``), maps it back around the previous centre and clips it to stay ``clip_margin`` (10) pixels
inside the image. The confidence of a frame is the peak of the windowed score map.

Crops are OSTrack's ``sample_target``: the crop corner rounded to whole pixels, the parts outside the image padded
with zeros, then an OpenCV bilinear resize of the uint8 crop, so that boxes match OSTrack's own tracker. With a CE
network the template mask is OSTrack's ``CTR_POINT`` (the centre template token).

Frames are HxWx3 uint8 RGB numpy arrays (grayscale and RGBA are converted as for every tracker here); a fused network
whose side branches read a second sensor takes stacked frames H x W x (3 + C), cropped whole: the search crop goes to
the network with its aux channels (the hooks hand them to the side branches), the template as RGB.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from ...attach import check_attached
from ...binding import IMAGENET
from ...errors import FusionAdapterError, StateError
from ..common.frames import check_box, check_frame, check_frame_size
from ..common.tracker import FamilyTracker
from .network import OSTrackConfig, ctr_point_mask

__all__ = ["OSTrackTracker", "OSTrackTrackerParams", "clip_box", "create_ostrack_tracker", "hann2d", "sample_target"]


@dataclass
class OSTrackTrackerParams:
    """Online-tracking settings (defaults = OSTrack's ``vitb_256_mae_ce_32x4_ep300`` test settings; the crop sizes
    are the network's)."""

    template_factor: float = 2.0
    search_factor: float = 4.0
    clip_margin: float = 10.0
    device: str | None = None

    def __post_init__(self) -> None:
        if not (self.template_factor > 0 and self.search_factor > 0) or self.clip_margin < 0:
            raise FusionAdapterError("template_factor and search_factor must be > 0 and clip_margin >= 0")


def sample_target(image: np.ndarray, box: Sequence[float], factor: float, output_size: int) -> tuple[np.ndarray, float]:
    """OSTrack's crop: a square of ``ceil(sqrt(w * h) * factor)`` pixels around the box centre (corner rounded to a
    whole pixel), zero outside the image, resized to ``output_size`` (bilinear); returns it and the resize factor."""
    x, y, w, h = (float(v) for v in box)
    crop_sz = math.ceil(math.sqrt(w * h) * factor)
    if crop_sz < 1:
        raise FusionAdapterError(f"box {list(box)} is too small to crop ({crop_sz} px at factor {factor})")
    x1 = round(x + 0.5 * w - crop_sz * 0.5)
    y1 = round(y + 0.5 * h - crop_sz * 0.5)
    x2, y2 = x1 + crop_sz, y1 + crop_sz
    height, width = image.shape[:2]
    x1_pad, y1_pad = max(0, -x1), max(0, -y1)
    x2_pad, y2_pad = max(x2 - width + 1, 0), max(y2 - height + 1, 0)
    crop = image[y1 + y1_pad : y2 - y2_pad, x1 + x1_pad : x2 - x2_pad]
    if crop.size == 0:
        raise FusionAdapterError(f"the crop around box {list(box)} lies outside the {width}x{height} image")
    padded = cv2.copyMakeBorder(crop, y1_pad, y2_pad, x1_pad, x2_pad, cv2.BORDER_CONSTANT, value=0)
    resized = cv2.resize(padded, (output_size, output_size), interpolation=cv2.INTER_LINEAR)
    return resized.reshape(output_size, output_size, -1), output_size / crop_sz


def hann2d(size: int, device: torch.device | str | None = None) -> torch.Tensor:
    """OSTrack's centred 2-D Hann window (1, 1, size, size): ``0.5 * (1 - cos(2 pi k / (size + 1)))``, k = 1..size."""
    k = torch.arange(1, size + 1, dtype=torch.float32)
    window = 0.5 * (1 - torch.cos((2 * math.pi / (size + 1)) * k))
    return (window.view(1, 1, -1, 1) * window.view(1, 1, 1, -1)).to(device)


def clip_box(box: Sequence[float], height: int, width: int, margin: float = 0.0) -> list[float]:
    """OSTrack's ``clip_box``: corners clamped to the image, each side at least ``margin`` and the box starting at
    most ``margin`` before the far edge."""
    x1, y1, w, h = box
    x2, y2 = x1 + w, y1 + h
    x1 = min(max(0, x1), width - margin)
    x2 = min(max(margin, x2), width)
    y1 = min(max(0, y1), height - margin)
    y2 = min(max(margin, y2), height)
    return [x1, y1, max(margin, x2 - x1), max(margin, y2 - y1)]


class OSTrackTracker(FamilyTracker):
    """Single-object online tracker for a (plain or fused) OSTrack network; see the module docstring."""

    params_class = OSTrackTrackerParams
    family = "OSTrack"
    network_attributes = ("backbone", "box_head")
    config_class = OSTrackConfig

    def __init__(self, net: nn.Module, params: OSTrackTrackerParams | None = None, **overrides: Any) -> None:
        super().__init__(net, params, **overrides)
        self.head = self.inner.box_head
        self.window = hann2d(self.config.search_feat_size, self.device)
        self.state: list[float] | None = None

    def _preprocess(self, crop: np.ndarray) -> torch.Tensor:
        """A uint8 crop (S, S, 3 + C) as the network's input (1, 3 + C, S, S): normalised RGB, aux channels / 255."""
        tensor = torch.from_numpy(np.ascontiguousarray(crop)).to(self.device).float().permute(2, 0, 1).unsqueeze(0)
        return IMAGENET.stacked(tensor / 255.0)

    def _frame(self, image: np.ndarray) -> np.ndarray:
        return check_frame(image, self.aux_channels)

    def initialize(self, image: np.ndarray, box: Sequence[float]) -> None:
        """Crop the template around ``box`` (x, y, w, h) of the first frame."""
        check_attached(self.net)
        frame = self._frame(image)
        self.image_hw = frame.shape[:2]
        checked = check_box(box, self.image_hw[1], self.image_hw[0])
        crop, _ = sample_target(frame, checked.tolist(), self.params.template_factor, self.config.template_size)
        self.template = self._preprocess(crop)[:, :3]
        self.template_mask = None
        if self.config.candidate_elimination:
            self.template_mask = ctr_point_mask(self.config.template_feat_size, 1, self.device)
        self.state = [float(v) for v in checked]

    @torch.no_grad()
    def track(self, image: np.ndarray) -> tuple[list[float], float]:
        """Locate the target in the next frame; returns (box x, y, w, h, peak of the windowed score map)."""
        check_attached(self.net)
        if self.state is None:
            raise StateError("call initialize(image, box) before track(image)")
        frame = self._frame(image)
        check_frame_size(torch.from_numpy(frame).permute(2, 0, 1), self.image_hw)
        crop, resize_factor = sample_target(frame, self.state, self.params.search_factor, self.config.search_size)
        out = self.net(template=self.template, search=self._preprocess(crop), ce_template_mask=self.template_mask)
        response = self.window * out["score_map"]
        boxes = self.head.cal_bbox(response, out["size_map"], out["offset_map"]).view(-1, 4)
        box = (boxes.mean(dim=0) * self.config.search_size / resize_factor).tolist()
        height, width = self.image_hw
        self.state = clip_box(self._map_box_back(box, resize_factor), height, width, self.params.clip_margin)
        return list(self.state), float(response.max())

    def _map_box_back(self, box: list[float], resize_factor: float) -> list[float]:
        """A box (cx, cy, w, h) in search-crop pixels at image scale -> x, y, w, h in the image, around the
        previous centre (the crop's centre)."""
        cx_prev = self.state[0] + 0.5 * self.state[2]
        cy_prev = self.state[1] + 0.5 * self.state[3]
        cx, cy, w, h = box
        half_side = 0.5 * self.config.search_size / resize_factor
        cx_real = cx + (cx_prev - half_side)
        cy_real = cy + (cy_prev - half_side)
        return [cx_real - 0.5 * w, cy_real - 0.5 * h, w, h]


def create_ostrack_tracker(net: nn.Module, **params: Any) -> OSTrackTracker:
    """The binding's ``tracker_factory``: ``OSTrackTracker(net, **params)`` with OSTrackTrackerParams fields."""
    return OSTrackTracker(net, **params)
