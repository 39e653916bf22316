"""One writer per store: an exclusive ``fcntl.flock`` on a lock file inside the store.

The kernel releases the lock when its holder exits or dies (SIGKILL, out of memory), so a lock
left by a dead process is no lock: the next writer takes it and rewrites the holder's record.
The file records who holds it (pid, host, start time, command), so a refused writer can name
the holder. Locks are per host (``flock`` on a network file system may not exclude writers on
other hosts): see docs/dataset-format.md. The lock file is opened without following a symbolic link (a
link planted in a store would otherwise have its target truncated) and removed when its holder releases it,
so a finished store holds no file that Zarr readers do not know.
"""

from __future__ import annotations

import contextlib
import errno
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


def _open_lock_file(store: Path, flags: int) -> int:
    try:
        return os.open(store / LOCK_NAME, flags | os.O_NOFOLLOW, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise DatasetError(f"{store / LOCK_NAME}: is a symbolic link, not this toolkit's lock file; refusing to "
                               "follow it (remove the link to write this store)") from None
        raise


class StoreLock:
    """The exclusive writer lock of the store directory ``path`` (which must exist).

    ``acquire()`` raises :class:`DatasetError` naming the holder when another live process
    holds it; ``release()`` (or the process's exit) frees it.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self) -> None:
        fd = self._open_locked()
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv)[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        self._fd = fd

    def _open_locked(self) -> int:
        """The lock file's descriptor, locked; the file is the one at the path (a releasing holder
        removes it: a lock taken on a removed file would exclude nobody, so that one is opened again)."""
        for _ in range(_ATTEMPTS):
            fd = _open_lock_file(self.path, os.O_RDWR | os.O_CREAT)
            try:
                self._lock(fd)
                if os.fstat(fd).st_ino == os.stat(self.path / LOCK_NAME, follow_symlinks=False).st_ino:
                    return fd
            except FileNotFoundError:
                pass  # removed by its holder between the open and the lock
            except BaseException:
                os.close(fd)
                raise
            os.close(fd)
        raise DatasetError(f"{self.path / LOCK_NAME}: keeps being removed while this writer takes it; "
                           "is another program deleting it?")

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
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path / LOCK_NAME)  # under the lock: a waiting writer sees the file gone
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
        fd = _open_lock_file(path, os.O_RDONLY)
    except (OSError, DatasetError):
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return _holder_text(path)
    finally:
        os.close(fd)  # closing also drops the shared lock taken for the test
    return None
