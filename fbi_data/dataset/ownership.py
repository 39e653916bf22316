"""What in a store's tree this toolkit's writer made, so that ``--overwrite`` deletes nothing else.

The writer makes Zarr metadata files, the groups ``data/`` and ``meta/``, the arrays of ``data/`` and
``meta/episode_ends`` with their chunk files, and its lock file; anything else anywhere in the tree (a
user's note in ``data/``, a whole store nested there, a file among the chunks, a symbolic link) is not its.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from fbi_data.dataset.format import DATA_GROUP, EPISODE_ENDS
from fbi_data.dataset.lock import LOCK_NAME

_METADATA = frozenset({".zgroup", ".zattrs", ".zarray", ".zmetadata", "zarr.json"})
_CHUNK_KEY = re.compile(r"\d+(\.\d+)*")  # a zarr 2 chunk file ("3.0.0"); zarr 3 nests "c/3/0/0"


def foreign_paths(path: Path) -> list[str]:
    """Paths under the store ``path`` (relative, first few) that this toolkit's writer does not make: anything
    but Zarr metadata and the chunks of the arrays of ``data/`` and ``meta/episode_ends``; a link is foreign."""
    arrays = {f"{DATA_GROUP}/{name}" for name in _array_names(path / DATA_GROUP)} | {EPISODE_ENDS}
    found: list[str] = []
    for top, dirs, files in os.walk(path):
        rel = Path(top).relative_to(path).as_posix()
        in_array = next((a for a in arrays if rel == a or rel.startswith(a + "/c")), None)
        for name in sorted(dirs) + sorted(files):
            entry = Path(top) / name
            sub = f"{rel}/{name}" if rel != "." else name
            if entry.is_symlink():
                ok = False
            elif name in _METADATA or (rel == "." and name == LOCK_NAME):
                ok = in_array is None or rel == in_array
            elif in_array is not None:
                ok = bool(_CHUNK_KEY.fullmatch(name)) or (rel == in_array and name == "c" and entry.is_dir())
            else:
                ok = entry.is_dir() and (sub in arrays or (rel == "." and name in (DATA_GROUP, "meta")))
            if not ok:
                found.append(sub)
        dirs[:] = [d for d in dirs if not (Path(top) / d).is_symlink() and f"{rel}/{d}".removeprefix("./") not in found]
        if len(found) >= 5:
            break
    return found[:5]


def _array_names(group: Path) -> list[str]:
    """Names of the entries of ``group`` that hold Zarr array metadata."""
    if not group.is_dir() or group.is_symlink():
        return []
    names = []
    for entry in group.iterdir():
        meta = entry / "zarr.json"
        if (entry / ".zarray").is_file() or (meta.is_file() and '"array"' in meta.read_text(errors="replace")):
            names.append(entry.name)
    return names
