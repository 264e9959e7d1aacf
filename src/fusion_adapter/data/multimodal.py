"""RGB-D and RGB-T benchmarks (DepthTrack, VOT-RGBD/CDTB, LasHeR, RGBT234) as stacked sequences.

A multimodal sequence is an ordinary ``TrackingSequence`` whose frame source is a ``StackedFrames``:
``frames.read(i)`` (and iteration) gives H x W x (3 + C) uint8, channels 0-2 the RGB frame, channels 3..
the second sensor's frame prepared by the reader (depth clipped and normalised per frame, grey or
JET-colourised, holes 0; infrared decoded at its full 8 or 16 bits and scaled to 8 as
``ThermalPreprocessing`` states, grey or three channels). ``sequence.meta["aux"]`` describes those channels:
``{"modality": "depth" | "thermal", "channels": C, "preprocessing": {...}}`` (JSON-ready; infrared adds its
files' ``bit_depth`` and, where the sequence gives one, the ``offset_px`` applied to register it), and
``aux_channels(sequence)`` reads C (0 for an RGB-only sequence). Ground-truth rows of NaN mark frames
where the target is absent; ``gt_boxes`` keeps them and ``absent`` flags them.

Load-time problems (an RGB frame without its depth or infrared frame, bad ground truth) raise
``DatasetError`` and follow the readers' ``on_error``; a second-sensor frame without an RGB frame of its
number is not used, and a ``DataWarning`` names it. Read-time problems (sensors of different sizes, 8-bit or
multi-channel depth, infrared that is neither 8- nor 16-bit, undecodable files) raise ``FrameReadError``
naming the sequence and frame (``check_frames=True`` decodes every frame at load time, so these follow
``on_error`` too).
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, ClassVar, Literal

import cv2
import numpy as np

from ..errors import FusionAdapterError
from .dataset import Dataset, DatasetError, apply_split, warn_data
from .folders import check_on_error, collect, find_masks, natural_key, numbered_images, read_text
from .readers import check_init_box, parse_boxes, register_dataset, warned
from .sequence import FrameReadError, TrackingSequence, decode_image_file

_SKIP_HINT = "(on_error='skip' leaves the sequence out)"


def _positive(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
        raise FusionAdapterError(f"DepthPreprocessing {what} must be a positive number of millimetres, got {value!r}")
    return float(value)


class _Preprocessing:
    """What the depth and infrared options share: a ``form`` ("gray": one channel, else three) and dict form."""

    form: str
    forms: ClassVar[tuple[str, str]]  # ("gray", the three-channel form)

    def _check_form(self) -> None:
        if self.form not in self.forms:
            raise FusionAdapterError(
                f"{type(self).__name__} form must be {' or '.join(map(repr, self.forms))}, got {self.form!r}"
            )

    @property
    def channels(self) -> int:
        """How many channels the prepared frame has (1 grey, 3 for the other form)."""
        return 1 if self.form == "gray" else 3

    def to_dict(self) -> dict[str, Any]:
        """The options as JSON-ready values (``type(options)(**d)`` rebuilds them)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def decode(self, source: Path | bytes, label: str) -> np.ndarray:
        """A file (or an encoded buffer) at the depth it was recorded: H x W, or H x W x 3 in RGB order; what
        ``prepare`` turns into the stacked channels. FrameReadError names ``label`` when it cannot be decoded."""
        what = f"{self.sensor} {label}"
        if isinstance(source, bytes):
            image = cv2.imdecode(np.frombuffer(source, np.uint8), cv2.IMREAD_UNCHANGED) if source else None
            if image is None:
                raise FrameReadError(f"cannot decode {what}: the buffer is not a PNG, JPEG or TIFF image")
        else:
            image = decode_image_file(source, cv2.IMREAD_UNCHANGED, what=what)
        if image.ndim == 3 and image.shape[2] in (3, 4):
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
        return image

    def read_file(self, path: Path, label: str, offset: tuple[int, int] | None = None,
                  bit_depth: int | None = None) -> np.ndarray:
        """Decode a file, register it by ``offset`` (:func:`register`) and prepare it; FrameReadError names ``label``
        (frame and sequence) and the fix for a file of the wrong kind, or of another ``bit_depth`` than given."""
        raw = self.decode(path, label)
        if bit_depth is not None and (bits := self.bit_depth(raw, label)) != bit_depth:
            raise FrameReadError(
                f"{label}: the {self.sensor} frame {path.name} is {bits}-bit but the sequence's first {self.sensor} "
                f"frame is {bit_depth}-bit; they would be scaled by different rules: use files of one bit depth"
            )
        return self.prepare(raw if offset is None else register(raw, offset), f"{label} ({path})")


