"""What every dataset reader needs of a folder, once: image files by frame number, text files, mask folders and
the collection of a dataset's sequences (``on_error="skip"`` keeps the good ones and says why the others went).

One frame-number rule for every layout: a frame's number is the digits ending its file name, optionally followed
by one sensor letter (``00000001.jpg``, ``v000001.jpg``, ``00001v.jpg``: RGBT234 marks the sensor after the
number, LasHeR before it). A reader of a new layout (registered with ``fa.data.register_dataset``) builds on
these helpers.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from ..errors import FusionAdapterError
from .dataset import ON_ERROR, Dataset, DatasetError, SkippedSequence
from .sequence import FrameReadError, TrackingSequence

__all__ = [
    "FRAME_NUMBER",
    "IMAGE_SUFFIXES",
    "check_on_error",
    "collect",
    "find_masks",
    "frame_number",
    "natural_key",
    "numbered_images",
    "read_text",
]

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"})
#: A frame's number: the digits that end the file name, before one optional sensor letter.
FRAME_NUMBER = re.compile(r"(\d+)[A-Za-z]?$")


def frame_number(path: Path) -> int | None:
    """The frame number of an image file (:data:`FRAME_NUMBER`), None when its name ends in no number."""
    match = FRAME_NUMBER.search(path.stem)
    return int(match.group(1)) if match else None


def natural_key(path: Path) -> list[Any]:
    """Sort key that orders ``seq2`` before ``seq10``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def numbered_images(folder: Path, what: str = "image") -> dict[int, Path]:
    """The image files of ``folder`` by frame number; two files of one number are a DatasetError naming both."""
    numbered: dict[int, Path] = {}
    for path in sorted(folder.iterdir(), key=natural_key):
        number = frame_number(path)
        if path.suffix.lower() not in IMAGE_SUFFIXES or number is None or not path.is_file():
            continue
        if number in numbered:
            raise DatasetError(
                f"two {what} files carry frame number {number}: {numbered[number].name} and {path.name}", folder
            )
        numbered[number] = path
    return numbered


def read_text(path: Path, what: str) -> str:
    """A text file's contents as UTF-8 (a byte-order mark is dropped); DatasetError names the file otherwise."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DatasetError(f"cannot read the {what}: not UTF-8 text ({exc.reason} at byte {exc.start})", path) from None
    except OSError as exc:
        raise DatasetError(f"cannot read the {what} ({exc.strerror or exc})", path) from None


def find_masks(sequence_dir: Path, frames: tuple[Path, ...]) -> tuple[Path, ...] | None:
    """The ``mask/`` image of each frame (paired by frame number), None without a mask folder."""
    mask_dir = sequence_dir / "mask"
    if not mask_dir.is_dir():
        return None
    masks = numbered_images(mask_dir, "mask")
    paths = []
    for frame in frames:
        number = frame_number(frame)
        if number not in masks:
            raise DatasetError(f"no mask for frame {frame.name} (mask numbering must follow the frames)", mask_dir)
        paths.append(masks[number])
    return tuple(paths)


def check_on_error(on_error: str) -> None:
    """Refuse an ``on_error`` other than ``"raise"`` and ``"skip"``."""
    if on_error not in ON_ERROR:
        raise FusionAdapterError(f"on_error must be 'raise' or 'skip', got {on_error!r}")


def collect(
    dataset: str, root: Path | None, candidates: Iterable[tuple[str, Callable[[], TrackingSequence]]], on_error: str
) -> Dataset:
    """A dataset of the sequences ``candidates`` build (name, builder); with ``on_error="skip"`` a sequence whose
    files are bad is left out and listed in ``dataset.skipped`` with the reason."""
    sequences, skipped = [], []
    for name, build in candidates:
        try:
            sequences.append(build())
        except (DatasetError, FrameReadError) as exc:
            if on_error == "raise":
                raise
            skipped.append(SkippedSequence(name, str(exc)))
    return Dataset(dataset, sequences, skipped, root)
