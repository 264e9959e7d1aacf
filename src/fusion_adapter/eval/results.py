"""Score result folders against a dataset: overall, per sequence and per attribute.

Results are checked against the benchmark before they are scored: a sequence whose record
(``<name>_record.json``, written by the runner) names another frame count or first box, another dataset kind,
a split that does not take the sequence or another second sensor (or preparation), or whose results file (or,
for the long-term metric, confidence file) changed after the run, is refused (``force=True`` scores it
anyway); results without a record (pytracking, got10k) must have one row per ground-truth frame unless
``pad=True`` asks for the convention's padding rule.

``evaluate_longterm`` (VOT's long-term precision / recall / F-score, which also reads each sequence's
``<name>_confidence.txt``) and ``evaluate_rgbt`` (LasHeR's or RGBT234's scores) check result folders the same
way and return a :class:`MetricEvaluation`.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..data.dataset import DatasetError
from ..data.sequence import ATTRIBUTES, TrackingSequence
from ..errors import FusionAdapterError, MissingFileError, UnknownNameError
from .longterm import LongTermResult, longterm
from .metrics import OPEResult, aggregate_ope, ope
from .rgbt import RGBTResult, rgbt
from .runner import (
    MadeOn,
    confidence_path,
    made_on_mismatch,
    read_record,
    read_results,
    record_path,
    results_path,
    unchecked_summary,
)


class ResultsMismatchError(FusionAdapterError):
    """Results that were not made on the benchmark they are scored against (other lengths or first boxes)."""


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
    adjusted: dict[str, list[str]] = field(default_factory=dict)  # result set -> what force/pad let through
    notes: dict[str, list[str]] = field(default_factory=dict)  # result set -> what was scored with a remark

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
    force: bool = False,
    pad: bool = False,
) -> Evaluation:
    """Score each named result folder (``<dir>/<sequence>.txt``) on every sequence of ``dataset``.

    A sequence without a results file is an error; with ``skip_missing`` it is left out for every
    result set (so all are compared on the same sequences) and listed in ``Evaluation.missing``.
    Results whose record names another frame count or first box than the dataset's, another dataset kind, a
    split that does not take the sequence or another second sensor, or whose file changed after the run, are
    refused (``ResultsMismatchError``) unless ``force``; results without a record must have one row per frame
    unless ``pad`` (or ``force``) lets the convention pad or cut them. What was let through is listed in
    ``Evaluation.adjusted``. ``Evaluation.notes`` says what was scored with a remark: records (of older releases)
    that could not show an entry, and results whose sensor was prepared otherwise than this dataset reads it
    (another depth form, say: the ground truth is the same, so they are scored).
    """
    scored, folders, predictions, missing, adjusted, notes = _gather(
        dataset,
        results,
        skip_missing=skip_missing,
        force=force,
        pad=pad,
        caller="evaluate",
        partial_hint="GOT-10k test annotations are withheld, so score those results on the official server",
    )
    counts = {a: sum(a in s.attributes for s in scored) for a in ATTRIBUTES}
    trackers = []
    for name, folder in folders.items():
        per_sequence = {}
        for sequence in scored:
            pred = predictions[name][sequence.name]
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
        adjusted=adjusted,
        notes=notes,
    )


def _box(values: Sequence[float]) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in values) + ")"


def record_mismatch(
    record: Mapping[str, Any], sequence: TrackingSequence, results_file: Path, *, confidences: bool = False
) -> list[str]:
    """What differs between a results record and the sequence it is scored on (empty when they fit); with
    ``confidences`` the confidence file beside ``results_file`` must be the one the record names, too."""
    return _record_check(record, sequence, results_file, confidences).differences


def _record_check(
    record: Mapping[str, Any], sequence: TrackingSequence, results_file: Path, confidences: bool
) -> MadeOn:
    """:func:`record_mismatch`'s problems (``differences``), the sensor's other preparation, and what could not
    be checked because the record lacks it."""
    made_on = made_on_mismatch(record, sequence)
    problems, unchecked = made_on.differences, made_on.unchecked
    if record.get("frames") != len(sequence):
        problems.append(f"it was tracked on {record.get('frames')} frames, the dataset has {len(sequence)}")
    try:
        recorded_box = np.asarray(record.get("first_box") or [np.nan] * 4, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        recorded_box = np.full(4, np.nan)
    if recorded_box.shape != (4,) or not np.allclose(recorded_box, sequence.gt_boxes[0]):
        problems.append(f"its first box was {_box(recorded_box)}, the dataset's is {_box(sequence.gt_boxes[0])}")
    expected = record.get("results_sha256")
    if expected and _file_sha256(results_file) != expected:
        problems.append(f"{results_file.name} was changed after the run (its SHA-256 differs from the record's)")
    if confidences:
        scores = results_file.with_name(confidence_path(".", sequence.name).name)
        if "confidence_sha256" not in record:
            unchecked.append("the confidences")
        elif scores.is_file() and _file_sha256(scores) != record["confidence_sha256"]:
            changed = "was changed after the run" if record["confidence_sha256"] else "was not written by the run"
            problems.append(f"{scores.name} {changed} (its SHA-256 differs from the record's)")
    return made_on


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _made_on(record: Mapping[str, Any]) -> str:
    root, split = record.get("dataset_root"), record.get("split")
    where = root or record.get("sequence_path") or "an unrecorded dataset"
    return f"{where}" + (f" split {split}" if split else "")


def _checked_results(
    name: str, folder: Path, sequences: list[TrackingSequence], *, force: bool, pad: bool, confidences: bool
) -> tuple[dict[str, np.ndarray], list[str], list[str]]:
    """Read a result set's files and check them against the sequences; refuse mismatches unless allowed.
    Returns the boxes, what force/pad let through, and what was scored with a remark."""
    boxes: dict[str, np.ndarray] = {}
    notes: list[str] = []
    unchecked: dict[str, list[str]] = {}
    prepared: dict[str, list[str]] = {}
    refused: list[tuple[str, str]] = []  # (message, fix)
    for sequence in sequences:
        path = results_path(folder, sequence.name)
        pred = read_results(path)
        boxes[sequence.name] = pred
        record = read_record(folder, sequence.name)
        if record is not None:
            made_on = _record_check(record, sequence, path, confidences)
            problems = made_on.differences
            if made_on.unchecked:
                unchecked[sequence.name] = made_on.unchecked
            if made_on.preparation:
                prepared[sequence.name] = made_on.preparation
            if not problems:
                continue
            what = f"sequence {sequence.name}: " + "; ".join(problems) + f" (tracked on {_made_on(record)})"
            if force:
                notes.append(what + "; scored anyway (force)")
            else:
                fix = (
                    "score them on the benchmark they were made on, rerun the tracker on this one, or pass "
                    f"force=True (--force) to score them anyway; {record_path(folder, sequence.name).name} "
                    "holds the record"
                )
                refused.append((f"{path} does not fit the benchmark: {what}", fix))
        elif len(pred) != len(sequence.gt_boxes):
            what = f"sequence {sequence.name}: {len(pred)} result rows for {len(sequence.gt_boxes)} ground-truth frames"
            if pad or force:
                notes.append(what + "; padded with zero boxes or cut by the convention's rule (pad)")
            else:
                fix = (
                    "these results carry no record of what they were made on; rerun the tracker on this benchmark, "
                    "or pass pad=True (--pad-results) to pad them with zero boxes (failures) or cut them to the "
                    "ground truth's length, as pytracking does"
                )
                refused.append((f"{path} does not fit the benchmark: {what}", fix))
    if refused:
        message, fix = refused[0]
        more = f" ({len(refused) - 1} more sequence(s) of this result set do not fit either)" * (len(refused) > 1)
        raise ResultsMismatchError(f"result set {name!r}: {message}{more}; {fix}")
    remarks = []
    if unchecked:
        remarks.append(f"{len(unchecked)} record(s) could not show {unchecked_summary(unchecked)}; scored")
    if prepared:
        example = next(iter(prepared))
        remarks.append(
            f"{len(prepared)} sequence(s) were tracked on the sensor prepared otherwise (e.g. {example}: "
            f"{'; '.join(prepared[example])}); scored, as their ground truth is the same"
        )
    return boxes, notes, remarks


def read_confidences(path: str | Path) -> np.ndarray:
    """Read a confidence file (one score per line, ``nan`` for a frame without one) into a float array."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(
            f"{path} does not exist: long-term scores need the tracker's confidence per frame; rerun the tracker "
            "with fusion-adapter track / fa.eval.run_tracker (they write <sequence>_confidence.txt) or write one "
            "score per frame there"
        )
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as exc:
        raise DatasetError(f"not a confidence file: not text ({exc.reason} at byte {exc.start})", path) from None
    except OSError as exc:
        raise DatasetError(f"cannot read the confidence file ({exc.strerror or exc})", path) from None
    while lines and not lines[-1].strip():
        lines.pop()
    scores = []
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text:
            raise DatasetError("empty line; write one score per frame (nan for a frame without one)", path, number)
        try:
            scores.append(float(text))
        except ValueError:
            raise DatasetError(f"not a number: {text!r}; write one score per line", path, number) from None
    return np.array(scores, dtype=np.float64)


