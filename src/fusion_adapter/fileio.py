"""Atomic file writes: readers see the old file or the whole new one, never a part.

Every file is written to a temporary file in the same folder (``.NAME.XXXX.tmp``, a name no reader
takes), flushed to disk, then renamed over its target; a failure on the way (a full disk, Ctrl-C, an
exception in a writer) removes the temporary file and leaves the target as it was.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

_FILE_MODE = 0o644


def _temporary(path: Path) -> Path:
    """A new empty temporary file beside ``path`` (same folder, so that the rename stays atomic)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    return Path(tmp)


def _write_all(handle, data: bytes) -> None:  # noqa: ANN001 (a binary file object)
    """Write ``data`` to ``handle`` (one place, so that tests can make it fail half-way, like a full disk)."""
    handle.write(data)


def _fill(tmp: Path, data: bytes) -> None:
    with open(tmp, "wb") as handle:
        _write_all(handle, data)
        handle.flush()
        os.fsync(handle.fileno())
    os.chmod(tmp, _FILE_MODE & ~_umask())


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every file system lets a folder be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    The file gets ordinary permissions (0644 less the umask), not mkstemp's private 0600, so shared
    checkpoints and results stay readable.
    """
    atomic_write_files([(path, data)])


def atomic_write_files(items: Sequence[tuple[str | os.PathLike, bytes]]) -> None:
    """Write several files that belong together: every one to a temporary file first, then the renames in order.

    A failure while writing (a full disk) leaves every target as it was. Only a crash between two renames can
    leave some targets new and the rest old, so put last the file that says the others are complete (a
    description holding their checksum).
    """
    staged: list[tuple[Path, Path]] = []
    try:
        for target, data in items:
            target = Path(target)
            tmp = _temporary(target)
            staged.append((tmp, target))
            _fill(tmp, data)
        for tmp, target in staged:
            os.replace(tmp, target)
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    for folder in {target.parent for _, target in staged}:
        _fsync_dir(folder)


@contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` for a writer that needs a file name; renamed to ``path`` when the block
    ends without an exception (check the file inside the block), removed otherwise."""
    path = Path(path)
    tmp = _temporary(path)
    try:
        yield tmp
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp, _FILE_MODE & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _umask() -> int:
    """The process umask, read from /proc where possible (setting it to read it races with threads)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    return 0o022
