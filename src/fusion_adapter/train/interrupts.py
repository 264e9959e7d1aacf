"""Ctrl-C during training: the first SIGINT lets the step finish (then the loop checkpoints and stops), a second
one stops at once."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["Interrupts", "TrainingInterrupted"]

logger = logging.getLogger("fusion_adapter.train")


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a run after a whole step; ``checkpoint`` resumes it exactly."""

    def __init__(self, message: str, checkpoint: Path | None) -> None:
        super().__init__(message)
        self.checkpoint = checkpoint


class Interrupts:
    """SIGINT sets a flag (the loop stops after the step); a second SIGINT raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.requested = False

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        logger.warning("interrupt: finishing this step and writing a checkpoint (Ctrl-C again to stop at once)")

    @contextlib.contextmanager
    def installed(self) -> Iterator[Interrupts]:
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous = signal.signal(signal.SIGINT, self._handle)
        try:
            yield self
        finally:
            signal.signal(signal.SIGINT, previous)


