"""Readers for TOTB, LaSOT, GOT-10k, a plain image folder and a video file.

Each returns a ``Dataset``. Bad data (a groundtruth line with NaN, fewer or more than 4 numbers or a
negative size; a first box without area; a missing, unreadable or truncated frame; more boxes than
frames; flag files of the wrong length) raises ``DatasetError`` naming the file and line with
``on_error="raise"``, or leaves the sequence out with ``on_error="skip"`` and records why in
``dataset.skipped`` (see ``dataset.summary()``). Frames after the last box are not used: a
``DataWarning`` says so and the summary lists them.
"""

from __future__ import annotations

import configparser
import csv
import io
import math
import re
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FusionAdapterError
from ..registry import Registry
from .dataset import Dataset, DatasetError, apply_split, warn_data
from .folders import (
    check_on_error,
    collect,
    find_masks,
    natural_key,
    numbered_images,
    read_text,
)
from .sequence import (
    ATTRIBUTES,
    ImageFrames,
    TrackingSequence,
    VideoFrames,
    count_video_frames,
    read_image,
)

FRAME_FOLDERS = ("img", "color")
GROUNDTRUTH_FILES = ("groundtruth.txt", "groundtruth_rect.txt")
_SEPARATOR = re.compile(r"[,\s;]+")


def parse_boxes(path: str | Path, *, allow_absent: bool = False) -> np.ndarray:
    """Read an x,y,w,h box per line (comma, tab or space separated) and check every line.

    NaN is refused unless ``allow_absent``: then a row of four NaN (an absent target, as VOT and DepthTrack
    mark it) is kept as NaN, and a row NaN in part is still refused.
    """
    path = Path(path)
    lines = read_text(path, "ground-truth file").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise DatasetError("the ground-truth file is empty; it needs one x,y,w,h line per frame", path)
    boxes = np.empty((len(lines), 4), dtype=np.float64)
    for number, line in enumerate(lines, start=1):
        fields = [f for f in _SEPARATOR.split(line.strip()) if f]
        if len(fields) != 4:
            raise DatasetError(f"expected 4 numbers (x,y,w,h), found {len(fields)} in {line.strip()!r}", path, number)
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise DatasetError(f"not a number in {line.strip()!r}", path, number) from None
        nan = [math.isnan(v) for v in values]
        if any(nan) and not allow_absent:
            raise DatasetError(f"NaN in {line.strip()!r}; mark absent frames in the flag files instead", path, number)
        if any(nan) and not all(nan):
            raise DatasetError(f"NaN in part of {line.strip()!r}; an absent target is a row of four NaN", path, number)
        if any(math.isinf(v) for v in values):
            raise DatasetError(f"infinite value in {line.strip()!r}", path, number)
        if values[2] < 0 or values[3] < 0:
            raise DatasetError(f"negative width or height in {line.strip()!r}", path, number)
        boxes[number - 1] = values
    return boxes


def parse_flags(path: str | Path, count: int, allowed: Iterable[int] = (0, 1)) -> np.ndarray:
    """Read per-frame integer labels (one line of comma-separated values, or one per line)."""
    path = Path(path)
    allowed = set(allowed)
    values: list[int] = []
    text = read_text(path, "label file")
    for number, line in enumerate(text.splitlines(), start=1):
        for field in (f for f in _SEPARATOR.split(line.strip()) if f):
            try:
                value = float(field)
            except ValueError:
                raise DatasetError(f"not a number: {field!r}", path, number) from None
            if value not in allowed:
                raise DatasetError(f"value {field!r} is not one of {sorted(allowed)}", path, number)
            values.append(int(value))
    if len(values) != count:
        raise DatasetError(f"has {len(values)} per-frame values but the ground truth has {count} boxes", path)
    return np.array(values, dtype=np.int64)


