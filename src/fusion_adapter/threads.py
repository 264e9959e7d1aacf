"""CPU threads: how many intra-op threads a computation uses, and the ``--threads`` option of the commands.

torch's default is one intra-op thread per physical core. That is right for one process, and wrong for N worker
processes on the same cores: each would start that many threads, and on small networks the threads spend more time
synchronising than computing (``track`` on tomp_tiny ran 10x slower with 2 workers x 2 threads than with 2 x 1 on
2 cores; docs/benchmarks.md). So the default shares the threads out: ``threads_per_worker(workers)`` is this
process's thread budget (``torch.get_num_threads()``: the cores, unless ``OMP_NUM_THREADS`` or
``torch.set_num_threads`` said fewer) divided by the worker count, at least 1.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager

from .errors import FusionAdapterError

__all__ = ["add_argument", "apply", "thread_budget", "threads_per_worker", "using_threads"]


def thread_budget() -> int:
    """The intra-op threads this process may use: torch's count (the cores unless told otherwise)."""
    import torch

    return max(1, torch.get_num_threads())


def threads_per_worker(workers: int = 1, threads: int | None = None) -> int:
    """Threads for each of ``workers`` processes: ``threads`` when given, else the budget shared out (at least 1)."""
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise FusionAdapterError(f"threads must be a whole number >= 1 (or None for the default), got {threads!r}")
        return threads
    if workers < 1:
        raise FusionAdapterError(f"workers must be >= 1, got {workers}")
    return max(1, thread_budget() // workers)


@contextmanager
def using_threads(threads: int) -> Iterator[int]:
    """Run the block with ``threads`` intra-op threads, and give the process its previous count back after."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield threads
    finally:
        torch.set_num_threads(before)


def add_argument(
    parser: argparse.ArgumentParser, default_help: str = "torch's default, one per core", per_worker: bool = False
) -> None:
    """The ``--threads N`` option: intra-op CPU threads (of each worker process, ``per_worker``)."""
    parser.add_argument(
        "--threads", type=_positive, default=None, metavar="N",
        help=f"torch CPU threads{' per worker' * per_worker} (default: {default_help})",
    )  # fmt: skip


def apply(args: argparse.Namespace) -> None:
    """Set the process's torch threads from ``--threads`` (nothing when it was not given)."""
    import torch

    if getattr(args, "threads", None) is not None:
        torch.set_num_threads(args.threads)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of threads, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"threads must be >= 1, got {value}")
    return value
