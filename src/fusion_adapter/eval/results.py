"""Score result folders against a dataset: overall, per sequence and per attribute."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..data.sequence import ATTRIBUTES, TrackingSequence
from ..errors import FusionAdapterError, MissingFileError, UnknownNameError
from .metrics import OPEResult, aggregate_ope, ope
from .runner import read_results, results_path


@dataclass
class TrackerEvaluation:
    """One result set's scores: overall, per sequence, and per attribute (None where no sequence has it)."""

    name: str
    results_dir: Path
    overall: OPEResult
    per_sequence: dict[str, OPEResult]
    per_attribute: dict[str, OPEResult | None]


@dataclass
class Evaluation:
    """Several result sets scored on the same sequences under one convention."""

    dataset: str
    convention: str
    sequences: list[str]
    trackers: list[TrackerEvaluation]
    attribute_counts: dict[str, int]
    missing: dict[str, list[str]] = field(default_factory=dict)

    def __getitem__(self, name: str) -> TrackerEvaluation:
        for tracker in self.trackers:
            if tracker.name == name:
                return tracker
        raise UnknownNameError(f"no result set {name!r}; have {', '.join(t.name for t in self.trackers)}")


def evaluate(
    dataset: Sequence[TrackingSequence],
    results: Mapping[str, str | Path],
    *,
    convention: str = "pytracking",
    exclude_invalid_frames: bool = False,
    skip_missing: bool = False,
    dataset_name: str | None = None,
) -> Evaluation:
    """Score each named result folder (``<dir>/<sequence>.txt``) on every sequence of ``dataset``.

    A sequence without a results file is an error; with ``skip_missing`` it is left out for every
    result set (so all are compared on the same sequences) and listed in ``Evaluation.missing``.
    """
    if not results:
        raise FusionAdapterError("evaluate needs at least one result set: {'name': results_dir}")
    sequences = list(dataset)
    if not sequences:
        raise FusionAdapterError("the dataset has no sequences to evaluate")
    partial = [s.name for s in sequences if not s.has_full_groundtruth]
    if partial:
        raise FusionAdapterError(
            f"{len(partial)} sequence(s) lack per-frame ground truth (e.g. {partial[0]}); GOT-10k test "
            "annotations are withheld, so score those results on the official server"
        )
    folders = {name: Path(folder) for name, folder in results.items()}
    missing = {
        name: [s.name for s in sequences if not results_path(folder, s.name).is_file()]
        for name, folder in folders.items()
    }
    missing = {name: names for name, names in missing.items() if names}
    if missing and not skip_missing:
        name, names = next(iter(missing.items()))
        raise MissingFileError(
            f"result set {name!r} has no results for {len(names)} sequence(s), e.g. "
            f"{results_path(folders[name], names[0])}; run the tracker on them or pass skip_missing=True"
        )
    left_out = {n for names in missing.values() for n in names}
    scored = [s for s in sequences if s.name not in left_out]
    if not scored:
        raise FusionAdapterError("no sequence has results in every result set; nothing to compare")
    counts = {a: sum(a in s.attributes for s in scored) for a in ATTRIBUTES}
    trackers = []
    for name, folder in folders.items():
        per_sequence = {}
        for sequence in scored:
            pred = read_results(results_path(folder, sequence.name))
            try:
                per_sequence[sequence.name] = ope(
                    pred,
                    sequence.gt_boxes,
                    valid=sequence.visible,
                    convention=convention,
                    exclude_invalid_frames=exclude_invalid_frames,
                )
            except ValueError as exc:
                raise FusionAdapterError(f"{results_path(folder, sequence.name)}: {exc}") from None
        per_attribute = {
            a: aggregate_ope(per_sequence[s.name] for s in scored if a in s.attributes) if counts[a] else None
            for a in ATTRIBUTES
        }
        trackers.append(
            TrackerEvaluation(name, folder, aggregate_ope(per_sequence.values()), per_sequence, per_attribute)
        )
    return Evaluation(
        dataset=dataset_name or getattr(dataset, "name", "dataset"),
        convention=convention,
        sequences=[s.name for s in scored],
        trackers=trackers,
        attribute_counts=counts,
        missing=missing,
    )