@dataclass(frozen=True)
class DepthPreprocessing(_Preprocessing):
    """How a depth frame (millimetres, 0 = hole) becomes uint8 channels: clip, normalise per frame, grey or JET.

    ``clip_mm=None`` clips each frame at min(3 x the median of its valid depths, ``max_mm``); ``normalise``
    stretches each frame's clipped valid depths to 1..255 (False: 0..clip -> 1..255, one scale for every frame
    when ``clip_mm`` is given); ``form`` "gray" gives one channel, "jet" OpenCV's JET colour map (holes black).
    """

    clip_mm: float | None = None
    max_mm: float = 10000.0
    normalise: bool = True
    form: Literal["gray", "jet"] = "gray"

    forms: ClassVar[tuple[str, str]] = ("gray", "jet")
    modality: ClassVar[str] = "depth"
    sensor: ClassVar[str] = "depth"

    def __post_init__(self) -> None:
        if self.clip_mm is not None:
            object.__setattr__(self, "clip_mm", _positive(self.clip_mm, "clip_mm"))
        object.__setattr__(self, "max_mm", _positive(self.max_mm, "max_mm"))
        if not isinstance(self.normalise, bool):
            raise FusionAdapterError(f"DepthPreprocessing normalise must be True or False, got {self.normalise!r}")
        self._check_form()

    def prepare(self, depth: np.ndarray, label: str) -> np.ndarray:
        """A decoded depth frame (H x W uint16 millimetres) checked and prepared (:func:`prepare_depth`)."""
        if depth.ndim == 3 and depth.shape[2] != 1:
            raise FrameReadError(
                f"depth {label} has {depth.shape[2]} channels; a depth frame is one channel of millimetres "
                "(a 16-bit PNG): use the sensor's raw depth images, not a colourised rendering"
            )
        if depth.dtype != np.uint16:
            raise FrameReadError(
                f"depth {label} is {depth.dtype.itemsize * 8}-bit ({depth.dtype}) where 16-bit millimetres "
                "are expected; an 8-bit copy has lost the depth scale: use the dataset's original 16-bit PNGs"
            )
        return prepare_depth(depth, self)


