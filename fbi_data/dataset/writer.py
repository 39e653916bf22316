"""Streaming writer of ``fbi-dataset`` Zarr stores, an episode or a group of episodes at a time, resumable.

One writer at a time: the writer holds the store's lock (:mod:`fbi_data.dataset.lock`) from its
creation to :meth:`DatasetWriter.close`; a second writer is refused with a line naming the holder.

Commit protocol of a group (:meth:`DatasetWriter.write_episodes`, the one call a driver needs):

1. every ``data/*`` array is grown to the group's last frame and the group's frames written;
2. the ``episode_names`` attribute gets the new names;
3. the new ends are written into ``meta/episode_ends``'s chunk beyond its current length, then its
   length is grown: that one metadata file write (atomic: temporary file + rename) is the commit point.

So a reader of a store killed at any moment, even one that knows nothing of this toolkit, sees
``episode_ends`` strictly increasing and listing only committed episodes, and every array at
least as long as ``episode_ends[-1]`` (longer only by the frames of a group killed in step 1).
``episode_names[:len(episode_ends)]`` names the committed episodes. Resuming truncates the rest.
"""

from __future__ import annotations

import asyncio
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import zarr
from zarr.core.array import AsyncArray
from zarr.core.sync import sync

from fbi_data import __version__
from fbi_data.dataset.format import (
    CHUNK_FRAMES,
    DATA_GROUP,
    EPISODE_ENDS,
    FORMAT_NAME,
    FORMAT_VERSION,
    READABLE_VERSIONS,
    DatasetError,
    chunk_codecs,
    compressor,
    json_normalized,
    resume_differences,
)
from fbi_data.dataset.lock import LOCK_NAME, StoreLock
from fbi_data.dataset.ownership import foreign_paths

#: entries of a store's root directory that the writer makes (all it deletes on overwrite)
STORE_ENTRIES = frozenset({".zgroup", ".zattrs", ".zmetadata", "zarr.json", DATA_GROUP, "meta", LOCK_NAME})
#: a store whose creation stopped before it wrote its attributes holds only these
_BARE_GROUP = frozenset({".zgroup", ".zattrs", "zarr.json", LOCK_NAME})
#: every chunk is stored, also one that holds only the fill value, so that a missing chunk is damage
ARRAY_CONFIG = {"write_empty_chunks": True}
#: the writer's threads at most: more than a few take the GIL from the replay that feeds them (on a 16-core
#: H200 host a replay wrote 2,900 frames/s with 16 threads, 3,330 with 4; docs/benchmarks.md)
WRITER_THREADS = 4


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


def root_format(path: Path) -> object:
    """The root attribute ``format`` of the Zarr group at ``path`` (None when it has none)."""
    try:
        return zarr.open_group(str(path), mode="r").attrs.get("format")
    except Exception:  # noqa: BLE001 - unreadable metadata: not a store this toolkit can vouch for
        return None


