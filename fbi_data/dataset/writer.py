"""Streaming writer of ``fbi-dataset`` Zarr stores, an episode or a group of episodes at a time, resumable.

Commit protocol (what makes a killed run recoverable), per group:

1. every ``data/*`` array is resized and the group's frames written;
2. the ``episode_names`` attribute gets the new names;
3. ``meta/episode_ends`` gets the new ends: this is the commit point.

A store killed anywhere in 1-3 therefore holds the previous episodes intact,
``episode_ends`` lists exactly the committed ones (an entry whose value was
never written reads as the fill value 0 and is discarded), frames beyond
``episode_ends[-1]`` are garbage, and ``episode_names[:len(episode_ends)]``
names the committed episodes. Resuming truncates the garbage.
"""

from __future__ import annotations

import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import zarr

from fbi_data import __version__
from fbi_data.dataset.format import (
    CHUNK_FRAMES,
    DATA_GROUP,
    EPISODE_ENDS,
    FORMAT_NAME,
    FORMAT_VERSION,
    PROVENANCE_KEYS,
    DatasetError,
    compressor,
    json_normalized,
)


def is_zarr_store(path: Path) -> bool:
    """True when ``path`` is the root of a Zarr group (format 2 or 3)."""
    return (path / ".zgroup").is_file() or (path / "zarr.json").is_file()


def committed_episodes(ends: np.ndarray, num_frames: int) -> int:
    """Number of committed entries of ``episode_ends``: the longest strictly increasing
    prefix of positive ends that fits within ``num_frames`` frames."""
    count, prev = 0, 0
    for end in ends:
        if end <= prev or end > num_frames:
            break
        count, prev = count + 1, int(end)
    return count


