"""Run a tracker over a dataset and write pytracking-format results, resumably and in parallel.

Each finished sequence leaves ``<results_dir>/<name>.txt`` (one ``x<TAB>y<TAB>w<TAB>h`` row per frame,
integer pixels as pytracking writes them; the first row is the initial box), ``<name>_time.txt``
(seconds per frame, the first being ``initialize``), ``<name>_confidence.txt`` (the tracker's score per
frame, the second value ``track()`` returns; 1 for the first frame and for a bare box, as the VOT server
replies) and ``<name>_record.json`` (what the results were
made on: dataset root and split, the sequence's frame count and first box, tracker, adapter checksum,
precision (``precision``: what the adapter and side branches computed in; ``tracker_precision``: the frozen
tracker's, float32 unless it ran under autocast), and the results file's SHA-256), which ``evaluate`` checks
against the benchmark it scores
on. Files are written to a temporary name and moved into place, the record before the results, so a
present results file is a complete one and an interrupted run resumes where it stopped. Sequences are
sharded over worker processes and over torchrun ranks (RANK / WORLD_SIZE: rank r takes sequences
r::world_size). Each worker process runs ``threads`` intra-op threads (default: this process's torch threads
shared out over the workers, at least one: :func:`fusion_adapter.threads.threads_per_worker`). Workers with one
thread are forked (the tracker object is inherited, nothing is pickled); workers with more are spawned, because
the GNU OpenMP runtime of torch's CPU build does not survive a fork once the parent has run parallel work: forked
children that compute with several threads wait forever on a futex.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import pickle
import queue as queue_module
import re
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..data.dataset import ON_ERROR, DatasetError, SkippedSequence, get_split
from ..data.multimodal import aux_channels
from ..data.sequence import FrameReadError, TrackingSequence
from ..errors import FusionAdapterError, StateError
from ..fileio import atomic_write_text
from ..sensor import SENSOR_KEYS, check_sensor, sensor_mismatch, sensor_record
from ..threads import threads_per_worker, using_threads
from .protocol import Box, Tracker

TrackerOrFactory = Tracker | Callable[[], Tracker]
_PROGRESS_EVERY = 25
RECORD_FORMAT = "fusion-adapter-results"
RECORD_VERSION = 1
#: The run settings that must agree before a resumed run may keep results already in the folder.
#: ``network_sha256`` (a frozen tracker's weights) is None for a fused one, whose adapter identity covers them.
IDENTITY_KEYS: tuple[str, ...] = ("tracker", "adapter_sha256", "network_sha256", "precision", "tracker_precision")
#: What the results were made on beside the frame count and first box, compared by resume and by ``evaluate``:
#: the dataset's kind, the split the sequence was tracked in (it must take the sequence) and the second sensor
#: with its preparation (``aux``). A record of an older release that lacks one is kept, with a note saying so.
BENCHMARK_KEYS: tuple[str, ...] = ("dataset", "split", "aux")
#: What an identity key means when a record (of an older release) lacks it.
IDENTITY_DEFAULTS: dict[str, Any] = {"precision": "float32", "tracker_precision": "float32"}
#: Record keys the runner fills per sequence; a caller's provenance may not use them.
SEQUENCE_KEYS = frozenset(
    {"format", "format_version", "library_version", "sequence", "frames", "first_box", "dataset", "dataset_name",
     "dataset_root", "split", "sequence_path", "aux", "results_sha256", "confidence_sha256", "threads",
     "written_at"}
)  # fmt: skip


@dataclass
class RunSummary:
    """What a run did: sequences tracked, found finished, and skipped for bad data (with why)."""

    results_dir: Path
    tracked: list[str] = field(default_factory=list)
    already_done: list[str] = field(default_factory=list)
    skipped: list[SkippedSequence] = field(default_factory=list)
    unchecked: dict[str, list[str]] = field(default_factory=dict)  # kept sequence -> what its old record lacks
    frames: int = 0
    seconds: float = 0.0
    workers: int = 1
    threads: int | None = None  # intra-op threads of each worker (None: nothing was tracked)

    @property
    def fps(self) -> float:
        """Frames per second over the tracked sequences (tracker time only, decoding excluded)."""
        return self.frames / self.seconds if self.seconds > 0 else float("nan")

    def __str__(self) -> str:
        how = ""
        if self.threads is not None:
            plural = "s" * (self.workers > 1), "s" * (self.threads > 1)
            how = f" ({self.workers} worker{plural[0]} x {self.threads} thread{plural[1]})"
        lines = [
            f"tracked {len(self.tracked)} sequence(s), {self.frames} frames at {self.fps:.1f} FPS{how}; "
            f"{len(self.already_done)} already finished; results in {self.results_dir}"
        ]
        lines.extend(f"skipped {s.name}: {s.reason}" for s in self.skipped)
        if self.unchecked:
            lines.append(
                f"note: {len(self.unchecked)} finished sequence(s) were kept without checking "
                f"{unchecked_summary(self.unchecked)}: their records predate these entries"
            )
        return "\n".join(lines)


def unchecked_summary(unchecked: Mapping[str, Sequence[str]]) -> str:
    """``the split, the sensor (e.g. Beaker_1)``: what could not be checked, for a note over many sequences."""
    what = sorted({item for items in unchecked.values() for item in items})
    return f"{', '.join(what)} (e.g. {next(iter(unchecked))})"


def results_path(results_dir: str | Path, name: str) -> Path:
    """Where the boxes of sequence ``name`` go (pytracking's naming)."""
    return Path(results_dir) / f"{name}.txt"


def times_path(results_dir: str | Path, name: str) -> Path:
    """Where the per-frame times of sequence ``name`` go."""
    return Path(results_dir) / f"{name}_time.txt"


def confidence_path(results_dir: str | Path, name: str) -> Path:
    """Where the per-frame confidences (tracker scores) of sequence ``name`` go."""
    return Path(results_dir) / f"{name}_confidence.txt"


def record_path(results_dir: str | Path, name: str) -> Path:
    """Where the record of what sequence ``name``'s results were made on goes."""
    return Path(results_dir) / f"{name}_record.json"


def _format_rows(boxes: np.ndarray) -> str:
    rows = np.asarray(boxes, dtype=np.float64).astype(np.int64)
    return "".join("\t".join(str(v) for v in row) + "\n" for row in rows)


def write_results(
    results_dir: str | Path,
    name: str,
    boxes: np.ndarray,
    times: Iterable[float],
    record: Mapping[str, Any] | None = None,
    confidences: Iterable[float] | None = None,
) -> Path:
    """Write one sequence's boxes (tab separated, truncated to int as pytracking does) and times, atomically.

    With ``record`` (see :func:`sequence_record`) ``<name>_record.json`` is written too, with the SHA-256 of the
    results file and of the confidence file (None without one), before the results file; without one a stale
    record of an earlier run is removed.
    ``confidences`` (one score per frame) go to ``<name>_confidence.txt``, also before the results file;
    without them a stale confidence file is removed.
    """
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    text = _format_rows(boxes)
    atomic_write_text(times_path(results_dir, name), "".join(f"{t:f}\n" for t in times))
    confidence_sha = None
    if confidences is None:
        confidence_path(results_dir, name).unlink(missing_ok=True)
    else:
        scores = np.asarray(list(confidences), dtype=np.float64).reshape(-1)
        if len(scores) != len(boxes):
            raise FusionAdapterError(
                f"sequence {name}: {len(scores)} confidences for {len(boxes)} boxes; give one score per frame"
            )
        confidence_text = "".join(f"{float(v)!r}\n" for v in scores)
        confidence_sha = _sha256(confidence_text)
        atomic_write_text(confidence_path(results_dir, name), confidence_text)
    if record is None:
        record_path(results_dir, name).unlink(missing_ok=True)
    else:
        full = {**record, "results_sha256": _sha256(text), "confidence_sha256": confidence_sha}
        atomic_write_text(record_path(results_dir, name), json.dumps(full, indent=2) + "\n")
    atomic_write_text(results_path(results_dir, name), text)
    return results_path(results_dir, name)


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def read_results(path: str | Path) -> np.ndarray:
    """Read a results file (tab-, comma- or space-separated x,y,w,h rows) into an N x 4 float array."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DatasetError(f"not a results file: not text ({exc.reason} at byte {exc.start})", path) from None
    except OSError as exc:
        raise DatasetError(f"cannot read the results file ({exc.strerror or exc})", path) from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = [f for f in re.split(r"[,\s]+", line.strip()) if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise DatasetError(f"not a number in {line.strip()!r}", path, number) from None
        if len(values) != 4:
            raise DatasetError(f"expected 4 numbers (x,y,w,h), found {len(values)}", path, number)
        rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


def read_record(results_dir: str | Path, name: str) -> dict[str, Any] | None:
    """The record of sequence ``name``'s results, or None for results without one (pytracking, got10k)."""
    path = record_path(results_dir, name)
    if not path.is_file():
        return None
    fix = f"delete it to score {results_path(results_dir, name).name} as foreign results, or rerun the sequence"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FusionAdapterError(f"{path} is not a readable results record ({exc}); {fix}") from None
    if not isinstance(data, dict) or data.get("format") != RECORD_FORMAT:
        raise FusionAdapterError(f"{path} is not a fusion-adapter results record; {fix}")
    if not isinstance(data.get("format_version"), int) or data["format_version"] > RECORD_VERSION:
        raise FusionAdapterError(
            f"{path} has record format version {data.get('format_version')!r}; this fusion-adapter reads up to "
            f"{RECORD_VERSION}: upgrade fusion-adapter, or {fix}"
        )
    return data


def _tracker_name(tracker: object) -> str:
    """A default name for what tracks: the class (or factory function) name."""
    if isinstance(tracker, type) or callable(tracker) and not hasattr(tracker, "track"):
        return getattr(tracker, "__qualname__", type(tracker).__qualname__)
    return type(tracker).__qualname__


def run_provenance(tracker: object, provenance: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The run-wide part of a results record: tracker, adapter and its identity, precision, caller's extras.

    Defaults: the tracker's class name, no adapter, precision and tracker precision ``"float32"``, or what the
    tracker itself carries as ``provenance`` (``FusedModel.online_tracker()`` and ``fa.trackers.create_tracker``
    give their trackers the binding's name, the adapter's folder and identity, and the precision);
    ``provenance`` overrides them and may add JSON-serialisable keys of its own (paths become strings).
    """
    run: dict[str, Any] = {"tracker": _tracker_name(tracker), "adapter": None, "adapter_sha256": None}
    run.update(IDENTITY_DEFAULTS)
    carried = getattr(tracker, "provenance", None)
    if isinstance(carried, Mapping):
        run.update(carried.items())  # read once: a fused model's provenance is computed when read
    given = {k: os.fspath(v) if isinstance(v, os.PathLike) else v for k, v in (provenance or {}).items()}
    clash = sorted(set(given) & SEQUENCE_KEYS)
    if clash:
        raise FusionAdapterError(f"provenance keys {clash} are filled in per sequence by the runner; use other names")
    run.update(given)
    try:
        json.dumps(run)
    except (TypeError, ValueError) as exc:
        raise FusionAdapterError(f"provenance must be JSON data (strings, numbers, lists, dicts): {exc}") from None
    return run


def sequence_record(sequence: TrackingSequence, run: Mapping[str, Any], dataset: object = None) -> dict[str, Any]:
    """What one sequence's results are made on: the benchmark's side (frames, first box, root, split) and ``run``."""
    from .. import __version__

    root = getattr(dataset, "root", None)
    return {
        "format": RECORD_FORMAT,
        "format_version": RECORD_VERSION,
        "library_version": __version__,
        "sequence": sequence.name,
        "frames": len(sequence),
        "first_box": [float(v) for v in sequence.gt_boxes[0]],
        "dataset": sequence.dataset or None,
        "dataset_name": getattr(dataset, "name", None),
        "dataset_root": None if root is None else str(Path(root).resolve()),
        "split": getattr(dataset, "split", None),
        "sequence_path": None if sequence.path is None else str(Path(sequence.path).resolve()),
        "aux": sequence.meta.get("aux"),  # the second sensor's channels and their preprocessing (None: RGB only)
        **run,
        "written_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def check_first_box(sequence: TrackingSequence) -> None:
    """Refuse a sequence a tracker cannot start on (no frames, or a first box without area), naming its file."""
    groundtruth = sequence.meta.get("groundtruth")
    if len(sequence) == 0 or len(sequence.gt_boxes) == 0:
        raise DatasetError(f"sequence {sequence.name} has no frames or no first box to track", groundtruth)
    x, y, w, h = (float(v) for v in sequence.gt_boxes[0])
    if not (all(math.isfinite(v) for v in (x, y, w, h)) and w > 0 and h > 0):
        raise DatasetError(
            f"sequence {sequence.name}: the first frame's box ({x:g}, {y:g}, {w:g}, {h:g}) has no area; a tracker "
            "is initialised with it, so it needs finite values with w > 0 and h > 0: fix the annotation",
            groundtruth,
            None if groundtruth is None else 1,
        )


def _as_json(value: Any) -> Any:
    """``value`` as it reads back from a record (tuples as lists, paths as strings), to compare with one."""
    return json.loads(json.dumps(value, default=str))


@dataclass
class MadeOn:
    """How a results record's benchmark side (:data:`BENCHMARK_KEYS`) compares with a sequence: ``differences``
    (another dataset kind, a split that does not take the sequence, another second sensor), ``preparation``
    (the same sensor prepared otherwise: channels, preprocessing, bit depth) and ``unchecked`` (what the record,
    of an older release, lacks)."""

    differences: list[str] = field(default_factory=list)
    preparation: list[str] = field(default_factory=list)
    unchecked: list[str] = field(default_factory=list)


def made_on_mismatch(record: Mapping[str, Any], sequence: TrackingSequence) -> MadeOn:
    """Compare what ``record`` says its results were made on with ``sequence`` (see :class:`MadeOn`)."""
    found = MadeOn()
    labels = {"dataset": "the dataset kind", "split": "the split", "aux": "the sensor"}
    found.unchecked = [labels[key] for key in BENCHMARK_KEYS if key not in record]
    kind = sequence.dataset or None
    if "dataset" in record and record["dataset"] != kind:
        found.differences.append(f"it was tracked on a dataset of kind {record['dataset']!r}, this one is {kind!r}")
    split = record.get("split")
    if split:
        try:
            takes = get_split(str(split)).accepts(sequence)
        except (FusionAdapterError, ValueError):
            found.unchecked.append(f"the split {split!r} (not a split this release can read)")
        else:
            if not takes:
                found.differences.append(
                    f"it was tracked in split {split!r}, which does not take sequence {sequence.name}"
                )
    if "aux" in record and record["aux"] is not None and not isinstance(record["aux"], Mapping):
        found.differences.append(f"its record's aux {record['aux']!r} is not a sensor description")
    elif "aux" in record:
        recorded = _as_json(sensor_record(record["aux"]))
        current = _as_json(sensor_record(sequence.meta.get("aux")))
        modalities = [None if r is None else r.get("modality", "?") for r in (recorded, current)]
        difference = sensor_mismatch(current, recorded)
        if "?" not in modalities and modalities[0] != modalities[1]:
            found.differences.append(f"its second sensor differs: {difference} by this sequence")
        elif difference:
            found.preparation.append(f"its sensor was prepared otherwise: {difference} by this sequence")
        if recorded and current:
            found.unchecked += [f"the sensor's {key}" for key in SENSOR_KEYS if (key in recorded) != (key in current)]
    return found


def _resume_conflict(
    record: Mapping[str, Any], expected: Mapping[str, Any], sequence: TrackingSequence
) -> tuple[str | None, list[str]]:
    """What makes results already in the folder not those this run would write (None when they are), and what
    could not be checked because the record lacks it."""

    def value(data: Mapping[str, Any], key: str) -> Any:
        return data.get(key, IDENTITY_DEFAULTS.get(key))

    differences = [
        f"{key} {value(record, key)!r} (this run: {value(expected, key)!r})"
        for key in IDENTITY_KEYS
        if value(record, key) != value(expected, key)
    ]
    if record.get("frames") != expected["frames"]:
        differences.append(f"{record.get('frames')} frames (the dataset has {expected['frames']})")
    elif not np.allclose(np.asarray(record.get("first_box", []), dtype=np.float64), expected["first_box"]):
        differences.append(f"first box {record.get('first_box')} (the dataset's is {expected['first_box']})")
    made_on = made_on_mismatch(record, sequence)  # a folder never mixes inputs: preparation counts here too
    differences += [f"a record saying {what}" for what in made_on.differences + made_on.preparation]
    return "; ".join(differences) or None, made_on.unchecked


def is_finished(results_dir: str | Path, sequence: TrackingSequence) -> bool:
    """True when the sequence's results file exists with one row per frame."""
    path = results_path(results_dir, sequence.name)
    if not path.is_file():
        return False
    with path.open() as handle:
        return sum(1 for line in handle if line.strip()) == len(sequence)


def _as_box(output: Any, sequence: str, frame: int) -> Box:
    """Accept ``(box, score)`` (the protocol) or a bare box; anything else is a tracker bug."""
    candidate = output
    if isinstance(output, (tuple, list)) and len(output) == 2:
        candidate = output[0]
    if hasattr(candidate, "tolist"):  # numpy arrays and torch tensors, on any device
        candidate = candidate.tolist()
    try:
        values = np.asarray(candidate, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        values = np.empty(0)
    if values.shape != (4,):
        raise TypeError(
            f"tracker.track() returned {output!r} on frame {frame} of {sequence}; it must return ((x, y, w, h), score)"
        )
    x, y, w, h = (float(v) for v in values)
    return (x, y, w, h)


def _score(output: Any, sequence: str, frame: int) -> float:
    """The score of ``(box, score)``; 1 for a bare box or a None score (the tracker claims the target)."""
    if not (isinstance(output, (tuple, list)) and len(output) == 2) or output[1] is None:
        return 1.0
    score = output[1]
    try:
        if hasattr(score, "item"):  # numpy scalars and one-element tensors, on any device
            score = score.item()
        return float(score)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(
            f"tracker.track() returned the score {output[1]!r} on frame {frame} of {sequence}; it must be a number"
        ) from None


def track_sequence(
    online_tracker: Tracker, sequence: TrackingSequence, on_frames: Callable[[int], None] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Run one sequence: initialise on frame 0 with its ground truth, track the rest; boxes and seconds."""
    boxes, times, _ = _track_scored(online_tracker, sequence, on_frames)
    return boxes, times


def tracker_frames(tracker: Tracker, sequence: TrackingSequence) -> Iterator[np.ndarray]:
    """The sequence's frames as ``tracker`` takes them: the stacked frames of a second-sensor sequence whole for
    a tracker that reads their aux channels (its ``aux_channels``), their RGB part for any other tracker.

    A tracker that carries a ``sensor`` (a fused model's online tracker: what its adapter was trained on) gets
    only frames of that sensor, prepared the same way (:func:`fusion_adapter.sensor.check_sensor`); set
    ``tracker.sensor = None`` (``--allow-sensor-mismatch``) to run it on another sensor's frames anyway."""
    wanted, carried = int(getattr(tracker, "aux_channels", 0)), aux_channels(sequence)
    expected = getattr(tracker, "sensor", None)
    if wanted and carried == wanted and expected is not None:
        check_sensor(
            expected, sensor_record(sequence.meta.get("aux")), f"sequence {sequence.name}",
            "load the benchmark with the reader and preparation the adapter was trained on (its adapter.json "
            "'sensor'), or pass --allow-sensor-mismatch (tracker.sensor = None) to track on these frames anyway",
        )  # fmt: skip
    if wanted and carried != wanted:
        raise DatasetError(
            f"the tracker's side branches read {wanted} aux channel(s) but sequence {sequence.name} carries "
            f"{carried or 'none'}; load it with the second-sensor reader of its benchmark (e.g. kind 'depthtrack', "
            "with the depth form the branches were trained on)"
        )
    if carried and not wanted:
        return (frame[:, :, :3] for frame in sequence)
    return iter(sequence)


def _track_scored(
    tracker: Tracker, sequence: TrackingSequence, on_frames: Callable[[int], None] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`track_sequence` that also keeps each frame's score (1 for the initial frame)."""
    boxes, times, scores = [sequence.init_box], [], [1.0]
    pending = 0
    for index, image in enumerate(tracker_frames(tracker, sequence)):
        start = time.perf_counter()
        if index == 0:
            tracker.initialize(image, sequence.init_box)
        else:
            output = tracker.track(image)
        times.append(time.perf_counter() - start)
        if index:
            boxes.append(_as_box(output, sequence.name, index))
            scores.append(_score(output, sequence.name, index))
        pending += 1
        if on_frames is not None and pending >= _PROGRESS_EVERY:
            on_frames(pending)
            pending = 0
    if on_frames is not None and pending:
        on_frames(pending)
    return np.array(boxes, dtype=np.float64), np.array(times, dtype=np.float64), np.array(scores, dtype=np.float64)


def _make_tracker(tracker: TrackerOrFactory) -> Tracker:
    if not isinstance(tracker, type) and hasattr(tracker, "initialize") and hasattr(tracker, "track"):
        return tracker  # type: ignore[return-value]
    if callable(tracker):
        made = tracker()
        if not (hasattr(made, "initialize") and hasattr(made, "track")):
            raise TypeError(f"the tracker factory returned {type(made).__name__}, which lacks initialize()/track()")
        return made
    raise TypeError(
        f"run_tracker needs a tracker (initialize(image, box) / track(image)) or a factory making one, "
        f"got {type(tracker).__name__}"
    )


def _run_shard(
    tracker: TrackerOrFactory,
    sequences: list[TrackingSequence],
    results_dir: Path,
    on_error: str,
    report: Callable[[tuple[Any, ...]], None],
    records: Mapping[str, Mapping[str, Any]],
) -> None:
    """Track each sequence of a shard; report ('frames', n), ('done', name, n, s) or ('skipped', name, why)."""
    for sequence in sequences:
        instance = _make_tracker(tracker)
        try:
            boxes, times, scores = _track_scored(instance, sequence, lambda n: report(("frames", n)))
        except (DatasetError, FrameReadError) as exc:
            if on_error == "raise":
                raise
            report(("skipped", sequence.name, str(exc)))
            continue
        write_results(results_dir, sequence.name, boxes, times, records[sequence.name], confidences=scores)
        report(("done", sequence.name, len(boxes), float(times.sum())))


def _worker(
    tracker: TrackerOrFactory,
    sequences: list[TrackingSequence],
    results_dir: Path,
    on_error: str,
    queue: Any,
    records: Mapping[str, Mapping[str, Any]],
    threads: int,
) -> None:
    try:
        import torch

        torch.set_num_threads(threads)  # before any computation: a forked worker must never start OpenMP's pool
        _run_shard(tracker, sequences, results_dir, on_error, queue.put, records)
    except BaseException as exc:  # the parent re-raises it with the worker's traceback
        queue.put(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        queue.put(("exit",))


def distributed_shard() -> tuple[int, int]:
    """(rank, world_size) from torchrun's RANK and WORLD_SIZE environment variables, (0, 1) without them."""
    try:
        rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        raise FusionAdapterError("RANK and WORLD_SIZE must be integers (as torchrun sets them)") from None
    if world < 1 or not 0 <= rank < world:
        raise FusionAdapterError(f"RANK={rank} is not in range for WORLD_SIZE={world}")
    return rank, world


def run_tracker(
    online_tracker: TrackerOrFactory,
    dataset: Sequence[TrackingSequence],
    results_dir: str | Path,
    *,
    workers: int = 1,
    on_error: str = "raise",
    progress: bool = True,
    rank: int | None = None,
    world_size: int | None = None,
    provenance: Mapping[str, Any] | None = None,
    threads: int | None = None,
) -> RunSummary:
    """Track every unfinished sequence of ``dataset`` and write its results (and record) into ``results_dir``.

    ``online_tracker`` is a protocol object (re-initialised on every sequence) or a zero-argument factory
    called once per sequence. ``workers`` > 1 starts that many processes, each with ``threads`` intra-op
    threads (default: this process's torch threads shared out over the workers, at least 1; with one
    worker the run uses them all); one-thread workers are forked, others spawned (the tracker must then
    pickle, or be a factory importable by the worker). ``rank``/``world_size`` default to torchrun's
    environment. ``on_error='skip'`` records bad frames and unusable first boxes
    instead of stopping. ``provenance`` (``tracker``, ``adapter``, ``adapter_sha256``, ``precision``,
    ``tracker_precision``, any JSON extras) goes into every ``<name>_record.json``; results already in the
    folder are kept only when their record names the same tracker, adapter checksum, precisions, frame
    count and first box, and they were made on the same kind of dataset, within their recorded split, from the
    same sensor prepared the same way. Each record notes the ``threads`` it was tracked with.
    """
    if on_error not in ON_ERROR:
        raise FusionAdapterError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if workers < 1:
        raise FusionAdapterError(f"workers must be >= 1, got {workers}")
    threads_per_worker(workers, threads)  # a bad count fails before anything is read
    env_rank, env_world = distributed_shard()
    rank = env_rank if rank is None else rank
    world_size = env_world if world_size is None else world_size
    if not 0 <= rank < world_size:
        raise FusionAdapterError(f"rank {rank} is not in range for world_size {world_size}")
    run = run_provenance(online_tracker, provenance)
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    summary = RunSummary(results_dir)
    todo, records = [], {}
    for sequence in list(dataset)[rank::world_size]:
        try:
            check_first_box(sequence)
        except DatasetError as exc:
            if on_error == "raise":
                raise
            summary.skipped.append(SkippedSequence(sequence.name, str(exc)))
            continue
        records[sequence.name] = sequence_record(sequence, run, dataset)
        if is_finished(results_dir, sequence):
            existing = read_record(results_dir, sequence.name)
            conflict, unchecked = (
                (None, []) if existing is None else _resume_conflict(existing, records[sequence.name], sequence)
            )
            if conflict:
                raise FusionAdapterError(
                    f"{results_path(results_dir, sequence.name)} is already there but was made with {conflict}; "
                    "write into another results folder, or delete that sequence's files to track it again"
                )
            summary.already_done.append(sequence.name)
            if unchecked:
                summary.unchecked[sequence.name] = unchecked
        else:
            todo.append(sequence)
    if not todo:
        return summary
    summary.workers = min(workers, len(todo))
    summary.threads = threads_per_worker(summary.workers, threads)
    start_method = "fork"
    if summary.workers > 1 and summary.threads > 1:
        start_method, summary.threads = _start_method(online_tracker, summary.threads, explicit=threads is not None)
    for sequence in todo:
        records[sequence.name] = {**records[sequence.name], "threads": summary.threads}
    bar = tqdm(total=sum(len(s) for s in todo), unit="frame", disable=not progress, desc=f"tracking ({len(todo)} seq)")

    def handle(message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "frames":
            bar.update(message[1])
        elif kind == "done":
            summary.tracked.append(message[1])
            summary.frames += message[2]
            summary.seconds += message[3]
        elif kind == "skipped":
            summary.skipped.append(SkippedSequence(message[1], message[2]))

    try:
        if summary.workers == 1:
            with using_threads(summary.threads):
                _run_shard(online_tracker, todo, results_dir, on_error, handle, records)
        else:
            how = (summary.workers, summary.threads, start_method)
            _run_parallel(online_tracker, todo, results_dir, on_error, how, handle, records)
    finally:
        bar.close()
    order = {s.name: i for i, s in enumerate(todo)}
    summary.tracked.sort(key=order.__getitem__)
    return summary


_SPAWN_HINT = (
    "; spawned workers import the main script again, so in a script call run_tracker under "
    '`if __name__ == "__main__":`, or pass threads=1 (forked workers)'
)


def _start_method(tracker: TrackerOrFactory, threads: int, explicit: bool) -> tuple[str, int]:
    """How to start workers of several threads: spawned, when the tracker (or factory) pickles; otherwise, for the
    default thread count, forked with one thread each (an explicit count it cannot honour is an error)."""
    try:
        pickle.dumps(tracker)
    except Exception as exc:  # anything a pickler raises (locks, lambdas, hooks): the tracker cannot travel
        if not explicit:
            return "fork", 1
        raise FusionAdapterError(
            f"threads={threads} with several workers needs spawned worker processes, which get the tracker pickled, "
            f"and this one does not pickle ({type(exc).__name__}: {exc}); pass threads=1 (forked workers, --threads "
            "1), or a tracker factory defined at module level (each worker builds its own tracker)"
        ) from None
    return "spawn", threads


def _run_parallel(
    tracker: TrackerOrFactory,
    todo: list[TrackingSequence],
    results_dir: Path,
    on_error: str,
    how: tuple[int, int, str],
    handle: Callable[[tuple[Any, ...]], None],
    records: Mapping[str, Mapping[str, Any]],
) -> None:
    """Track ``todo`` in ``how = (workers, threads, start method)`` processes, passing their reports to ``handle``."""
    workers, threads, start_method = how
    if start_method not in multiprocessing.get_all_start_methods():
        start_method = "spawn"
    context = multiprocessing.get_context(start_method)
    queue = context.Queue()
    processes = [
        context.Process(
            target=_worker,
            args=(tracker, todo[w::workers], results_dir, on_error, queue, records, threads),
            daemon=True,
        )
        for w in range(workers)
    ]
    for process in processes:
        process.start()
    running, errors = len(processes), []
    try:
        while running:
            try:
                message = queue.get(timeout=1.0)
            except queue_module.Empty:
                if not any(p.is_alive() for p in processes) and queue.empty():
                    errors.append(
                        f"{running} worker(s) died without reporting (exit codes {[p.exitcode for p in processes]})"
                        + _SPAWN_HINT * (start_method != "fork")
                    )
                    break
                continue
            if message[0] == "exit":
                running -= 1
            elif message[0] == "error":
                errors.append(message[1])
            else:
                handle(message)
    finally:
        for process in processes:
            process.join(timeout=5)
            if process.is_alive():
                process.terminate()
    if errors:
        raise StateError("a tracking worker failed:\n" + "\n".join(errors))