async def _gathered(coroutines: list) -> None:
    await asyncio.gather(*coroutines)


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class DatasetWriter:
    """Writes a store episode by episode; memory does not grow with the episode count.

    path: the store directory. attrs: root attributes (provenance, see
    docs/dataset-format.md); ``format``, ``format_version``, ``toolkit_version``,
    ``episode_names`` and ``complete`` are managed here.
    resume: continue an existing store after its last complete episode (its
    provenance must match ``attrs``); a missing store is created.
    overwrite: delete an existing store of this toolkit and start again (anything else is refused).
    Without either, an existing store is refused. ``zarr_format``: 2 (default,
    readable by zarr 2.x) or 3. ``threads``: that encode and write the chunks (default: one per core, at
    most :data:`WRITER_THREADS`).
    The writer holds the store's lock until ``close()`` (``finalize()``
    closes; or use ``with``: a clean exit finalises, an exception leaves ``complete = False``).
    """

    def __init__(self, path: str | Path, attrs: dict | None = None, *, resume: bool = False,
                 overwrite: bool = False, zarr_format: int = 2, chunk_frames: int = CHUNK_FRAMES,
                 threads: int | None = None):
        self.path = Path(path)
        self.zarr_format = int(zarr_format)
        self.chunk_frames = int(chunk_frames)
        self.threads = threads or min(os.cpu_count() or 1, WRITER_THREADS)
        self._pool: ThreadPoolExecutor | None = None  # encodes and writes the chunks in parallel (write_episodes)
        self._tails: dict[str, tuple[int, np.ndarray] | None] = {}  # key: (first frame, frames) of a partial last chunk
        self._lock = StoreLock(self.path)
        compressor(self.zarr_format)  # validates zarr_format
        if resume and overwrite:
            raise DatasetError(f"{self.path}: give resume or overwrite, not both")
        if self.chunk_frames <= 0:
            raise DatasetError(f"{self.path}: chunk_frames must be > 0, got {chunk_frames}")
        attrs = json_normalized(dict(attrs or {}))
        attrs.update(format=FORMAT_NAME, format_version=FORMAT_VERSION, toolkit_version=__version__)
        self._existing(resume, overwrite)  # refuses what it must before anything is written
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock.acquire()
        try:  # what the previous holder left, seen under the lock
            if self._existing(resume, overwrite) and resume:
                self._open_for_resume(attrs)
            else:
                self._clear()
                self._create(attrs)
        except BaseException:
            self._lock.release()
            raise

    # -- setup -------------------------------------------------------------------------

    def _existing(self, resume: bool, overwrite: bool) -> bool:
        """Whether ``path`` holds a store of this toolkit; raises for what must not be touched."""
        p = self.path
        if p.is_symlink() and not p.exists():
            raise DatasetError(f"{p}: is a symbolic link to {os.readlink(p)}, which does not exist; remove the link "
                               "or give another path")
        if not p.exists():
            return False
        if not p.is_dir():
            raise DatasetError(f"{p}: exists and is not a directory (not an {FORMAT_NAME} store); refusing to touch it")
        entries = sorted(e.name for e in p.iterdir())
        if not is_zarr_store(p):
            if set(entries) <= {LOCK_NAME}:  # empty, or a store whose creation was cut off before its metadata
                return False
            listed = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
            raise DatasetError(f"{p}: exists and is not an {FORMAT_NAME} store (it holds {listed}); "
                               "refusing to write into or delete it")
        fmt = root_format(p)
        if fmt != FORMAT_NAME and LOCK_NAME in entries and set(entries) <= _BARE_GROUP:
            return False  # a writer's creation of it, cut off before the attributes: nothing in it
        if fmt != FORMAT_NAME:
            raise DatasetError(f"{p}: is a Zarr store not written by this toolkit (root attribute 'format' is "
                               f"{_short(fmt)}, expected {FORMAT_NAME!r}); refusing to resume into or delete it")
        if not resume and not overwrite:
            raise DatasetError(f"{p}: already exists; rerun with --resume (continue after its last complete "
                               "episode) or --overwrite (delete it and start again)")
        foreign = [e for e in entries if e not in STORE_ENTRIES] or foreign_paths(p)
        if overwrite and foreign:
            raise DatasetError(f"{p}: holds files this toolkit did not write ({', '.join(foreign[:5])}); "
                               "refusing to delete it")
        return True

    def _clear(self) -> None:
        """Delete the store's own entries (never the lock this writer holds, nor anything else)."""
        for name in sorted(STORE_ENTRIES - {LOCK_NAME}):
            entry = self.path / name
            if entry.is_dir():
                shutil.rmtree(entry)
            elif entry.exists():
                entry.unlink()

    def _create(self, attrs: dict) -> None:
        # mode "a" creates the group beside the lock file; "w" would delete the lock file. The attributes
        # come first, so that a store cut off during its creation is still recognisably this toolkit's
        self.root = zarr.open_group(str(self.path), mode="a", zarr_format=self.zarr_format)
        self._set_root_attributes({**attrs, "episode_names": [], "complete": False})
        self.data = self.root.create_group(DATA_GROUP)
        meta = self.root.create_group("meta")
        self.ends = meta.create_array(
            "episode_ends", shape=(0,), chunks=(1000,), dtype="int64", fill_value=0,
            **chunk_codecs(self.zarr_format), config=ARRAY_CONFIG,
        )
        self.arrays: dict[str, zarr.Array] = {}
        self.episode_names: list[str] = []
        self.num_frames = 0

    def _open_for_resume(self, attrs: dict) -> None:
        self.root = zarr.open_group(str(self.path), mode="r+")
        stored_format = self.root.metadata.zarr_format
        if stored_format != self.zarr_format:
            raise DatasetError(
                f"{self.path}: cannot resume, the store is Zarr format {stored_format}, "
                f"zarr_format={self.zarr_format} was asked"
            )
        stored = dict(self.root.attrs)
        if DATA_GROUP not in self.root or EPISODE_ENDS not in self.root:
            if "episode_names" in stored and not stored["episode_names"]:  # cut off while being created
                self._clear()
                self._create(attrs)
                return
            raise DatasetError(f"{self.path}: cannot resume, '{DATA_GROUP}' or '{EPISODE_ENDS}' is missing")
        if stored.get("format_version") != FORMAT_VERSION and stored.get("format_version") in READABLE_VERSIONS:
            raise DatasetError(
                f"{self.path}: cannot resume, it is format version {stored.get('format_version')} and this toolkit "
                f"writes version {FORMAT_VERSION}; --overwrite to replay it again"
            )
        diffs = [f"{key}: store has {_short(old)}, this run has {_short(new)}"
                 for key, old, new in resume_differences(stored, attrs)]
        if diffs:
            raise DatasetError(
                f"{self.path}: cannot resume, provenance differs (--overwrite to start again): " + "; ".join(diffs)
            )
        self.data = self.root[DATA_GROUP]
        self.ends = self.root[EPISODE_ENDS].with_config(ARRAY_CONFIG)
        self.arrays = {name: arr.with_config(ARRAY_CONFIG) for name, arr in self.data.arrays()}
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
        self._set_root_attributes({**attrs, "episode_names": self.episode_names, "complete": False})

    def _set_root_attributes(self, values: dict) -> None:
        """Set the root attributes ``values`` in one metadata write, as compact JSON. The root's JSON holds
        the replay's provenance (the layout: about 180 kB indented) and is written again at every commit:
        ``attrs.update`` would write it once per key, and zarr's indented JSON goes through Python's
        pure-Python encoder, which holds the GIL the replay's main thread needs (docs/benchmarks.md)."""
        with zarr.config.set({"json_indent": None}):
            self.root.update_attributes(values)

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
        again, and the chunks are encoded and written in parallel threads (see :meth:`_write_frames`). The
        commit protocol is the same, applied to the whole group: a run killed during the call keeps
        the episodes committed before it and none of the group.
        """
        if not self._lock.held:
            raise DatasetError(f"{self.path}: this writer is closed; open a new one with resume")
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
                        dtype=value.dtype, fill_value=0, **chunk_codecs(self.zarr_format),
                        config=ARRAY_CONFIG,
                    )
            checked.append((num, arrays))
            names.append(name)
        if not checked:
            return
        start = self.num_frames
        ends = start + np.cumsum([num for num, _ in checked])
        stop = int(ends[-1])
        sync(_gathered([arr.async_array.resize((stop,) + arr.shape[1:])  # one round trip to zarr's event loop
                        for arr in self.arrays.values() if arr.shape[0] < stop]))
        self._write_frames([arrays for _, arrays in checked], start, stop)
        self._set_root_attributes({"episode_names": self.episode_names + names})
        self._commit_ends(ends)
        self.episode_names.extend(names)
        self.num_frames = stop

    def _write_frames(self, groups: list[dict[str, np.ndarray]], start: int, stop: int) -> None:
        """Write frames ``start:stop`` of every data array: the episodes ``groups`` laid end to end.

        Format 2: each chunk is encoded here with the array's own filters and compressor (what zarr
        would write, byte for byte) and written as one file (temporary file + rename: a chunk that
        already holds committed frames is never half written). The frames of a chunk that an earlier
        group began are kept from that write (:attr:`_tails`), so nothing is read back. The chunks of
        all arrays are spread over the writer's threads (the codecs release the GIL); zarr's own
        path costs about 4x this in per-chunk overhead. Format 3 goes through zarr."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="fbi-writer")
        values = {}
        for key, arr in self.arrays.items():
            parts = [arrays[key] for arrays in groups]
            value = parts[0] if len(parts) == 1 else np.concatenate(parts)
            values[key] = value.astype(arr.dtype, copy=False)
        if self.zarr_format != 2:
            def write(key: str) -> None:
                self.arrays[key][start:stop] = values[key]
            list(self._pool.map(write, values))
            return
        cf = self.chunk_frames
        first = start // cf
        tasks = []
        for key, value in values.items():
            if start > first * cf:  # the first chunk holds frames of an earlier group
                value = np.concatenate([self._tail(key, first * cf, start), value])
            tasks += [(key, first + i // cf, value[i:i + cf]) for i in range(0, len(value), cf)]
            end = len(value) % cf
            self._tails[key] = (stop - end, value[len(value) - end:].copy()) if end else None
        tasks.sort(key=lambda t: -t[2].nbytes)  # largest first: the threads finish together
        list(self._pool.map(self._put_chunk, tasks))

    def _tail(self, key: str, begin: int, end: int) -> np.ndarray:
        """Frames ``begin:end`` of ``data/key`` (a partial last chunk): kept from the last write, else read."""
        kept = self._tails.get(key)
        if kept is not None and kept[0] == begin and len(kept[1]) == end - begin:
            return kept[1]
        return self.arrays[key][begin:end]

    def _put_chunk(self, task: tuple[str, int, np.ndarray]) -> None:
        """Encode chunk ``index`` of ``data/key`` from ``frames`` (padded with the fill value to a whole
        chunk, as zarr stores an edge chunk) and write it."""
        key, index, frames = task
        meta = self.arrays[key].metadata
        if len(frames) < self.chunk_frames:
            whole = np.full((self.chunk_frames,) + frames.shape[1:], meta.fill_value, dtype=frames.dtype)
            whole[: len(frames)] = frames
            frames = whole
        data = np.ascontiguousarray(frames)
        for codec in meta.filters or ():
            data = codec.encode(data)
        if meta.compressor is not None:
            data = meta.compressor.encode(data)
        path = self.path / DATA_GROUP / key / meta.encode_chunk_key((index,) + (0,) * (frames.ndim - 1))
        if meta.dimension_separator == "/":
            path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_bytes(memoryview(data))
        tmp.replace(path)

    def _commit_ends(self, ends: np.ndarray) -> None:
        """Append ``ends`` to ``meta/episode_ends`` so that no reader ever sees an unwritten entry: the
        values go into the chunk(s) past the current length first, through a view of the array that
        is longer in memory only; then the length grows, one atomic metadata write (the commit point)."""
        first, stop = self.ends.shape[0], self.ends.shape[0] + len(ends)
        grown = self.ends._async_array  # the public API writes only within the stored shape
        staged = zarr.Array(AsyncArray(grown.metadata.update_shape((stop,)), grown.store_path, grown.config))
        staged[first:stop] = ends
        self.ends.resize((stop,))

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

    def finalize(self) -> None:
        """Mark the store complete and release it (every committed group is already on disk)."""
        self._set_root_attributes({"complete": True})
        self.close()

    def close(self) -> None:
        """Stop the writer's threads and release the store's lock (:meth:`finalize` does; call it when
        giving up on a store: what was committed stays, for a later resume)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self._lock.release()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finalize()
        else:
            self.close()