def parse_attribute_line(line: str, path: Path, number: int) -> frozenset[str]:
    """Turn 12 comma-separated 0/1 values (order IV,POC,DEF,MB,ROT,BC,SV,FOC,FM,OV,LR,ARC) into names."""
    fields = [f for f in _SEPARATOR.split(line.strip()) if f]
    if len(fields) != len(ATTRIBUTES) or any(f not in ("0", "1") for f in fields):
        raise DatasetError(
            f"expected {len(ATTRIBUTES)} comma-separated 0/1 values ({','.join(ATTRIBUTES)}), got {line.strip()!r}",
            path,
            number,
        )
    return frozenset(name for name, flag in zip(ATTRIBUTES, fields) if flag == "1")


def read_attribute_table(path: str | Path) -> dict[str, frozenset[str]]:
    """Read a benchmark-level ``attributes.csv`` (header ``sequence,IV,POC,...``) into name -> attributes."""
    path = Path(path)
    try:
        rows = list(csv.reader(io.StringIO(read_text(path, "attribute table"), newline="")))
    except csv.Error as exc:
        raise DatasetError(f"cannot parse the attribute table as CSV ({exc})", path) from None
    if not rows or not rows[0] or rows[0][0].strip().lower() != "sequence":
        raise DatasetError("the first line must be the header 'sequence,IV,POC,...'", path, 1)
    header = [h.strip() for h in rows[0][1:]]
    unknown = [h for h in header if h not in ATTRIBUTES]
    if unknown:
        raise DatasetError(f"unknown attribute columns {unknown}; use {', '.join(ATTRIBUTES)}", path, 1)
    table: dict[str, frozenset[str]] = {}
    for number, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) != len(header) + 1 or any(c.strip() not in ("0", "1") for c in row[1:]):
            raise DatasetError(f"expected a name and {len(header)} 0/1 values, got {','.join(row)!r}", path, number)
        table[row[0].strip()] = frozenset(h for h, c in zip(header, row[1:]) if c.strip() == "1")
    return table


def find_frames(sequence_dir: Path) -> tuple[Path, ...]:
    """The numbered frames of a sequence (in img/, color/ or the folder itself), checked for gaps."""
    for folder in [sequence_dir / name for name in FRAME_FOLDERS] + [sequence_dir]:
        if folder.is_dir():
            numbered = numbered_images(folder)
            if numbered:
                break
    else:
        raise DatasetError("no frames found (looked in img/, color/ and the sequence folder)", sequence_dir)
    first = min(numbered)
    if first not in (0, 1):
        raise DatasetError(
            f"frame numbering starts at {numbered[first].name}; frames 0 or 1 onwards are missing", folder
        )
    expected = range(first, first + len(numbered))
    if set(expected) != set(numbered):
        missing = min(set(range(first, max(numbered) + 1)) - set(numbered))
        raise DatasetError(f"frame number {missing} is missing (frames run from {first} to {max(numbered)})", folder)
    for number in expected:
        if numbered[number].stat().st_size == 0:
            raise DatasetError("frame file is empty", numbered[number])
    return tuple(numbered[n] for n in expected)


def _read_meta_info(path: Path) -> dict[str, str]:
    parser = configparser.ConfigParser(interpolation=None)
    try:
        parser.read_string(read_text(path, "meta_info.ini"))
    except configparser.Error as exc:
        raise DatasetError(f"cannot parse ({exc.__class__.__name__})", path) from None
    return {key: value for section in parser.sections() for key, value in parser.items(section)}