@dataclass
class MetricEvaluation:
    """Several result sets scored with the long-term or an RGB-T metric on the same sequences."""

    metric: str  # "longterm", "lasher" or "rgbt234"
    dataset: str
    sequences: list[str]
    results: dict[str, LongTermResult | RGBTResult]
    folders: dict[str, Path]
    missing: dict[str, list[str]] = field(default_factory=dict)
    adjusted: dict[str, list[str]] = field(default_factory=dict)
    notes: dict[str, list[str]] = field(default_factory=dict)

    def __getitem__(self, name: str) -> LongTermResult | RGBTResult:
        if name not in self.results:
            raise UnknownNameError(f"no result set {name!r}; have {', '.join(self.results)}")
        return self.results[name]


def _gather(
    dataset: Sequence[TrackingSequence],
    results: Mapping[str, str | Path],
    *,
    skip_missing: bool,
    force: bool,
    pad: bool,
    caller: str = "evaluation",
    partial_hint: str = "these metrics need a box (or an absent mark) for every frame",
    confidences: bool = False,
) -> tuple[
    list[TrackingSequence],
    dict[str, Path],
    dict[str, dict[str, np.ndarray]],
    dict[str, list[str]],
    dict[str, list[str]],
    dict[str, list[str]],
]:
    """The checks every evaluation makes: results for every sequence (or skip_missing), fitting the benchmark
    (``confidences``: the confidence files too, for the metrics that read them).

    Returns the scored sequences, folders, predictions, missing, adjusted and notes (per result set, what was
    scored with a remark); ``caller`` and ``partial_hint`` word the errors for no result set and
    for sequences without per-frame ground truth.
    """
    if not results:
        raise FusionAdapterError(f"{caller} needs at least one result set: {{'name': results_dir}}")
    sequences = list(dataset)
    if not sequences:
        raise FusionAdapterError("the dataset has no sequences to evaluate")
    partial = [s.name for s in sequences if not s.has_full_groundtruth]
    if partial:
        raise FusionAdapterError(
            f"{len(partial)} sequence(s) lack per-frame ground truth (e.g. {partial[0]}); {partial_hint}"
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
            f"{results_path(folders[name], names[0])}; run the tracker on them, or pass skip_missing=True "
            "(--skip-missing) to score only the sequences every result set has"
        )
    left_out = {n for names in missing.values() for n in names}
    scored = [s for s in sequences if s.name not in left_out]
    if not scored:
        raise FusionAdapterError("no sequence has results in every result set; nothing to compare")
    predictions: dict[str, dict[str, np.ndarray]] = {}
    adjusted: dict[str, list[str]] = {}
    remarks: dict[str, list[str]] = {}
    for name, folder in folders.items():
        predictions[name], notes, remarked = _checked_results(
            name, folder, scored, force=force, pad=pad, confidences=confidences
        )
        if notes:
            adjusted[name] = notes
        if remarked:
            remarks[name] = remarked
    return scored, folders, predictions, missing, adjusted, remarks