class DatasetWriter:
    """Writes a store episode by episode; memory does not grow with the episode count.

    path: the store directory. attrs: root attributes (provenance, see
    docs/dataset-format.md); ``format``, ``format_version``, ``toolkit_version``,
    ``episode_names`` and ``complete`` are managed here.
    resume: continue an existing store after its last complete episode (its
    provenance must match ``attrs``); a missing store is created.
    overwrite: delete an existing store and start again.
    Without either, an existing path is refused. ``zarr_format``: 2 (default,
    readable by zarr 2.x) or 3. Call ``finalize()`` at the end (or use ``with``:
    a clean exit finalises, an exception leaves ``complete = False``).
    """

    def __init__(self, path: str | Path, attrs: dict | None = None, *, resume: bool = False,
                 overwrite: bool = False, zarr_format: int = 2, chunk_frames: int = CHUNK_FRAMES):
        self.path = Path(path)
        self.zarr_format = int(zarr_format)
        self.chunk_frames = int(chunk_frames)
        self._reserved = (0, 0)  # (frames, episodes) the arrays grow to at once: see reserve()
        self._pool: ThreadPoolExecutor | None = None  # writes the arrays in parallel (write_episodes)
        compressor(self.zarr_format)  # validates zarr_format
        if resume and overwrite:
            raise DatasetError(f"{self.path}: give resume or overwrite, not both")
        if self.chunk_frames <= 0:
            raise DatasetError(f"{self.path}: chunk_frames must be > 0, got {chunk_frames}")
        attrs = json_normalized(dict(attrs or {}))
        attrs.update(format=FORMAT_NAME, format_version=FORMAT_VERSION, toolkit_version=__version__)
        if self.path.exists():
            if resume:
                self._open_for_resume(attrs)
                return
            if not overwrite:
                raise DatasetError(
                    f"{self.path}: already exists; pass resume (continue after its last complete episode) "
                    "or overwrite (delete it and start again)"
                )
            if not is_zarr_store(self.path) and (not self.path.is_dir() or any(self.path.iterdir())):
                raise DatasetError(f"{self.path}: exists and is not a Zarr store; refusing to delete it")
            shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
        self._create(attrs)

    # -- setup -------------------------------------------------------------------------

    def _create(self, attrs: dict) -> None:
        self.root = zarr.open_group(str(self.path), mode="w", zarr_format=self.zarr_format)
        self.data = self.root.create_group(DATA_GROUP)
        meta = self.root.create_group("meta")
        self.ends = meta.create_array(
            "episode_ends", shape=(0,), chunks=(1000,), dtype="int64", fill_value=0,
            compressors=compressor(self.zarr_format),
        )
        self.arrays: dict[str, zarr.Array] = {}
        self.episode_names: list[str] = []
        self.num_frames = 0
        self.root.attrs.update({**attrs, "episode_names": [], "complete": False})

    def _open_for_resume(self, attrs: dict) -> None:
        if not is_zarr_store(self.path):
            raise DatasetError(f"{self.path}: cannot resume, not a Zarr store")
        self.root = zarr.open_group(str(self.path), mode="r+")
        stored_format = self.root.metadata.zarr_format
        if stored_format != self.zarr_format:
            raise DatasetError(
                f"{self.path}: cannot resume, the store is Zarr format {stored_format}, "
                f"zarr_format={self.zarr_format} was asked"
            )
        stored = dict(self.root.attrs)
        diffs = [
            f"{key}: store has {stored.get(key)!r}, this run has {attrs.get(key)!r}"
            for key in PROVENANCE_KEYS
            if (key in stored or key in attrs) and stored.get(key) != attrs.get(key)
        ]
        if diffs:
            raise DatasetError(
                f"{self.path}: cannot resume, provenance differs (use overwrite to start again): " + "; ".join(diffs)
            )
        if DATA_GROUP not in self.root or EPISODE_ENDS not in self.root:
            raise DatasetError(f"{self.path}: cannot resume, '{DATA_GROUP}' or '{EPISODE_ENDS}' is missing")
        self.data = self.root[DATA_GROUP]
        self.ends = self.root[EPISODE_ENDS]
        self.arrays = {name: arr for name, arr in self.data.arrays()}
        shortest = min((a.shape[0] for a in self.arrays.values()), default=0)
        ends = self.ends[:]
        count = committed_episodes(ends, shortest)
        names = list(stored.get("episode_names", []))
        if len(names) < count:
            raise DatasetError(
                f"{self.path}: cannot resume, episode_names lists {len(names)} episodes but "
                f"{EPISODE_ENDS} commits {count}"
            )
        self.episode_names = names[:count]
        self.num_frames = int(ends[count - 1]) if count else 0
        # Drop the interrupted episode: garbage frames and any uncommitted end. With no
        # committed episode the arrays (perhaps only some keys) are made again by the next write.
        if count == 0:
            for key in list(self.arrays):
                del self.data[key]
            self.arrays = {}
        for arr in self.arrays.values():
            if arr.shape[0] != self.num_frames:
                arr.resize((self.num_frames,) + arr.shape[1:])
        if self.ends.shape[0] != count:
            self.ends.resize((count,))
        self.root.attrs.update({**attrs, "episode_names": self.episode_names, "complete": False})

    # -- writing -----------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return len(self.episode_names)

    def write_episode(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        """Append one episode: ``arrays[key] (T, ...)`` for every ``data/`` key.

        The first episode of a new store fixes the keys, trailing shapes and
        dtypes; later episodes must match them (values are cast to the stored dtype).
        """
        self.write_episodes([(name, arrays)])

    def write_episodes(self, episodes: list[tuple[str, dict[str, np.ndarray]]]) -> None:
        """Append several episodes at once, as :meth:`write_episode` would one after another.

        Faster than one call per episode: each array gets one write spanning all the episodes, so a
        chunk that two episodes share is compressed once instead of written, read back and written
        again, and the arrays are written in parallel threads (the compressor releases the GIL). The
        commit protocol is the same, applied to the whole group: a run killed during the call keeps
        the episodes committed before it and none of the group.
        """
        checked, names = [], []
        for name, arrays in episodes:
            if name in self.episode_names or name in names:
                raise DatasetError(f"{self.path}: episode {name!r} is already in the store")
            arrays = {key: np.asarray(value) for key, value in arrays.items()}
            if not arrays:
                raise DatasetError(f"{self.path}: episode {name!r} has no arrays")
            lengths = {key: (value.shape[0] if value.ndim else None) for key, value in arrays.items()}
            num = next(iter(lengths.values()))
            if num is None or num == 0 or any(n != num for n in lengths.values()):
                raise DatasetError(f"{self.path}: episode {name!r}: arrays need one common length T > 0, got {lengths}")
            if self.arrays:
                self._check_keys(name, arrays)
            else:
                for key, value in arrays.items():
                    self.arrays[key] = self.data.create_array(
                        key, shape=(0,) + value.shape[1:], chunks=(self.chunk_frames,) + value.shape[1:],
                        dtype=value.dtype, fill_value=0, compressors=compressor(self.zarr_format),
                    )
            checked.append((num, arrays))
            names.append(name)
        if not checked:
            return
        start = self.num_frames
        ends = start + np.cumsum([num for num, _ in checked])
        stop = int(ends[-1])
        for arr in self.arrays.values():
            if arr.shape[0] < stop:
                arr.resize((max(stop, self._reserved[0]),) + arr.shape[1:])

        def write(item: tuple[str, zarr.Array]) -> None:
            key, arr = item
            parts = [arrays[key] for _, arrays in checked]
            value = parts[0] if len(parts) == 1 else np.concatenate(parts)
            arr[start:stop] = value.astype(arr.dtype, copy=False)

        if self._pool is None:
            self._pool = ThreadPoolExecutor(min(len(self.arrays), os.cpu_count() or 1), thread_name_prefix="fbi-writer")
        list(self._pool.map(write, self.arrays.items()))
        self.root.attrs["episode_names"] = self.episode_names + names
        first = self.num_episodes
        if self.ends.shape[0] < first + len(names):
            self.ends.resize((max(first + len(names), self._reserved[1]),))
        self.ends[first : first + len(names)] = ends  # commit point
        self.episode_names.extend(names)
        self.num_frames = stop

    def _check_keys(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        missing = sorted(set(self.arrays) - set(arrays))
        extra = sorted(set(arrays) - set(self.arrays))
        if missing or extra:
            raise DatasetError(f"{self.path}: episode {name!r}: missing keys {missing}, unexpected keys {extra}")
        for key, arr in self.arrays.items():
            value = arrays[key]
            if value.shape[1:] != arr.shape[1:]:
                raise DatasetError(
                    f"{self.path}: episode {name!r}: data/{key} has trailing shape {value.shape[1:]}, "
                    f"the store has {arr.shape[1:]}"
                )
            if not np.can_cast(value.dtype, arr.dtype, casting="same_kind"):
                raise DatasetError(
                    f"{self.path}: episode {name!r}: data/{key} is {value.dtype}, the store has {arr.dtype}"
                )

    def reserve(self, frames: int, episodes: int) -> None:
        """Size the arrays for ``frames`` more frames in ``episodes`` more episodes at their next growth,
        instead of one resize per array and episode (a metadata write each). The commit protocol is
        unchanged: until :meth:`finalize` trims them, frames past ``episode_ends[-1]`` and ends past
        the committed ones are the fill value, which readers skip."""
        self._reserved = (self.num_frames + int(frames), self.num_episodes + int(episodes))

    def finalize(self) -> None:
        """Trim what :meth:`reserve` left unused, then mark the store complete."""
        for arr in self.arrays.values():
            if arr.shape[0] != self.num_frames:
                arr.resize((self.num_frames,) + arr.shape[1:])
        if self.ends.shape[0] != self.num_episodes:
            self.ends.resize((self.num_episodes,))
        self.root.attrs["complete"] = True
        self.close()

    def close(self) -> None:
        """Stop the writer's threads (:meth:`finalize` does; call it when giving up on a store)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finalize()
        else:
            self.close()