def build_sequence(
    sequence_dir: Path,
    *,
    name: str | None = None,
    class_name: str | None = None,
    dataset: str = "",
    attributes: frozenset[str] | None = None,
    groundtruth: Path | None = None,
    check_frames: bool = False,
    warn_unannotated: bool = True,
) -> TrackingSequence:
    """Read one sequence folder of any supported layout (TOTB, LaSOT, GOT-10k, plain image folder).

    Frames after the last ground-truth box are not used: ``meta["unannotated_frames"]`` counts them and a
    ``DataWarning`` says so (``warn_unannotated=False`` leaves the warning to the caller, as the loaders do).
    """
    sequence_dir = Path(sequence_dir)
    if groundtruth is None:
        groundtruth = next((sequence_dir / f for f in GROUNDTRUTH_FILES if (sequence_dir / f).is_file()), None)
        if groundtruth is None:
            raise DatasetError(f"no ground-truth file ({' or '.join(GROUNDTRUTH_FILES)})", sequence_dir)
    boxes = parse_boxes(groundtruth)
    check_init_box(boxes, groundtruth)
    frames = find_frames(sequence_dir)
    if len(boxes) > len(frames):
        raise DatasetError(f"{len(boxes)} boxes but only {len(frames)} frames; frames are missing", groundtruth)
    meta: dict[str, Any] = {"groundtruth": Path(groundtruth)}
    if 1 < len(boxes) < len(frames):
        meta["unannotated_frames"] = len(frames) - len(boxes)  # frames past the last box are not used
        frames = frames[: len(boxes)]
    if check_frames:
        for frame in frames:
            read_image(frame)
    absent = np.zeros(len(boxes), dtype=bool)
    for flag_file in ("full_occlusion.txt", "out_of_view.txt", "absence.label"):
        if (sequence_dir / flag_file).is_file():
            flags = parse_flags(sequence_dir / flag_file, len(boxes)).astype(bool)
            meta[flag_file.split(".")[0]] = flags
            absent |= flags
    if (sequence_dir / "cover.label").is_file():
        meta["cover"] = parse_flags(sequence_dir / "cover.label", len(boxes), allowed=range(9))
    if (sequence_dir / "meta_info.ini").is_file():
        meta["meta_info"] = _read_meta_info(sequence_dir / "meta_info.ini")
        class_name = class_name or meta["meta_info"].get("object_class")
    if (sequence_dir / "nlp.txt").is_file():
        meta["nlp"] = read_text(sequence_dir / "nlp.txt", "language description").strip()
    if (sequence_dir / "attributes.txt").is_file():
        text = read_text(sequence_dir / "attributes.txt", "attributes")
        lines = [(n, line) for n, line in enumerate(text.splitlines(), 1)]
        lines = [(n, line) for n, line in lines if line.strip()]
        if len(lines) != 1:
            raise DatasetError(
                f"expected one line of {len(ATTRIBUTES)} values, found {len(lines)}", sequence_dir / "attributes.txt"
            )
        attributes = parse_attribute_line(lines[0][1], sequence_dir / "attributes.txt", lines[0][0])
    sequence = TrackingSequence(
        name=name or sequence_dir.name,
        frames=ImageFrames(frames),
        gt_boxes=boxes,
        absent=absent,
        class_name=class_name,
        attributes=attributes or frozenset(),
        mask_paths=find_masks(sequence_dir, frames),
        dataset=dataset,
        path=sequence_dir,
        meta=meta,
    )
    if warn_unannotated:
        warn_unannotated_frames([sequence])
    return sequence


def check_init_box(boxes: np.ndarray, groundtruth: str | Path) -> None:
    """Refuse a first box without area: a tracker is initialised with it, so the error must name its line."""
    x, y, w, h = (float(v) for v in boxes[0])
    if not (w > 0 and h > 0):
        raise DatasetError(
            f"the first frame's box ({x:g}, {y:g}, {w:g}, {h:g}) has zero width or height; a tracker is "
            "initialised with it, so it needs w > 0 and h > 0: fix the annotation (or on_error='skip')",
            groundtruth,
            1,
        )


def warn_unannotated_frames(sequences: Iterable[TrackingSequence]) -> None:
    """One DataWarning per sequence whose frames after the last ground-truth box are left out."""
    for sequence in sequences:
        count = sequence.meta.get("unannotated_frames")
        if count:
            where = sequence.meta.get("groundtruth", sequence.path)
            warn_data(
                f"sequence {sequence.name}: {count} frame(s) after the last ground-truth box (frame {len(sequence)}) "
                f"are not used; {where} has {len(sequence.gt_boxes)} boxes for {len(sequence) + count} frames"
            )