def _fit_length(boxes: np.ndarray, count: int, fill: float) -> np.ndarray:
    """Cut to ``count`` rows or pad with ``fill`` (what pad / force let through)."""
    if len(boxes) >= count:
        return boxes[:count]
    shape = (count - len(boxes),) + boxes.shape[1:]
    return np.concatenate([boxes, np.full(shape, fill)])


def _image_size(sequence: TrackingSequence) -> tuple[int, int]:
    height, width = sequence.frame(0).shape[:2]
    return int(width), int(height)


def evaluate_longterm(
    dataset: Sequence[TrackingSequence],
    results: Mapping[str, str | Path],
    *,
    resolution: int = 100,
    first_frame: Literal["keep", "vot"] = "keep",
    bounded: bool = True,
    skip_missing: bool = False,
    force: bool = False,
    pad: bool = False,
    dataset_name: str | None = None,
) -> MetricEvaluation:
    """VOT long-term precision, recall and F-score of each result folder (boxes plus ``<name>_confidence.txt``).

    A frame whose ground truth is flagged absent or has no area counts as target absent (the NaN row of
    :func:`fa.eval.longterm`); ``bounded`` bounds the IoU by the image, whose size is read from the first
    frame of each sequence. Results are checked as :func:`evaluate` checks them; ``pad``/``force`` pad a
    short result with empty boxes that are never reported.
    """
    scored, folders, predictions, missing, adjusted, notes = _gather(
        dataset, results, skip_missing=skip_missing, force=force, pad=pad, confidences=True
    )
    gts = []
    for sequence in scored:
        gt = sequence.gt_boxes.copy()
        gt[~sequence.visible | sequence.invalid] = np.nan
        gts.append(gt)
    sizes = [_image_size(s) for s in scored] if bounded else None
    scores: dict[str, LongTermResult | RGBTResult] = {}
    for name, folder in folders.items():
        preds, confidences = [], []
        for sequence in scored:
            pred = predictions[name][sequence.name]
            path = confidence_path(folder, sequence.name)
            confidence = read_confidences(path)
            if len(confidence) != len(pred):
                raise FusionAdapterError(
                    f"{path} has {len(confidence)} scores but {results_path(folder, sequence.name).name} has "
                    f"{len(pred)} boxes; they must pair up frame by frame (rerun the sequence)"
                )
            preds.append(_fit_length(pred, len(sequence.gt_boxes), math.nan))
            confidences.append(_fit_length(confidence, len(sequence.gt_boxes), math.nan))
        scores[name] = longterm(preds, confidences, gts, sizes, resolution, first_frame=first_frame)
    return MetricEvaluation(
        metric="longterm",
        dataset=dataset_name or getattr(dataset, "name", "dataset"),
        sequences=[s.name for s in scored],
        results=scores,
        folders=folders,
        missing=missing,
        adjusted=adjusted,
        notes=notes,
    )