@dataclass(frozen=True)
class ThermalPreprocessing(_Preprocessing):
    """How an infrared frame becomes uint8 channels, from files of 8 or 16 bits decoded at their full depth.

    ``range=None`` (default): 8-bit infrared is used as stored; 16-bit infrared (raw sensor counts) is scaled per
    frame, its lowest..highest value lo..hi to round(255 (v - lo) / (hi - lo)) (a flat frame gives 0).
    ``range=(lo, hi)``: raw values lo..hi map to 0..255 in every frame, clipped outside, whatever the bit depth
    (one temperature, one grey level, across frames). ``form`` "gray" gives one channel (a colour file is turned
    grey first), "rgb" three (RGB order; a grey file is repeated). Other bit depths (float radiometric TIFFs, 32-bit
    integers) are refused with a FrameReadError.
    """

    form: Literal["gray", "rgb"] = "gray"
    range: tuple[float, float] | None = None

    forms: ClassVar[tuple[str, str]] = ("gray", "rgb")
    modality: ClassVar[str] = "thermal"
    sensor: ClassVar[str] = "infrared"

    def __post_init__(self) -> None:
        self._check_form()
        if self.range is not None:
            values = tuple(self.range) if isinstance(self.range, (list, tuple)) else ()
            if len(values) != 2 or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
                                           for v in values) or not 0 <= values[0] < values[1]:
                raise FusionAdapterError(
                    f"ThermalPreprocessing range must be two raw values 0 <= lo < hi, got {self.range!r}"
                )
            object.__setattr__(self, "range", (float(values[0]), float(values[1])))

    @classmethod
    def bit_depth(cls, image: np.ndarray, label: str) -> int:
        """8 or 16: the bits per value of a decoded infrared frame; FrameReadError for anything else."""
        if image.dtype not in (np.uint8, np.uint16):
            raise FrameReadError(
                f"infrared {label} holds {image.dtype} values; infrared frames are read as 8- or 16-bit images "
                "(sensor counts): convert the files to 8- or 16-bit PNG (or TIFF)"
            )
        return image.dtype.itemsize * 8

    def prepare(self, image: np.ndarray, label: str) -> np.ndarray:
        """A decoded infrared frame (H x W, H x W x 1 or RGB H x W x 3, 8 or 16 bits) as H x W x ``channels`` uint8."""
        bits = self.bit_depth(image, label)
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
            raise FrameReadError(
                f"infrared {label} has shape {image.shape}; send grey (H x W) or RGB (H x W x 3) infrared images"
            )
        values = image.reshape(image.shape[0], image.shape[1], -1)
        if self.form == "gray" and values.shape[2] == 3:
            values = cv2.cvtColor(values, cv2.COLOR_RGB2GRAY)[..., None]
        scaled = self._scale(values, bits)
        return np.repeat(scaled, 3, axis=2) if self.form == "rgb" and scaled.shape[2] == 1 else scaled

    def _scale(self, values: np.ndarray, bits: int) -> np.ndarray:
        """Raw values to uint8 by the rule in the class docstring."""
        if self.range is None and bits == 8:
            return np.ascontiguousarray(values)
        if self.range is not None:
            low, high = self.range
        else:
            low, high = float(values.min()), float(values.max())
        if high <= low:
            return np.zeros(values.shape, np.uint8)
        fraction = np.clip((values.astype(np.float64) - low) / (high - low), 0.0, 1.0)
        return np.rint(255.0 * fraction).astype(np.uint8)


