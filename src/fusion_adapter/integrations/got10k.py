"""The got10k toolkit (PyPI ``got10k``): a fused tracker as the toolkit's own tracker class.

    from got10k.experiments import ExperimentGOT10k, ExperimentOTB, ExperimentLaSOT
    from fusion_adapter.integrations import got10k as fa_got10k

    tracker = fa_got10k.tracker("runs/tomp50-trans2seg/adapter", checkpoint="ToMP50.pth.tar")
    experiment = ExperimentGOT10k("data/GOT-10k", subset="val", result_dir="results", report_dir="reports")
    experiment.run(tracker)
    experiment.report([tracker.name])

The toolkit's experiments call ``init(image, box)`` and ``update(image) -> box`` on PIL images and
write ``<result_dir>/<benchmark>/<tracker.name>/...``; OTB-style experiments (OTB, LaSOT, UAV123, NfS,
TColor128, DTB70) write one comma-separated ``<sequence>.txt`` per sequence, which ``fa.eval`` reads as
it is; GOT-10k writes ``<sequence>/<sequence>_001.txt``, which :func:`import_results` copies into
pytracking's layout for ``fa.eval``.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FusionAdapterError, MissingFileError
from ..fileio import atomic_write_text
from . import online_tracker, require, safe_name

__all__ = ["import_results", "tracker", "tracker_class"]


@functools.cache
def tracker_class() -> type:
    """The got10k ``Tracker`` subclass that runs one of our trackers (built on first use: needs got10k)."""
    base = require("got10k.trackers", package="got10k", extra="got10k").Tracker

    class FusedGot10kTracker(base):  # type: ignore[misc, valid-type]
        """A got10k tracker around an ``initialize`` / ``track`` tracker; ``last_score`` is the latest confidence."""

        def __init__(self, online: Any, name: str, is_deterministic: bool = True) -> None:
            super().__init__(name=name, is_deterministic=is_deterministic)
            self.online = online
            self.last_score: float | None = None

        def init(self, image: Any, box: Any) -> None:
            """Start on ``image`` (PIL or HxWx3 RGB uint8) at ``box`` (x, y, w, h)."""
            self.online.initialize(_rgb_array(image), _as_box(box))
            self.last_score = None

        def update(self, image: Any) -> np.ndarray:
            """Track into ``image``; returns the box (x, y, w, h) as a float array, as the toolkit stores it."""
            output = self.online.track(_rgb_array(image))
            box, score = output if _is_box_and_score(output) else (output, None)
            self.last_score = None if score is None else float(score)
            return np.asarray(box, dtype=np.float64).reshape(4)

    FusedGot10kTracker.__module__ = __name__
    return FusedGot10kTracker


def tracker(
    source: Any,
    *,
    name: str | None = None,
    params: dict[str, Any] | None = None,
    deterministic: bool = True,
    device: str | None = None,
    **network_kwargs: Any,
) -> Any:
    """A got10k toolkit tracker running ``source``: an adapter directory, a ``FusedModel`` or a tracker object.

    An adapter directory rebuilds its recorded tracker (``network_kwargs``, e.g. ``checkpoint=`` or
    ``pretrained=True``, go to its builder) fused, in eval mode; ``params`` go to the online tracker.
    ``name`` names the result folder (default: tracker and adapter folder; characters a folder name cannot
    hold become '_'). The library's trackers give
    the same boxes on every run, so ``deterministic`` (True) spares GOT-10k's three repetitions.
    """
    cls = tracker_class()
    online, default_name = online_tracker(source, params=params, device=device, **network_kwargs)
    return cls(online, safe_name(name) if name else default_name, is_deterministic=deterministic)


def import_results(folder: str | os.PathLike, out: str | os.PathLike, *, repetition: int = 1) -> list[str]:
    """Copy ExperimentGOT10k's results of one tracker (``<result_dir>/GOT-10k/<name>``) into ``out`` for fa.eval.

    Each ``<seq>/<seq>_NNN.txt`` of repetition ``repetition`` becomes ``out/<seq>.txt`` unchanged (comma
    separated, as fa.eval reads it), and that repetition's column of ``<seq>_time.txt`` becomes
    ``out/<seq>_time.txt``. Returns the sequence names, sorted.
    """
    folder, out = Path(folder), Path(out)
    if not folder.is_dir():
        raise MissingFileError(
            f"{folder} is not a folder; give the tracker's GOT-10k result folder, <result_dir>/GOT-10k/<tracker name>"
        )
    names = []
    for sequence_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
        results = sequence_dir / f"{sequence_dir.name}_{repetition:03d}.txt"
        if not results.is_file():
            continue
        atomic_write_text(out / f"{sequence_dir.name}.txt", results.read_text(encoding="utf-8"))
        times = sequence_dir / f"{sequence_dir.name}_time.txt"
        if times.is_file():
            table = np.loadtxt(times, delimiter=",", ndmin=2)
            if table.shape[1] >= repetition:
                column = table[:, repetition - 1]
                atomic_write_text(out / f"{sequence_dir.name}_time.txt", "".join(f"{t:f}\n" for t in column))
        names.append(sequence_dir.name)
    if not names:
        raise FusionAdapterError(
            f"{folder} holds no GOT-10k results of repetition {repetition} (<sequence>/<sequence>_"
            f"{repetition:03d}.txt); run ExperimentGOT10k(...).run(tracker) first, or pass the repetition it wrote"
        )
    return names


def _rgb_array(image: Any) -> np.ndarray:
    """A PIL image (as the toolkit passes) or an array, as the HxWx3 RGB uint8 array our trackers take."""
    if hasattr(image, "convert") and hasattr(image, "mode"):
        image = image.convert("RGB") if image.mode != "RGB" else image
    array = np.array(image)  # a copy: arrays of PIL images are read-only, and torch warns on those
    if array.dtype != np.uint8:
        raise FusionAdapterError(
            f"the got10k tracker takes PIL images or uint8 arrays, got an array of {array.dtype}; convert the frame "
            "with PIL.Image.open(path).convert('RGB') as the toolkit does"
        )
    return array


def _as_box(box: Any) -> tuple[float, float, float, float]:
    values = np.asarray(box, dtype=np.float64).reshape(-1)
    if values.shape != (4,):
        raise FusionAdapterError(f"a got10k box is (x, y, w, h), got {values.size} numbers")
    x, y, w, h = (float(v) for v in values)
    return (x, y, w, h)


def _is_box_and_score(output: Any) -> bool:
    return isinstance(output, tuple) and len(output) == 2 and np.ndim(output[1]) == 0
