"""The tracker protocol the runner drives (got10k-style); trackers need not import it."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

Box = tuple[float, float, float, float]


@runtime_checkable
class Tracker(Protocol):
    """Anything with ``initialize(image, box)`` and ``track(image) -> (box, score)``.

    Images are HxWx3 uint8 RGB arrays; boxes are (x, y, w, h) in float pixels. ``initialize`` is called
    on each sequence's first frame, so one object can run many sequences.
    """

    def initialize(self, image: np.ndarray, box: Box) -> None: ...

    def track(self, image: np.ndarray) -> tuple[Box, float]: ...
