"""Datasets of sequences, bad-data reporting and named splits."""

from __future__ import annotations

import difflib
import fnmatch
import os
import re
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import overload

from ..errors import FusionAdapterError, UnknownNameError
from .sequence import TrackingSequence

TOTB_CLASSES: tuple[str, ...] = (
    "Beaker", "BubbleBalloon", "Bulb", "Flask", "GlassBall", "GlassBottle", "GlassCup", "GlassJar",
    "GlassSlab", "JuggleBubble", "MagnifyingGlass", "ShotGlass", "TransparentAnimal", "WineGlass",
    "WubbleBubble",
)  # fmt: skip
TOTEM_TRAIN_CLASSES: tuple[str, ...] = ("Beaker", "GlassBall", "WubbleBubble")
TOTEM_TEST_CLASSES: tuple[str, ...] = tuple(c for c in TOTB_CLASSES if c not in TOTEM_TRAIN_CLASSES)
ON_ERROR = ("raise", "skip")
_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep


class DataWarning(UserWarning):
    """Data that loads but is not used as a whole (e.g. frames after the last ground-truth box)."""


def warn_data(message: str) -> None:
    """Emit a :class:`DataWarning` attributed to the first caller outside fusion_adapter (the user's line)."""
    level, frame = 2, sys._getframe(1)
    while frame is not None and frame.f_code.co_filename.startswith(_PACKAGE_DIR):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, DataWarning, stacklevel=level)