def warned(dataset: Dataset) -> Dataset:
    """Warn about the unannotated frames of the sequences a loader returns (after its split)."""
    warn_unannotated_frames(dataset)
    return dataset


def _looks_like_sequence(folder: Path) -> bool:
    return any((folder / f).is_file() for f in GROUNDTRUTH_FILES) or any((folder / d).is_dir() for d in FRAME_FOLDERS)


def _class_layout(root: Path, separator: str) -> list[tuple[Path, str]]:
    """(sequence folder, class) pairs for roots with or without a class level (or one sequence folder)."""
    if not root.is_dir():
        raise DatasetError("dataset root is not a folder; pass the folder that holds the sequences", root)
    if _looks_like_sequence(root):
        return [(root, root.name.rsplit(separator, 1)[0])]
    found = []
    for child in sorted((p for p in root.iterdir() if p.is_dir()), key=natural_key):
        if _looks_like_sequence(child):
            found.append((child, child.name.rsplit(separator, 1)[0]))
            continue
        for grandchild in sorted((p for p in child.iterdir() if p.is_dir()), key=natural_key):
            if _looks_like_sequence(grandchild):
                found.append((grandchild, child.name))
    if not found:
        raise DatasetError("no sequences found (a sequence folder holds groundtruth.txt and img/ or color/)", root)
    return found


def load_totb(
    root: str | Path, *, split: str | None = None, on_error: str = "raise", check_frames: bool = False
) -> Dataset:
    """TOTB (or a TOTB-layout benchmark such as the synthetic one), optionally restricted to a split."""
    check_on_error(on_error)
    root = Path(root)
    table = read_attribute_table(root / "attributes.csv") if (root / "attributes.csv").is_file() else {}
    candidates = [
        (
            folder.name,
            lambda folder=folder, cls=cls: build_sequence(
                folder,
                class_name=cls,
                dataset="totb",
                attributes=table.get(folder.name),
                check_frames=check_frames,
                warn_unannotated=False,
            ),
        )
        for folder, cls in _class_layout(root, "_")
    ]
    return warned(apply_split(collect("totb", root, candidates, on_error), split))


def load_lasot(
    root: str | Path, *, split: str | None = None, on_error: str = "raise", check_frames: bool = False
) -> Dataset:
    """LaSOT (``class/class-N/img/00000001.jpg`` with groundtruth.txt and visibility flags)."""
    check_on_error(on_error)
    root = Path(root)
    candidates = [
        (
            folder.name,
            lambda folder=folder, cls=cls: build_sequence(
                folder, class_name=cls, dataset="lasot", check_frames=check_frames, warn_unannotated=False
            ),
        )
        for folder, cls in _class_layout(root, "-")
    ]
    return warned(apply_split(collect("lasot", root, candidates, on_error), split))


def load_got10k(
    root: str | Path,
    *,
    subset: str | None = None,
    split: str | None = None,
    on_error: str = "raise",
    check_frames: bool = False,
) -> Dataset:
    """GOT-10k: ``root`` is the dataset folder (give ``subset`` train/val/test) or one subset folder."""
    check_on_error(on_error)
    root = Path(root)
    folder = root / subset if subset else root
    if not folder.is_dir():
        raise DatasetError(f"no GOT-10k subset folder {subset!r} here; pass subset='train', 'val' or 'test'", root)
    list_file = folder / "list.txt"
    if list_file.is_file():
        names = [line.strip() for line in read_text(list_file, "sequence list").splitlines() if line.strip()]
    else:
        names = [p.name for p in sorted(folder.iterdir(), key=natural_key) if p.is_dir()]
    if not names:
        raise DatasetError("no GOT-10k sequences found (folders with groundtruth.txt and frames)", folder)
    candidates = [
        (
            name,
            lambda name=name: build_sequence(
                folder / name, dataset="got10k", check_frames=check_frames, warn_unannotated=False
            ),
        )
        for name in names
    ]
    collected = collect(f"got10k-{subset}" if subset else "got10k", folder, candidates, on_error)
    return warned(apply_split(collected, split))