def prepare_depth(depth_mm: np.ndarray, options: DepthPreprocessing | None = None) -> np.ndarray:
    """Depth in millimetres (0 = hole) -> H x W x C uint8 with holes 0 and valid depth 1..255.

    Valid depth d is clipped at c = ``options.clip_mm`` or, when None, min(3 x the frame's median valid depth,
    ``options.max_mm``). ``normalise``: 1 + round(254 (d - lo) / (hi - lo)) over the frame's clipped valid
    depths lo..hi (all 255 when they are equal); otherwise 1 + round(254 d / c). Form "jet" colourises those
    values with OpenCV's COLORMAP_JET (RGB order) and leaves holes black.
    """
    options = options or DepthPreprocessing()
    depth = np.asarray(depth_mm)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise FusionAdapterError(f"prepare_depth needs one H x W depth channel, got an array of shape {depth.shape}")
    if depth.dtype.kind not in "uif" or depth.dtype.itemsize < 2:
        raise FusionAdapterError(
            f"prepare_depth needs depth in millimetres (16-bit or wider integers, or floats), got {depth.dtype}: "
            "8-bit depth has lost its scale; pass the sensor's 16-bit depth"
        )
    valid = depth > 0  # NaN (float input) is a hole too
    prepared = np.zeros(depth.shape, np.uint8)
    if valid.any():
        values = depth[valid].astype(np.float64)
        clip = options.clip_mm if options.clip_mm is not None else min(3.0 * float(np.median(values)), options.max_mm)
        values = np.minimum(values, clip)
        if options.normalise:
            low, high = float(values.min()), float(values.max())
            scaled = (values - low) / (high - low) if high > low else np.ones_like(values)
        else:
            scaled = values / clip
        prepared[valid] = 1 + np.rint(254.0 * scaled).astype(np.uint8)
    if options.form == "gray":
        return prepared[..., None]
    colour = cv2.cvtColor(cv2.applyColorMap(prepared, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    colour[~valid] = 0
    return colour


@dataclass(frozen=True)
class StackedFrames:
    """Frames of two sensors, read as one H x W x (3 + C) uint8 array per frame (RGB first).

    ``offset`` (dx, dy), whole pixels, registers a second sensor whose pixel (x + dx, y + dy) sees what the colour
    pixel (x, y) sees: each frame is shifted onto the colour grid (edge pixels repeated into the strip it uncovers).
    ``bit_depth`` is what every infrared frame must have (the first one's, recorded in ``meta["aux"]``), so that one
    sequence is never scaled by two rules.
    """

    color_paths: tuple[Path, ...]
    aux_paths: tuple[Path, ...]
    prepare: DepthPreprocessing | ThermalPreprocessing
    sequence: str
    offset: tuple[int, int] | None = None
    bit_depth: int | None = None

    def __post_init__(self) -> None:
        if len(self.color_paths) != len(self.aux_paths):
            sensor = self.prepare.sensor
            raise FusionAdapterError(
                f"sequence {self.sequence}: {len(self.color_paths)} colour frames but {len(self.aux_paths)} "
                f"{sensor} frames; every RGB frame needs its {sensor} frame"
            )

    def __len__(self) -> int:
        return len(self.color_paths)

    def read(self, index: int) -> np.ndarray:
        """Frame ``index``: RGB then the prepared second-sensor channels; FrameReadError when the sizes differ."""
        label = f"frame {index} of sequence {self.sequence}"
        color_path, aux_path = self.color_paths[index], self.aux_paths[index]
        color = cv2.cvtColor(decode_image_file(color_path, cv2.IMREAD_COLOR, what=f"colour {label}"), cv2.COLOR_BGR2RGB)
        aux = self.prepare.read_file(aux_path, label, self.offset, self.bit_depth)
        if aux.shape[:2] != color.shape[:2]:
            (h, w), (ah, aw), sensor = color.shape[:2], aux.shape[:2], self.prepare.sensor
            raise FrameReadError(
                f"{label}: the colour frame {color_path.name} is {w}x{h} but the {sensor} frame {aux_path.name} is "
                f"{aw}x{ah} (width x height); the sensors must share one pixel grid: register or resize the "
                f"{sensor} frames to the colour frames"
            )
        return np.concatenate([color, aux], axis=2)

    def __iter__(self) -> Iterator[np.ndarray]:
        return (self.read(index) for index in range(len(self)))


def register(image: np.ndarray, offset: tuple[int, int]) -> np.ndarray:
    """A second sensor's frame shifted onto the colour grid: pixel (x, y) of the result is pixel (x + dx, y + dy) of
    ``image`` (clamped to its edge), for ``offset`` (dx, dy) in whole pixels."""
    dx, dy = offset
    height, width = image.shape[:2]
    rows = np.clip(np.arange(height) + dy, 0, height - 1)
    cols = np.clip(np.arange(width) + dx, 0, width - 1)
    return image[rows][:, cols]


def aux_channels(sequence: TrackingSequence) -> int:
    """How many second-sensor channels follow RGB in the sequence's frames (0 for an RGB-only sequence)."""
    aux = sequence.meta.get("aux")
    return int(aux["channels"]) if aux else 0


def _read_boxes(path: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A sequence's ground truth with absence flags; the first frame must have a box (trackers start from it)."""
    if not path.is_file():
        raise DatasetError(f"sequence {name}: no ground-truth file {path.name} {_SKIP_HINT}", path.parent)
    boxes = parse_boxes(path, allow_absent=True)
    absent = np.isnan(boxes).all(axis=1)
    if absent[0]:
        raise DatasetError(
            "the first frame's row is NaN (target absent); a tracker is initialised with the first frame's box, "
            f"so it needs one: fix the annotation {_SKIP_HINT}",
            path,
            1,
        )
    check_init_box(boxes, path)
    return boxes, absent


def _numbered(folder: Path, what: str, name: str) -> dict[int, Path]:
    """The image files of a sensor's folder by frame number (:func:`.folders.frame_number`), refusing a missing
    folder or one without numbered frames."""
    if not folder.is_dir():
        raise DatasetError(f"sequence {name}: no {what} folder {folder.name}/ {_SKIP_HINT}", folder.parent)
    numbered = numbered_images(folder, what)
    if not numbered:
        raise DatasetError(f"sequence {name}: no numbered {what} frames {_SKIP_HINT}", folder)
    return numbered


def _consecutive(numbered: dict[int, Path], folder: Path, name: str) -> list[tuple[int, Path]]:
    """The colour frames in order, refusing a gap or a start other than 0 or 1."""
    first, last = min(numbered), max(numbered)
    if first not in (0, 1):
        raise DatasetError(
            f"sequence {name}: colour frames start at {numbered[first].name}; frames 0 or 1 onwards are missing", folder
        )
    missing = sorted(set(range(first, last + 1)) - set(numbered))
    if missing:
        raise DatasetError(
            f"sequence {name}: colour frame number {missing[0]} is missing (frames run from {first} to {last})", folder
        )
    return [(n, numbered[n]) for n in range(first, last + 1)]


PairedFrames = tuple[tuple[Path, ...], tuple[Path, ...], tuple[Path, ...]]


def _paired(
    name: str, colour: list[tuple[int, Path]], aux: Mapping[int, Path], sensor: str, aux_where: str
) -> PairedFrames:
    """Colour and second-sensor paths frame by frame, and the second-sensor files without a colour frame of their
    number; DatasetError names the first colour frame without its partner."""
    aux_paths = []
    for index, (number, color_path) in enumerate(colour):
        if number not in aux:
            raise DatasetError(
                f"sequence {name}, frame {index}: this colour frame has no {sensor} frame numbered {number} in "
                f"{aux_where}; every RGB frame needs its {sensor} frame with the same number: restore the missing "
                f"{sensor} files {_SKIP_HINT}",
                color_path,
            )
        aux_paths.append(aux[number])
    for path in [p for _, p in colour] + aux_paths:
        if path.stat().st_size == 0:
            raise DatasetError(f"sequence {name}: frame file is empty {_SKIP_HINT}", path)
    numbers = {number for number, _ in colour}
    unpaired = tuple(aux[n] for n in sorted(set(aux) - numbers))
    return tuple(p for _, p in colour), tuple(aux_paths), unpaired


def _stacked_sequence(
    sequence_dir: Path,
    *,
    dataset: str,
    groundtruth: Path,
    frames: PairedFrames,
    prepare: DepthPreprocessing | ThermalPreprocessing,
    masks: bool,
    check_frames: bool,
    offset: tuple[int, int] | None = None,
) -> TrackingSequence:
    """A TrackingSequence over paired frames, following build_sequence's rules for frames beyond the ground truth;
    ``masks`` reads an optional mask/ folder (the synthetic RGB-D renderer writes one), ``offset`` registers the
    second sensor (``StackedFrames``). Infrared records the bit depth of its first frame, which every frame keeps."""
    name = sequence_dir.name
    boxes, absent = _read_boxes(groundtruth, name)
    color_paths, aux_paths, unpaired = frames
    if len(boxes) > len(color_paths):
        raise DatasetError(f"{len(boxes)} boxes but only {len(color_paths)} frames; frames are missing", groundtruth)
    meta: dict[str, Any] = {"groundtruth": groundtruth}
    if 1 < len(boxes) < len(color_paths):
        meta["unannotated_frames"] = len(color_paths) - len(boxes)  # frames past the last box are not used
        color_paths, aux_paths = color_paths[: len(boxes)], aux_paths[: len(boxes)]
    if unpaired:
        meta["unpaired_frames"] = [p.relative_to(sequence_dir).as_posix() for p in unpaired]
    meta["aux"] = {"modality": prepare.modality, "channels": prepare.channels, "preprocessing": prepare.to_dict()}
    bit_depth = None
    if isinstance(prepare, ThermalPreprocessing):
        bit_depth = prepare.bit_depth(prepare.decode(aux_paths[0], f"frame 0 of sequence {name}"),
                                      f"frame 0 of sequence {name} ({aux_paths[0]})")
        meta["aux"]["bit_depth"] = bit_depth
    if offset is not None:
        meta["aux"]["offset_px"] = list(offset)
    stacked = StackedFrames(color_paths, aux_paths, prepare, name, offset, bit_depth)
    if check_frames:
        for index in range(len(stacked)):
            stacked.read(index)
    return TrackingSequence(
        name=name,
        frames=stacked,
        gt_boxes=boxes,
        absent=absent,
        mask_paths=find_masks(sequence_dir, color_paths) if masks else None,
        dataset=dataset,
        path=sequence_dir,
        meta=meta,
    )


def _sequence_folders(root: Path, markers: tuple[str, ...], what: str) -> list[Path]:
    """The sequence folders: those named by ``root/list.txt`` when present, else the folders under ``root``
    holding any of ``markers`` (or ``root`` itself when it holds one)."""
    if not root.is_dir():
        raise DatasetError("dataset root is not a folder; pass the folder that holds the sequences", root)
    list_file = root / "list.txt"
    if list_file.is_file():
        names = [line.strip() for line in read_text(list_file, "sequence list").splitlines() if line.strip()]
        if not names:
            raise DatasetError("the sequence list is empty; it names one sequence folder per line", list_file)
        return [root / name for name in names]
    if any((root / m).exists() for m in markers):
        return [root]
    found = [
        p for p in sorted(root.iterdir(), key=natural_key) if p.is_dir() and any((p / m).exists() for m in markers)
    ]
    if not found:
        raise DatasetError(f"no {what} sequences found (a sequence folder holds {' or '.join(markers)})", root)
    return found


def _options(
    given: Any, kind: type[DepthPreprocessing] | type[ThermalPreprocessing], argument: str
) -> DepthPreprocessing | ThermalPreprocessing:
    """Preprocessing options as given, or built from a mapping (a recipe's ``depth = {form = "jet"}``)."""
    if given is None:
        return kind()
    if isinstance(given, kind):
        return given
    if isinstance(given, Mapping):
        known = {f.name for f in fields(kind)}
        unknown = sorted(set(given) - known)
        if unknown:
            raise FusionAdapterError(f"unknown {argument} options {unknown}; use {', '.join(sorted(known))}")
        return kind(**given)
    raise FusionAdapterError(
        f"{argument} must be a {kind.__name__} or a mapping of its options, got {type(given).__name__}"
    )


def _collect_sequences(
    dataset: str,
    root: Path,
    folders: list[Path],
    build: Callable[[Path], TrackingSequence],
    split: str | None,
    on_error: str,
) -> Dataset:
    def checked(folder: Path) -> TrackingSequence:
        if not folder.is_dir():
            raise DatasetError(f"sequence {folder.name} is listed in list.txt but there is no such folder", folder)
        return build(folder)

    candidates = [(folder.name, lambda folder=folder: checked(folder)) for folder in folders]
    loaded = warned(apply_split(collect(dataset, root, candidates, on_error), split))
    for sequence in loaded:
        unpaired = sequence.meta.get("unpaired_frames")
        if unpaired:
            shown = ", ".join(unpaired[:3]) + (f" and {len(unpaired) - 3} more" if len(unpaired) > 3 else "")
            warn_data(
                f"sequence {sequence.name}: {len(unpaired)} {sequence.frames.prepare.sensor} frame(s) have no colour "
                f"frame of the same number and are not used ({shown}); frames are paired by the number that ends "
                "their names"
            )
    return loaded


def _vot_channels(sequence_dir: Path) -> dict[str, str]:
    """The ``channels.<name>=<pattern>`` entries of a VOT ``sequence`` file (key=value lines), if there is one."""
    path = sequence_dir / "sequence"
    if not path.is_file():
        return {}
    channels = {}
    for number, line in enumerate(read_text(path, "VOT sequence file").splitlines(), start=1):
        key, sep, value = line.partition("=")
        if not sep or not key.strip().startswith("channels."):
            continue
        pattern = value.strip()
        try:
            pattern % 1
        except (TypeError, ValueError):
            raise DatasetError(
                f"channel pattern {pattern!r} needs one frame-number field such as %08d", path, number
            ) from None
        channels[key.strip()[len("channels.") :]] = pattern
    return channels


def _rgbd_frames(sequence_dir: Path) -> PairedFrames:
    """Colour and depth paths: by the VOT ``sequence`` file's channel patterns where present, else color/, depth/."""
    name = sequence_dir.name
    channels = _vot_channels(sequence_dir)
    if "color" in channels and "depth" in channels:
        colour: list[tuple[int, Path]] = []
        while (path := sequence_dir / (channels["color"] % (len(colour) + 1))).is_file():  # VOT counts from 1
            colour.append((len(colour) + 1, path))
        if not colour:
            raise DatasetError(
                f"sequence {name}: no colour frames match channels.color={channels['color']} "
                f"(looked for {channels['color'] % 1}) {_SKIP_HINT}",
                sequence_dir / "sequence",
            )
        folder = (sequence_dir / (channels["depth"] % 1)).parent
        found = _numbered(folder, "depth", name) if folder.is_dir() and any(folder.iterdir()) else {}
        present = {n: p for n, p in found.items() if p == sequence_dir / (channels["depth"] % n)}
        return _paired(name, colour, present, "depth", f"channels.depth={channels['depth']}")
    colour = _consecutive(_numbered(sequence_dir / "color", "colour", name), sequence_dir / "color", name)
    return _paired(name, colour, _numbered(sequence_dir / "depth", "depth", name), "depth", "depth/")


def _load_rgbd(
    root: str | Path, dataset: str, depth: Any, split: str | None, on_error: str, check_frames: bool
) -> Dataset:
    check_on_error(on_error)
    prepare = _options(depth, DepthPreprocessing, "depth")
    root = Path(root)
    if (root / "sequences").is_dir() and not (root / "list.txt").is_file():
        root = root / "sequences"  # a VOT workspace
    folders = _sequence_folders(root, ("color", "sequence", "groundtruth.txt"), dataset)

    def build(folder: Path) -> TrackingSequence:
        return _stacked_sequence(
            folder,
            dataset=dataset,
            groundtruth=folder / "groundtruth.txt",
            frames=_rgbd_frames(folder),
            prepare=prepare,
            masks=True,
            check_frames=check_frames,
        )

    return _collect_sequences(dataset, root, folders, build, split, on_error)


def load_depthtrack(
    root: str | Path,
    *,
    depth: DepthPreprocessing | Mapping[str, Any] | None = None,
    split: str | None = None,
    on_error: str = "raise",
    check_frames: bool = False,
) -> Dataset:
    """DepthTrack: ``<seq>/color/00000001.jpg``, ``<seq>/depth/00000001.png`` (16-bit mm), ``groundtruth.txt``
    (NaN rows: target absent); a VOT ``sequence`` file's channel patterns and ``list.txt`` are used where present."""
    return _load_rgbd(root, "depthtrack", depth, split, on_error, check_frames)


def load_vot_rgbd(
    root: str | Path,
    *,
    depth: DepthPreprocessing | Mapping[str, Any] | None = None,
    split: str | None = None,
    on_error: str = "raise",
    check_frames: bool = False,
) -> Dataset:
    """VOT-RGBD / CDTB: DepthTrack's layout with each ``sequence`` file's ``channels.color`` / ``channels.depth``
    patterns and ``list.txt`` order; ``root`` may be the VOT workspace (its ``sequences/`` folder is used)."""
    return _load_rgbd(root, "vot-rgbd", depth, split, on_error, check_frames)


#: A sequence's infrared registration, where its rig gives one: "dx,dy" whole pixels (``StackedFrames.offset``).
INFRARED_OFFSET = "infrared_offset.txt"


def read_infrared_offset(sequence_dir: Path) -> tuple[int, int] | None:
    """The (dx, dy) of a sequence's ``infrared_offset.txt`` (None when it has none): two whole numbers of pixels
    on one line; DatasetError names the file otherwise."""
    path = sequence_dir / INFRARED_OFFSET
    if not path.is_file():
        return None
    lines = [line for line in read_text(path, "infrared offset").splitlines() if line.strip()]
    values = re.split(r"[,\s]+", lines[0].strip()) if len(lines) == 1 else []
    try:
        dx, dy = (float(v) for v in values)
    except ValueError:
        dx = dy = math.nan
    if not (dx.is_integer() and dy.is_integer()):
        raise DatasetError(
            f"an infrared offset is one line of two whole numbers of pixels, 'dx,dy' (the infrared pixel (x + dx, "
            f"y + dy) sees the colour pixel (x, y)), got {' | '.join(lines)!r} {_SKIP_HINT}",
            path,
            1,
        )
    return int(dx), int(dy)


def _load_rgbt(
    root: str | Path,
    dataset: str,
    thermal: Any,
    split: str | None,
    on_error: str,
    check_frames: bool,
    groundtruth: str,
    extra_meta: Callable[[Path, int], dict[str, Any]] | None = None,
) -> Dataset:
    check_on_error(on_error)
    prepare = _options(thermal, ThermalPreprocessing, "thermal")
    root = Path(root)

    def build(folder: Path) -> TrackingSequence:
        name = folder.name
        colour = _consecutive(_numbered(folder / "visible", "visible", name), folder / "visible", name)
        frames = _paired(name, colour, _numbered(folder / "infrared", "infrared", name), "infrared", "infrared/")
        sequence = _stacked_sequence(
            folder,
            dataset=dataset,
            groundtruth=folder / groundtruth,
            frames=frames,
            prepare=prepare,
            masks=True,
            check_frames=check_frames,
            offset=read_infrared_offset(folder),
        )
        if extra_meta is not None:
            sequence.meta.update(extra_meta(folder, len(sequence.gt_boxes)))
        return sequence

    folders = _sequence_folders(root, ("visible", groundtruth), dataset)
    return _collect_sequences(dataset, root, folders, build, split, on_error)


def load_lasher(
    root: str | Path,
    *,
    thermal: ThermalPreprocessing | Mapping[str, Any] | None = None,
    split: str | None = None,
    on_error: str = "raise",
    check_frames: bool = False,
) -> Dataset:
    """LasHeR (one split folder, e.g. ``testingset``): ``<seq>/visible/v000000.jpg``, ``<seq>/infrared/i000000.jpg``
    and ``init.txt`` (x,y,w,h per frame pair; the sensors are aligned, so one ground truth serves both).

    Infrared files of 8 or 16 bits are read at full depth and scaled as ``thermal`` (``ThermalPreprocessing``) says.
    LasHeR's frames are registered by its authors and used as they are; a sequence whose rig gives an offset in
    ``<seq>/infrared_offset.txt`` ("dx,dy": the infrared pixel (x + dx, y + dy) sees the colour pixel (x, y), as the
    synthetic RGB-T benchmark writes it) has each infrared frame shifted by it onto the colour grid, and the offset
    recorded in ``meta["aux"]["offset_px"]``. An optional ``mask/`` folder gives ``mask_paths``."""
    return _load_rgbt(root, "lasher", thermal, split, on_error, check_frames, "init.txt")


def _rgbt234_infrared_boxes(folder: Path, count: int) -> dict[str, Any]:
    """RGBT234's second ground truth (``infrared.txt``) as ``meta["gt_aux"]``, paired with the visible one."""
    path = folder / "infrared.txt"
    if not path.is_file():
        raise DatasetError(f"sequence {folder.name}: no infrared ground truth infrared.txt {_SKIP_HINT}", folder)
    boxes = parse_boxes(path, allow_absent=True)
    if len(boxes) != count:
        raise DatasetError(
            f"has {len(boxes)} boxes but visible.txt has {count}; the two ground truths must pair up frame by frame "
            f"{_SKIP_HINT}",
            path,
        )
    return {"gt_aux": boxes, "groundtruth_aux": path}


def load_rgbt234(
    root: str | Path,
    *,
    thermal: ThermalPreprocessing | Mapping[str, Any] | None = None,
    split: str | None = None,
    on_error: str = "raise",
    check_frames: bool = False,
) -> Dataset:
    """RGBT234: ``<seq>/visible/00001v.jpg``, ``<seq>/infrared/00001i.jpg``; ``visible.txt`` is the ground truth
    (``gt_boxes``), ``infrared.txt`` (the infrared frames' own boxes) is kept in ``meta["gt_aux"]`` (N x 4).
    Infrared depth, registration and ``infrared_offset.txt`` are treated as by :func:`load_lasher`."""
    return _load_rgbt(root, "rgbt234", thermal, split, on_error, check_frames, "visible.txt", _rgbt234_infrared_boxes)


register_dataset("depthtrack", load_depthtrack)
register_dataset("vot-rgbd", load_vot_rgbd)
register_dataset("lasher", load_lasher)
register_dataset("rgbt234", load_rgbt234)
