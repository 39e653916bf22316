"""One writer per store: an exclusive ``fcntl.flock`` on a lock file inside the store.

The kernel releases the lock when its holder exits or dies (SIGKILL, out of memory), so a lock
left by a dead process is no lock: the next writer takes it and rewrites the holder's record.
The file records who holds it (pid, host, start time, command), so a refused writer can name
the holder. Locks are per host (``flock`` on a network file system may not exclude writers on
other hosts): see docs/dataset-format.md.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from fbi_data.dataset.format import DatasetError

#: name of the lock file in the store's root directory (a dot file: Zarr readers list no such member)
LOCK_NAME = ".fbi-writer.lock"
_ATTEMPTS = 10  # tries, 50 ms apart, before a held lock is reported


def _holder_text(path: Path) -> str:
    try:
        info = json.loads((path / LOCK_NAME).read_text() or "{}")
    except (OSError, ValueError):
        info = {}
    if not info:
        return "another process (it has not recorded itself yet)"
    return (f"pid {info.get('pid')} on host {info.get('host')}, writing since {info.get('started')}"
            f" ({info.get('command', '?')})")


class StoreLock:
    """The exclusive writer lock of the store directory ``path`` (which must exist).

    ``acquire()`` raises :class:`DatasetError` naming the holder when another live process
    holds it; ``release()`` (or the process's exit) frees it.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self) -> None:
        fd = os.open(self.path / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            self._lock(fd)
        except BaseException:
            os.close(fd)
            raise
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv)[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        self._fd = fd

    def _lock(self, fd: int) -> None:
        for _ in range(_ATTEMPTS):  # a reader's test (writer_holding) holds it for microseconds: try again
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                time.sleep(0.05)
        raise DatasetError(
            f"{self.path}: another writer holds this store: {_holder_text(self.path)}; "
            "wait for it to finish (or stop it), then rerun with --resume"
        )

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)  # no holder recorded once nobody holds it
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None


def writer_holding(path: str | Path) -> str | None:
    """Who writes the store ``path`` now (pid, host, start), or None when no live process does."""
    path = Path(path)
    try:
        fd = os.open(path / LOCK_NAME, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return _holder_text(path)
    finally:
        os.close(fd)  # closing also drops the shared lock taken for the test
    return None