class DatasetError(FusionAdapterError):
    """Bad data in a dataset: names the file (and line) and what is wrong with it."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.line = line
        where = "" if path is None else f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(where + message)


@dataclass(frozen=True)
class SkippedSequence:
    """A sequence a reader left out with ``on_error='skip'``, and why."""

    name: str
    reason: str


class Dataset(Sequence[TrackingSequence]):
    """An ordered collection of sequences with a record of what was skipped; index by int or name."""

    def __init__(
        self,
        name: str,
        sequences: list[TrackingSequence],
        skipped: list[SkippedSequence] | None = None,
        root: Path | None = None,
        split: str | None = None,
    ) -> None:
        self.name = name
        self.root = root
        self.split = split  # the split name(s) applied, joined by '&'; None for the whole dataset
        self.sequences = list(sequences)
        self.skipped = list(skipped or [])
        self._by_name = {s.name: s for s in self.sequences}
        if len(self._by_name) != len(self.sequences):
            raise FusionAdapterError(f"dataset {name}: two sequences share a name; names must be unique")

    def __len__(self) -> int:
        return len(self.sequences)

    @overload
    def __getitem__(self, key: int | str) -> TrackingSequence: ...

    @overload
    def __getitem__(self, key: slice) -> list[TrackingSequence]: ...

    def __getitem__(self, key: int | str | slice) -> TrackingSequence | list[TrackingSequence]:
        if isinstance(key, str):
            try:
                return self._by_name[key]
            except KeyError:
                raise UnknownNameError(f"no sequence {key!r} in dataset {self.name}") from None
        return self.sequences[key]

    def __iter__(self) -> Iterator[TrackingSequence]:
        return iter(self.sequences)

    def __contains__(self, item: object) -> bool:
        return item in self._by_name or item in self.sequences

    def __repr__(self) -> str:
        return f"Dataset({self.name!r}, sequences={len(self)}, skipped={len(self.skipped)})"

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.sequences]

    @property
    def classes(self) -> list[str]:
        return sorted({s.class_name for s in self.sequences if s.class_name})

    def summary(self) -> str:
        """A human-readable account of what was loaded, what is not used, and every skipped sequence with why."""
        lines = [f"{self.name}: {len(self)} sequences, {sum(len(s) for s in self)} frames"]
        unannotated = [s for s in self if s.meta.get("unannotated_frames")]
        if unannotated:
            total = sum(s.meta["unannotated_frames"] for s in unannotated)
            lines.append(
                f"not used: {total} frame(s) after the last ground-truth box in {len(unannotated)} sequence(s):"
            )
            lines.extend(
                f"  {s.name}: {s.meta['unannotated_frames']} frame(s) after frame {len(s)}" for s in unannotated
            )
        unpaired = [s for s in self if s.meta.get("unpaired_frames")]  # second-sensor frames without a colour frame
        if unpaired:
            lines.append(f"not used: second-sensor frames without a colour frame in {len(unpaired)} sequence(s):")
            lines.extend(f"  {s.name}: {', '.join(s.meta['unpaired_frames'])}" for s in unpaired)
        if self.skipped:
            lines.append(f"skipped {len(self.skipped)} sequence(s):")
            lines.extend(f"  {s.name}: {s.reason}" for s in self.skipped)
        return "\n".join(lines)

    def filter(
        self, keep: Callable[[TrackingSequence], bool], name: str | None = None, split: str | None = None
    ) -> Dataset:
        """A new dataset of the sequences ``keep`` accepts (the skip record is carried over)."""
        chosen = [s for s in self if keep(s)]
        return Dataset(name or self.name, chosen, self.skipped, self.root, split or self.split)


@dataclass(frozen=True)
class Split:
    """A named subset of a dataset: by class or by sequence name (names or shell patterns), by each video's
    index within its class, or the sequences every one of ``all_of`` accepts."""

    name: str
    classes: frozenset[str] | None = None
    indices: frozenset[int] | None = None
    all_of: tuple[Split, ...] = ()
    names: frozenset[str] | None = None

    def accepts(self, sequence: TrackingSequence) -> bool:
        if self.classes is not None:
            if sequence.class_name is None:
                raise FusionAdapterError(
                    f"split {self.name!r} selects classes, but sequence {sequence.name!r} has none (its dataset is not "
                    "grouped by class); select by name instead, e.g. 'names:Camo*'"
                )
            if not any(fnmatch.fnmatchcase(sequence.class_name, c) for c in self.classes):
                return False
        if self.names is not None and not _name_matches(sequence.name, self.names):
            return False
        if self.indices is not None:
            index = video_index(sequence.name)
            if index is None or index not in self.indices:
                return False
        return all(part.accepts(sequence) for part in self.all_of)


def _name_matches(name: str, patterns: frozenset[str]) -> bool:
    """Whether ``name`` matches a pattern and no '!'-pattern (only '!'-patterns: every name they do not match)."""
    keep = [p for p in patterns if not p.startswith("!")]
    drop = [p[1:] for p in patterns if p.startswith("!")]
    if any(fnmatch.fnmatchcase(name, p) for p in drop):
        return False
    return not keep or any(fnmatch.fnmatchcase(name, p) for p in keep)


SPLITS: dict[str, Split] = {
    "totem-train": Split("totem-train", classes=frozenset(TOTEM_TRAIN_CLASSES)),
    "totem-test": Split("totem-test", classes=frozenset(TOTEM_TEST_CLASSES)),
}

_INDEX_SPLIT = re.compile(r"^videos:(\d+(?:-\d+)?(?:,\d+(?:-\d+)?)*)$")


def video_index(name: str) -> int | None:
    """The trailing number of a sequence name: 7 for 'Beaker_7', 'airplane-7' or 'GOT-10k_Train_000007'."""
    match = re.search(r"(\d+)$", name)
    return int(match.group(1)) if match else None


def get_split(name: str) -> Split:
    """Look a split up by name: 'totem-train', 'totem-test', 'videos:1-10' / 'videos:1,3,11-15',
    'classes:Beaker,Glass*', 'names:Camo*', or several of them joined by '&' (the sequences all of them keep).

    'videos:...' keeps the sequences whose trailing number (the video's index within its class) is in
    the given ranges, e.g. 'videos:1-10' for a per-video train split of TOTB and 'videos:11-15' for test;
    'classes:...' keeps the classes matching any of the comma-separated names or shell patterns, 'names:...'
    the sequences whose names match (for datasets without classes, e.g. DepthTrack; '!PATTERN' leaves the
    names it matches out: 'names:!Camo*').
    """
    if name in SPLITS:
        return SPLITS[name]
    if "&" in name:
        return Split(name, all_of=tuple(get_split(part.strip()) for part in name.split("&")))
    if name.startswith("classes:"):
        patterns = frozenset(p.strip() for p in name[len("classes:") :].split(",") if p.strip())
        if not patterns:
            raise FusionAdapterError(f"split {name!r} names no class; write e.g. 'classes:Beaker,Glass*'")
        return Split(name, classes=patterns)
    if name.startswith("names:"):
        patterns = frozenset(p.strip() for p in name[len("names:") :].split(",") if p.strip())
        if not patterns:
            raise FusionAdapterError(f"split {name!r} names no sequence; write e.g. 'names:Camo*,Beaker_1'")
        return Split(name, names=patterns)
    match = _INDEX_SPLIT.match(name)
    if match is None:
        suggestion = _close_split(name)
        hint = f" (did you mean {suggestion!r}?)" if suggestion else ""
        raise UnknownNameError(
            f"unknown split {name!r}{hint}; use one of {', '.join(SPLITS)}, 'videos:A-B[,C-D...]', "
            "'classes:NAME[,PATTERN...]', 'names:NAME[,PATTERN...]', or several joined by '&'"
        )
    indices: set[int] = set()
    for part in match.group(1).split(","):
        low, _, high = part.partition("-")
        first, last = int(low), int(high or low)
        if last < first:
            raise FusionAdapterError(f"split {name!r}: range {part} is empty; write the smaller index first")
        indices.update(range(first, last + 1))
    return Split(name, indices=frozenset(indices))


def _close_split(name: str) -> str | None:
    """The split name a mistyped one most likely meant ('totem_test' -> 'totem-test', 'video:1-3' -> 'videos:1-3')."""
    head, sep, tail = name.partition(":")
    if sep:
        prefix = difflib.get_close_matches(head.strip().lower(), ["videos", "classes", "names"], n=1, cutoff=0.6)
        if prefix and prefix[0] != head:
            return f"{prefix[0]}:{tail}"
    close = difflib.get_close_matches(name.strip().lower(), list(SPLITS), n=1, cutoff=0.5)
    return close[0] if close and close[0] != name else None


def apply_split(dataset: Dataset, split: str | Split | None) -> Dataset:
    """Restrict a dataset to a split (None keeps everything); the result records the split's name."""
    if split is None:
        return dataset
    chosen = get_split(split) if isinstance(split, str) else split
    applied = chosen.name if dataset.split is None else f"{dataset.split}&{chosen.name}"
    return dataset.filter(chosen.accepts, name=f"{dataset.name}[{chosen.name}]", split=applied)
