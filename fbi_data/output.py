"""Files written by commands: an existing one is refused unless ``--overwrite``, and the file appears
under its name only once complete (written to a temporary name in the same folder, then renamed)."""

from __future__ import annotations

import contextlib
import glob
import os
import socket
from collections.abc import Iterator
from pathlib import Path


class OutputError(ValueError):
    """An output path that cannot or must not be written; the message names it."""


def plain_name(name: str, what: str) -> str:
    """``name`` when it can name a file inside a folder: not empty, no path separator, not ``.`` / ``..``,
    no NUL (a name read from a file a stranger wrote must not lead a write outside the folder)."""
    if not isinstance(name, str) or not name or name in (".", "..") or any(c in name for c in ("/", "\\", "\0")):
        raise ValueError(f"{what} {name!r}: must be a plain name (no '/', '\\' or '..'): it names a file")
    return name


def check_output_file(path: str | Path, overwrite: bool = False) -> Path:
    """``path`` as a file this command may write, checked before any work: not a directory, not an
    existing file (unless ``overwrite``), not a link to nothing, in a folder that exists or can be made and
    is writable."""
    p = Path(path)
    if p.is_symlink() and not p.exists():
        raise OutputError(f"{p}: is a symbolic link to {os.readlink(p)}, which does not exist; remove the link "
                          "or give another path")
    if p.is_dir():
        raise OutputError(f"{p}: is a directory; give the path of a file to write")
    if p.exists() and not overwrite:
        raise OutputError(f"{p}: already exists; pass --overwrite to replace it")
    check_writable_folder(p.parent, p)
    return p


def check_writable_folder(folder: str | Path, target: str | Path | None = None) -> None:
    """``folder`` (or, when missing, the nearest folder above it, where it would be made) is a writable
    directory; ``target`` names what is to be written there, for the message."""
    what = target if target is not None else folder
    folder = Path(folder)
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise OutputError(f"{folder}: is not a directory, cannot write {what} there")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{folder}: folder is not writable, cannot write {what}")


_HOST = socket.gethostname().replace("/", "_")


def _remove_stale_partials(p: Path) -> None:
    """Delete the temporary files of ``p`` that a killed command of this host left (its pid is gone); a
    live command's, another host's and every other file stay."""
    prefix, suffix = f".{p.stem}.{_HOST}-", f".partial{p.suffix}"
    for tmp in p.parent.glob(f"{glob.escape(prefix)}*{glob.escape(suffix)}"):
        pid = tmp.name[len(prefix):-len(suffix)]
        if not pid.isdigit() or tmp.is_symlink() or not tmp.is_file():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        except PermissionError:  # alive, another user's
            pass


@contextlib.contextmanager
def atomic_output(path: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix) to write; on success it is renamed to
    ``path``, on any error deleted, so a killed or failed command leaves no half file under the name."""
    p = check_output_file(path, overwrite)
    p.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(p)
    tmp = p.with_name(f".{p.stem}.{_HOST}-{os.getpid()}.partial{p.suffix}")
    try:
        open(tmp, "wb").close()  # the folder takes a file (root passes os.access checks a read-only mount fails)
        yield tmp
        if p.exists() and not overwrite:  # made by someone else while this command ran
            raise OutputError(f"{p}: appeared while this command ran; pass --overwrite to replace it")
        os.replace(tmp, p)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
