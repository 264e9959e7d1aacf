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


_JPEG_START = b"\xff\xd8"
_JPEG_END = b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xDA)})  # TEM, RST0..7, SOI, EOI carry no length field


def jpeg_is_complete(data: bytes) -> bool:
    """True when JPEG data reaches its end-of-image marker (FF D9) after its first scan.

    libjpeg decodes a truncated file anyway (the missing rows grey, only a warning on stderr), so the
    marker is checked before decoding. The header segments are walked by their lengths to the first
    start-of-scan (so an EXIF thumbnail's own FF D9 does not count); inside entropy-coded data FF D9
    can only be the real end marker, and data appended after it (e.g. motion photos) is allowed.
    """
    n, pos = len(data), 2
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return True  # not the marker layout this check knows: leave the verdict to the decoder
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
        elif marker == 0xDA:  # start of scan
            return data.find(_JPEG_END, pos + 2) != -1
        elif marker in _STANDALONE_MARKERS:
            pos += 2
        else:
            pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
    return False  # the file ends inside its header, before any image data


def _check_complete(data: bytes, path: str | Path, what: str) -> None:
    """Raise FrameReadError when an image file is visibly cut short (JPEG without EOI, PNG without IEND)."""
    if data.startswith(_JPEG_START) and not jpeg_is_complete(data):
        raise FrameReadError(
            f"{what} {path} is truncated: its JPEG data ends without the end-of-image marker (FF D9), so its "
            "lower part would decode grey; copy or extract the file again (on_error='skip' leaves the sequence out)"
        )
    if data.startswith(_PNG_SIGNATURE) and data.rfind(b"IEND") < len(_PNG_SIGNATURE):
        raise FrameReadError(
            f"{what} {path} is truncated: its PNG data ends before the IEND chunk; copy or extract the file again "
            "(on_error='skip' leaves the sequence out)"
        )


def decode_image_file(path: str | Path, flags: int = cv2.IMREAD_COLOR, what: str = "frame") -> np.ndarray:
    """Read an image file whole and decode it with OpenCV; FrameReadError names the file when it is
    missing, truncated or not an image (a truncated JPEG is refused, not decoded with a grey bottom)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise FrameReadError(f"cannot read {what} {path} ({exc.strerror or exc}); check that the file exists") from None
    _check_complete(data, path, what)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    except cv2.error:
        image = None
    if image is None:
        raise FrameReadError(f"cannot decode {what} {path}: the file is missing, truncated or not an image")
    return image


def read_image(path: str | Path) -> np.ndarray:
    """Decode an image file with OpenCV into an HxWx3 RGB uint8 array (complete files only)."""
    return cv2.cvtColor(decode_image_file(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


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
        return decode_image_file(self.mask_paths[index], cv2.IMREAD_GRAYSCALE, what="mask")
