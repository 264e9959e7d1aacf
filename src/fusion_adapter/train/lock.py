"""``train.lock``: one training per run folder at a time (see :class:`RunLock`)."""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path

from ..errors import StateError

try:
    import fcntl
except ImportError:  # pragma: no cover (not POSIX: the lock relies on the pid alone)
    fcntl = None

__all__ = ["LOCK_FILE", "RunLock", "RunLockedError"]

LOCK_FILE = "train.lock"


class RunLockedError(StateError):
    """Another process is training in the same run folder."""


class RunLock:
    """``train.lock`` in a run folder: one training per folder at a time (see the module docstring).

    The file holds the owner's pid and host; on POSIX it is also ``flock``ed, so a killed owner's lock is
    released by the system and a new run takes it over (naming the dead pid). Without flock a lock whose pid
    is not running on this host counts as stale.
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.path = Path(run_dir) / LOCK_FILE
        self.stale_owner: str | None = None
        self._fd: int | None = None
        self._created_dir = False

    def acquire(self) -> RunLock:
        """Take the lock or raise :class:`RunLockedError` naming the process that holds it."""
        if not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._created_dir = True
        for _ in range(10):  # another process may remove or replace the file between our open and lock
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            owner = _read_owner(fd)
            if not self._lock(fd, owner):
                os.close(fd)
                raise RunLockedError(
                    f"{self.path.parent} is in use by another training ({owner or 'owner unknown'}); wait for it to "
                    f"finish or train into another folder. If no training runs there, delete {self.path}"
                )
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            if owner and owner.split()[0] != str(os.getpid()):
                self.stale_owner = owner
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
            os.fsync(fd)
            self._fd = fd
            return self
        raise RunLockedError(
            f"could not take {self.path}: other processes keep replacing it; train into another folder"
        )

    @staticmethod
    def _lock(fd: int, owner: str) -> bool:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return False
            return True
        return not _owner_alive(owner)  # pragma: no cover (not POSIX)

    def release(self) -> None:
        """Remove the lock file (and the run folder, when the lock made it and nothing else was written)."""
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)
            self._fd = None
        if self._created_dir:
            with contextlib.suppress(OSError):
                self.path.parent.rmdir()  # only when empty

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_owner(fd: int) -> str:
    try:
        return os.pread(fd, 256, 0).decode(errors="replace").strip()
    except OSError:
        return ""


def _owner_alive(owner: str) -> bool:
    """Whether the pid of a lock's ``"PID HOST"`` is a running process on this host (unknown hosts count as alive)."""
    parts = owner.split()
    if not parts or not parts[0].isdigit():
        return False
    if len(parts) > 1 and parts[1] != socket.gethostname():
        return True
    try:
        os.kill(int(parts[0]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


