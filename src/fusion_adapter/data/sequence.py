"""Sequences: ground truth, visibility flags and attributes in memory, frames decoded on demand."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from ..errors import FusionAdapterError

ATTRIBUTES: tuple[str, ...] = ("IV", "POC", "DEF", "MB", "ROT", "BC", "SV", "FOC", "FM", "OV", "LR", "ARC")
ATTRIBUTE_NAMES: dict[str, str] = {
    "IV": "illumination variation",
    "POC": "partial occlusion",
    "DEF": "deformation",
    "MB": "motion blur",
    "ROT": "rotation",
    "BC": "background clutter",
    "SV": "scale variation",
    "FOC": "full occlusion",
    "FM": "fast motion",
    "OV": "out of view",
    "LR": "low resolution",
    "ARC": "aspect ratio change",
}


class FrameReadError(FusionAdapterError, RuntimeError):
    """A frame that was listed could not be decoded (missing, truncated or not an image)."""


class FrameSource(Protocol):
    """Where a sequence's frames come from: image files or a video file."""

    def __len__(self) -> int: ...

    def read(self, index: int) -> np.ndarray: ...

    def __iter__(self) -> Iterator[np.ndarray]: ...


def read_image(path: str | Path) -> np.ndarray:
    """Decode an image file with OpenCV into an HxWx3 RGB uint8 array."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FrameReadError(f"cannot decode frame {path}: the file is missing, truncated or not an image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class ImageFrames:
    """Frames stored as numbered image files."""

    paths: tuple[Path, ...]

    def __len__(self) -> int:
        return len(self.paths)

    def read(self, index: int) -> np.ndarray:
        return read_image(self.paths[index])

    def __iter__(self) -> Iterator[np.ndarray]:
        return (read_image(p) for p in self.paths)


@dataclass(frozen=True)
class VideoFrames:
    """Frames of a video file, decoded with cv2.VideoCapture; ``count`` frames are used."""

    path: Path
    count: int

    def __len__(self) -> int:
        return self.count

    def read(self, index: int) -> np.ndarray:
        if not 0 <= index < self.count:
            raise IndexError(f"frame {index} out of range for {self.path} ({self.count} frames)")
        capture = cv2.VideoCapture(str(self.path))
        try:
            capture.set(cv2.CAP_PROP_POS_FRAMES, index)
            ok, image = capture.read()
        finally:
            capture.release()
        if not ok:
            raise FrameReadError(f"cannot decode frame {index} of video {self.path}")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def __iter__(self) -> Iterator[np.ndarray]:
        capture = cv2.VideoCapture(str(self.path))
        try:
            for index in range(self.count):
                ok, image = capture.read()
                if not ok:
                    raise FrameReadError(f"cannot decode frame {index} of video {self.path}")
                yield cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        finally:
            capture.release()


def count_video_frames(path: str | Path) -> int:
    """Count the frames OpenCV can actually read from a video (the container's count may be wrong)."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise FrameReadError(f"OpenCV cannot open video {path}; check the file and that its codec is supported")
    count = 0
    try:
        while capture.grab():
            count += 1
    finally:
        capture.release()
    return count


@dataclass(eq=False)
class TrackingSequence:
    """One annotated video.

    ``gt_boxes`` is N x 4 (x, y, w, h, float pixels), one row per frame, or a single row when only the
    first frame is annotated (GOT-10k test). ``absent`` marks frames where the target is not visible
    (full occlusion, out of view, GOT-10k absence); ``invalid`` marks rows without a usable box (w or
    h <= 0). ``attributes`` holds names from ``ATTRIBUTES``; ``mask_paths`` the per-frame transparency
    masks when the dataset has them.
    """

    name: str
    frames: FrameSource
    gt_boxes: np.ndarray
    absent: np.ndarray
    class_name: str | None = None
    attributes: frozenset[str] = frozenset()
    mask_paths: tuple[Path, ...] | None = None
    dataset: str = ""
    path: Path | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.gt_boxes = np.asarray(self.gt_boxes, dtype=np.float64).reshape(-1, 4)
        self.absent = np.asarray(self.absent, dtype=bool).reshape(-1)
        if len(self.absent) != len(self.gt_boxes):
            raise FusionAdapterError(
                f"sequence {self.name}: {len(self.absent)} absent flags for {len(self.gt_boxes)} boxes"
            )
        unknown = set(self.attributes) - set(ATTRIBUTES)
        if unknown:
            raise FusionAdapterError(
                f"sequence {self.name}: unknown attributes {sorted(unknown)}; use {', '.join(ATTRIBUTES)}"
            )
        self.attributes = frozenset(self.attributes)

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"TrackingSequence({self.name!r}, class={self.class_name!r}, frames={len(self)})"

    @property
    def init_box(self) -> tuple[float, float, float, float]:
        """The first frame's box, the one a tracker is initialised with."""
        x, y, w, h = (float(v) for v in self.gt_boxes[0])
        return (x, y, w, h)

    @property
    def has_full_groundtruth(self) -> bool:
        """True when every frame has a ground-truth row (False for GOT-10k test sequences)."""
        return len(self.gt_boxes) == len(self)

    @property
    def invalid(self) -> np.ndarray:
        """Rows whose ground-truth box has no area (w or h <= 0)."""
        return ~(self.gt_boxes[:, 2:] > 0).all(1)

    @property
    def visible(self) -> np.ndarray:
        """Frames where the target is present: the ``valid`` argument of ``fa.eval.ope``."""
        return ~self.absent

    def frame(self, index: int) -> np.ndarray:
        """Decode frame ``index`` (RGB uint8)."""
        return self.frames.read(index)

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter(self.frames)

    def mask(self, index: int) -> np.ndarray:
        """Decode the transparency mask of frame ``index`` (HxW uint8)."""
        if self.mask_paths is None:
            raise FusionAdapterError(f"sequence {self.name} has no masks (expected a mask/ folder beside its frames)")
        mask = cv2.imread(str(self.mask_paths[index]), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise FrameReadError(f"cannot decode mask {self.mask_paths[index]}")
        return mask
