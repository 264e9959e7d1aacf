"""Run a tracker over a dataset and write pytracking-format results, resumably and in parallel.

Each finished sequence leaves ``<results_dir>/<name>.txt`` (one ``x<TAB>y<TAB>w<TAB>h`` row per frame,
integer pixels as pytracking writes them; the first row is the initial box) and ``<name>_time.txt``
(seconds per frame, the first being ``initialize``). Files are written to a temporary name and moved
into place, so a present results file is a complete one and an interrupted run resumes where it
stopped. Sequences are sharded over worker processes and over torchrun ranks (RANK / WORLD_SIZE: rank
r takes sequences r::world_size).
"""

from __future__ import annotations

import multiprocessing
import os
import queue as queue_module
import re
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..data.dataset import ON_ERROR, DatasetError, SkippedSequence
from ..data.sequence import FrameReadError, TrackingSequence
from ..errors import FusionAdapterError
from ..fileio import atomic_write_text
from .protocol import Box, Tracker

TrackerOrFactory = Tracker | Callable[[], Tracker]
_PROGRESS_EVERY = 25


@dataclass
class RunSummary:
    """What a run did: sequences tracked, found finished, and skipped for bad data (with why)."""

    results_dir: Path
    tracked: list[str] = field(default_factory=list)
    already_done: list[str] = field(default_factory=list)
    skipped: list[SkippedSequence] = field(default_factory=list)
    frames: int = 0
    seconds: float = 0.0

    @property
    def fps(self) -> float:
        """Frames per second over the tracked sequences (tracker time only, decoding excluded)."""
        return self.frames / self.seconds if self.seconds > 0 else float("nan")

    def __str__(self) -> str:
        lines = [
            f"tracked {len(self.tracked)} sequence(s), {self.frames} frames at {self.fps:.1f} FPS; "
            f"{len(self.already_done)} already finished; results in {self.results_dir}"
        ]
        lines.extend(f"skipped {s.name}: {s.reason}" for s in self.skipped)
        return "\n".join(lines)


def results_path(results_dir: str | Path, name: str) -> Path:
    """Where the boxes of sequence ``name`` go (pytracking's naming)."""
    return Path(results_dir) / f"{name}.txt"


def times_path(results_dir: str | Path, name: str) -> Path:
    """Where the per-frame times of sequence ``name`` go."""
    return Path(results_dir) / f"{name}_time.txt"


def write_results(results_dir: str | Path, name: str, boxes: np.ndarray, times: Iterable[float]) -> Path:
    """Write one sequence's boxes (tab separated, truncated to int as pytracking does) and times, atomically."""
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    rows = np.asarray(boxes, dtype=np.float64).astype(np.int64)
    atomic_write_text(times_path(results_dir, name), "".join(f"{t:f}\n" for t in times))
    atomic_write_text(results_path(results_dir, name), "".join("\t".join(str(v) for v in row) + "\n" for row in rows))
    return results_path(results_dir, name)


def read_results(path: str | Path) -> np.ndarray:
    """Read a results file (tab-, comma- or space-separated x,y,w,h rows) into an N x 4 float array."""
    path = Path(path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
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


def track_sequence(
    tracker: Tracker, sequence: TrackingSequence, on_frames: Callable[[int], None] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Run one sequence: initialise on frame 0 with its ground truth, track the rest; boxes and seconds."""
    boxes, times = [sequence.init_box], []
    pending = 0
    for index, image in enumerate(sequence):
        start = time.perf_counter()
        if index == 0:
            tracker.initialize(image, sequence.init_box)
        else:
            output = tracker.track(image)
        times.append(time.perf_counter() - start)
        if index:
            boxes.append(_as_box(output, sequence.name, index))
        pending += 1
        if on_frames is not None and pending >= _PROGRESS_EVERY:
            on_frames(pending)
            pending = 0
    if on_frames is not None and pending:
        on_frames(pending)
    return np.array(boxes, dtype=np.float64), np.array(times, dtype=np.float64)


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
) -> None:
    """Track each sequence of a shard; report ('frames', n), ('done', name, n, s) or ('skipped', name, why)."""
    for sequence in sequences:
        instance = _make_tracker(tracker)
        try:
            boxes, times = track_sequence(instance, sequence, lambda n: report(("frames", n)))
        except (DatasetError, FrameReadError) as exc:
            if on_error == "raise":
                raise
            report(("skipped", sequence.name, str(exc)))
            continue
        write_results(results_dir, sequence.name, boxes, times)
        report(("done", sequence.name, len(boxes), float(times.sum())))


def _worker(tracker: TrackerOrFactory, sequences: list[TrackingSequence], results_dir: Path, on_error: str, queue: Any) -> None:
    try:
        _run_shard(tracker, sequences, results_dir, on_error, queue.put)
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
    tracker: TrackerOrFactory,
    dataset: Sequence[TrackingSequence],
    results_dir: str | Path,
    *,
    workers: int = 1,
    on_error: str = "raise",
    progress: bool = True,
    rank: int | None = None,
    world_size: int | None = None,
) -> RunSummary:
    """Track every unfinished sequence of ``dataset`` and write its results into ``results_dir``.

    ``tracker`` is a protocol object (re-initialised on every sequence) or a zero-argument factory
    called once per sequence. ``workers`` > 1 forks that many processes; ``rank``/``world_size``
    default to torchrun's environment. ``on_error='skip'`` records bad frames instead of stopping.
    """
    if on_error not in ON_ERROR:
        raise FusionAdapterError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if workers < 1:
        raise FusionAdapterError(f"workers must be >= 1, got {workers}")
    env_rank, env_world = distributed_shard()
    rank = env_rank if rank is None else rank
    world_size = env_world if world_size is None else world_size
    if not 0 <= rank < world_size:
        raise FusionAdapterError(f"rank {rank} is not in range for world_size {world_size}")
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    summary = RunSummary(results_dir)
    todo = []
    for sequence in list(dataset)[rank::world_size]:
        if is_finished(results_dir, sequence):
            summary.already_done.append(sequence.name)
        else:
            todo.append(sequence)
    if not todo:
        return summary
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
        if workers == 1 or len(todo) == 1:
            _run_shard(tracker, todo, results_dir, on_error, handle)
        else:
            _run_parallel(tracker, todo, results_dir, on_error, min(workers, len(todo)), handle)
    finally:
        bar.close()
    order = {s.name: i for i, s in enumerate(todo)}
    summary.tracked.sort(key=order.__getitem__)
    return summary


def _run_parallel(
    tracker: TrackerOrFactory,
    todo: list[TrackingSequence],
    results_dir: Path,
    on_error: str,
    workers: int,
    handle: Callable[[tuple[Any, ...]], None],
) -> None:
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if "fork" in methods else None)
    queue = context.Queue()
    processes = [
        context.Process(target=_worker, args=(tracker, todo[w::workers], results_dir, on_error, queue), daemon=True)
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
        raise RuntimeError("a tracking worker failed:\n" + "\n".join(errors))