def evaluate_rgbt(
    dataset: Sequence[TrackingSequence],
    results: Mapping[str, str | Path],
    *,
    convention: Literal["lasher", "rgbt234"] = "lasher",
    skip_missing: bool = False,
    force: bool = False,
    pad: bool = False,
    dataset_name: str | None = None,
) -> MetricEvaluation:
    """LasHeR's PR / NPR / SR or RGBT234's MPR / MSR of each result folder (see :func:`fa.eval.rgbt`).

    The ground truth is ``sequence.gt_boxes``; RGBT234 adds ``sequence.meta["gt_aux"]`` (the infrared
    boxes its reader keeps). Results are checked as :func:`evaluate` checks them; ``pad``/``force`` pad a
    short result with zero boxes (failures).
    """
    scored, folders, predictions, missing, adjusted, notes = _gather(
        dataset, results, skip_missing=skip_missing, force=force, pad=pad
    )
    gts_aux = None
    if convention == "rgbt234":
        lacking = [s.name for s in scored if s.meta.get("gt_aux") is None]
        if lacking:
            raise FusionAdapterError(
                f"{len(lacking)} sequence(s) have no infrared ground truth (meta['gt_aux']), e.g. {lacking[0]}; the "
                "rgbt234 metric needs both: load the benchmark with the RGBT234 reader (--dataset rgbt234)"
            )
        gts_aux = [s.meta["gt_aux"] for s in scored]
    scores: dict[str, LongTermResult | RGBTResult] = {}
    for name in folders:
        preds = [_fit_length(predictions[name][s.name], len(s.gt_boxes), 0.0) for s in scored]
        try:
            scores[name] = rgbt(preds, [s.gt_boxes for s in scored], gts_aux, convention=convention)
        except FusionAdapterError as exc:
            raise FusionAdapterError(f"result set {name!r}: {exc}") from None
    return MetricEvaluation(
        metric=convention,
        dataset=dataset_name or getattr(dataset, "name", "dataset"),
        sequences=[s.name for s in scored],
        results=scores,
        folders=folders,
        missing=missing,
        adjusted=adjusted,
        notes=notes,
    )