def load_image_folder(
    folder: str | Path,
    *,
    groundtruth: str | Path | None = None,
    name: str | None = None,
    on_error: str = "raise",
    check_frames: bool = False,
) -> Dataset:
    """One sequence from a folder of numbered images and a ground-truth file (default: in the folder)."""
    check_on_error(on_error)
    folder = Path(folder)
    gt = None if groundtruth is None else Path(groundtruth)
    seq_name = name or folder.name

    def build() -> TrackingSequence:
        return build_sequence(
            folder, name=seq_name, dataset="folder", groundtruth=gt, check_frames=check_frames, warn_unannotated=False
        )

    return warned(collect("folder", folder, [(seq_name, build)], on_error))


def load_video(
    path: str | Path, *, groundtruth: str | Path | None = None, name: str | None = None, on_error: str = "raise"
) -> Dataset:
    """One sequence from a video file read with cv2.VideoCapture; ground truth defaults to ``<video>.txt``."""
    check_on_error(on_error)
    path = Path(path)
    gt = path.with_suffix(".txt") if groundtruth is None else Path(groundtruth)
    seq_name = name or path.stem

    def build() -> TrackingSequence:
        if not path.is_file():
            raise DatasetError("video file not found", path)
        boxes = parse_boxes(gt)
        check_init_box(boxes, gt)
        count = count_video_frames(path)
        if len(boxes) > count:
            raise DatasetError(f"{len(boxes)} boxes but the video has only {count} readable frames", gt)
        used = len(boxes) if len(boxes) > 1 else count
        meta: dict[str, Any] = {"groundtruth": gt}
        if used < count:
            meta["unannotated_frames"] = count - used
        return TrackingSequence(
            seq_name, VideoFrames(path, used), boxes, np.zeros(len(boxes), bool), dataset="video", path=path, meta=meta
        )

    return warned(collect("video", path.parent, [(seq_name, build)], on_error))


def _validate_reader(name: str, entry: Any) -> None:
    if not callable(entry):
        raise TypeError(f"dataset kind {name!r}: expected a reader, a callable (root, **options) -> fa.data.Dataset")


def _open(name: str, reader: Callable[..., Dataset], kwargs: dict[str, Any]) -> Dataset:
    return reader(**kwargs)


#: Dataset kinds by name: the built-in readers (this module's and the second-sensor ones of ``multimodal``) and
#: the entry-point group ``fusion_adapter.datasets``; ``register_dataset`` adds one.
DATASET_KINDS: Registry[Callable[..., Dataset]] = Registry(
    "dataset kind", "fusion_adapter.datasets", "fusion_adapter.data.builtin", _validate_reader, _open
)


def register_dataset(name: str, reader: Callable[..., Dataset] | None = None, *, override: bool = False):
    """Register a dataset reader (``reader(root, *, split=None, on_error="raise", **options) -> Dataset``) under
    ``name``; as a decorator (``@register_dataset(name)``) it registers the decorated reader and returns it."""
    return DATASET_KINDS.register(name, reader, override=override)


def dataset_kinds(pattern: str = "*") -> list[str]:
    """Registered dataset kinds matching a wildcard: totb, lasot, got10k, folder, video, depthtrack, ..."""
    return DATASET_KINDS.list(pattern)


def load_dataset(kind: str, root: str | Path, **options: Any) -> Dataset:
    """Open a dataset by kind (:func:`dataset_kinds`: totb, lasot, got10k, folder, video and the second-sensor
    benchmarks depthtrack, vot-rgbd, lasher, rgbt234); options go to its reader (an option it does not take is
    an error naming its options)."""
    return DATASET_KINDS.create(kind, root=root, **options)


register_dataset("totb", load_totb)
register_dataset("lasot", load_lasot)
register_dataset("got10k", load_got10k)
register_dataset("folder", load_image_folder)
register_dataset("video", load_video)
