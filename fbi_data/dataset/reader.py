"""Reader of ``fbi-dataset`` Zarr stores (format 2 or 3)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import zarr

from fbi_data.dataset.format import (
    DATA_GROUP,
    EPISODE_ENDS,
    FORMAT_NAME,
    READABLE_VERSIONS,
    DatasetError,
)
from fbi_data.dataset.writer import committed_episodes, is_zarr_store


def missing_chunks(store: Path, arr: zarr.Array, frames: int) -> list[int]:
    """Indices along time of the chunks of ``arr`` covering its first ``frames`` frames that are not
    on disk (format 2 stores every chunk, so a missing one was lost; format 1 skipped all-zero ones)."""
    grid = [range(-(-s // c)) for s, c in zip(arr.shape[1:], arr.chunks[1:])]
    missing = []
    for i in range(-(-min(frames, arr.shape[0]) // arr.chunks[0])):
        keys = (arr.metadata.encode_chunk_key((i, *rest)) for rest in itertools.product(*grid))
        if not all((store / arr.path / key).is_file() for key in keys):
            missing.append(i)
    return missing


class DatasetReader:
    """Read access to a store; only committed episodes are visible.

    attrs: root attributes (dict). keys: the ``data/`` array names.
    episode_ends: (E,) int64 exclusive ends; frames beyond ``episode_ends[-1]``
    (left by a killed run) are hidden from every accessor.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not is_zarr_store(self.path):
            raise DatasetError(f"{self.path}: not a Zarr store")
        self.root = zarr.open_group(str(self.path), mode="r")
        self.attrs = dict(self.root.attrs)
        if self.attrs.get("format") != FORMAT_NAME:
            raise DatasetError(
                f"{self.path}: root attribute 'format' is {self.attrs.get('format')!r}, expected {FORMAT_NAME!r}"
            )
        if self.attrs.get("format_version") not in READABLE_VERSIONS:
            raise DatasetError(
                f"{self.path}: root attribute 'format_version' is {self.attrs.get('format_version')!r}, "
                f"this reader supports {', '.join(map(str, READABLE_VERSIONS))}"
            )
        if DATA_GROUP not in self.root or EPISODE_ENDS not in self.root:
            raise DatasetError(f"{self.path}: '{DATA_GROUP}' or '{EPISODE_ENDS}' is missing")
        self.zarr_format = self.root.metadata.zarr_format
        self._arrays = {name: arr for name, arr in self.root[DATA_GROUP].arrays()}
        self.keys = sorted(self._arrays)
        try:
            self.raw_episode_ends = np.asarray(self.root[EPISODE_ENDS][:], dtype=np.int64)  # as stored
        except Exception as exc:  # noqa: BLE001 - a damaged chunk raises whatever its codec raises
            raise DatasetError(f"{self.path}: {EPISODE_ENDS} cannot be read ({type(exc).__name__}: {exc}); the store "
                               f"is damaged: run fbi-data verify {self.path}") from None
        shortest = min((a.shape[0] for a in self._arrays.values()), default=0)
        self.episode_ends = self.raw_episode_ends[: committed_episodes(self.raw_episode_ends, shortest)]
        self.episode_names = list(self.attrs.get("episode_names", []))[: len(self.episode_ends)]

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def complete(self) -> bool:
        return bool(self.attrs.get("complete", False))

    def cheap_problems(self, chunks: bool = True) -> list[str]:
        """What a look at the metadata and chunk listing finds wrong, without reading any chunk (``fbi-data
        verify`` reads them all): ends that are not the committed prefix, arrays shorter than the ends
        (or, in a complete store, longer), episode names that do not match, chunks missing on disk."""
        raw, names = self.raw_episode_ends, list(self.attrs.get("episode_names", []))
        lengths = {key: arr.shape[0] for key, arr in self._arrays.items()}
        steps = np.diff(raw, prepend=0)
        problems = []
        if (steps <= 0).any():
            i = int(np.argmax(steps <= 0))
            # format 1 reserved ends it had not written yet: zeros after a kill, not damage
            legacy_tail = self.attrs.get("format_version") == 1 and not self.complete and not raw[i:].any()
            if not legacy_tail:
                problems.append(f"{EPISODE_ENDS}[{i}] = {raw[i]} does not increase")
            raw = raw[:i]
        last = int(raw[-1]) if len(raw) else 0
        if lengths and max(lengths.values()) < last:
            i = int(np.argmax(raw > max(lengths.values())))
            longest = max(lengths.values())
            problems.append(f"{EPISODE_ENDS}[{i}] = {raw[i]} is beyond the {longest} frames of the arrays")
        else:
            for key, n in lengths.items():
                if n < last or (self.complete and n > last):
                    problems.append(f"{DATA_GROUP}/{key}: {n} frames, {EPISODE_ENDS} ends at {last}")
        if len(names) < len(raw) or (self.complete and len(names) != len(raw)):
            problems.append(f"root attribute 'episode_names' lists {len(names)} episodes, {EPISODE_ENDS} {len(raw)}")
        if chunks and self.attrs.get("format_version") != 1:
            for key, arr in self._arrays.items():
                lost = missing_chunks(self.path, arr, self.num_frames)
                if lost:
                    problems.append(f"{DATA_GROUP}/{key}: chunk {lost[0]} is missing"
                                    + (f" (and {len(lost) - 1} more)" if len(lost) > 1 else ""))
        return problems

    def episode_slice(self, index: int) -> slice:
        """Global frame slice of episode ``index`` (negative indices count from the end)."""
        if not -self.num_episodes <= index < self.num_episodes:
            raise IndexError(f"{self.path}: episode {index} out of range ({self.num_episodes} episodes)")
        index %= self.num_episodes
        start = int(self.episode_ends[index - 1]) if index else 0
        return slice(start, int(self.episode_ends[index]))

    def array(self, key: str) -> zarr.Array:
        """The raw ``data/<key>`` Zarr array (may hold garbage beyond ``num_frames``)."""
        if key not in self._arrays:
            raise KeyError(f"{self.path}: no array data/{key}; keys are {self.keys}")
        return self._arrays[key]

    def get(self, key: str, episode: int | None = None) -> np.ndarray:
        """``data/<key>`` for one episode, or for all committed frames when ``episode`` is None."""
        span = slice(0, self.num_frames) if episode is None else self.episode_slice(episode)
        return self.array(key)[span]

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """Every array of episode ``index``, as numpy."""
        span = self.episode_slice(index)
        return {key: self._arrays[key][span] for key in self.keys}

    def summary(self) -> dict:
        """Counts, completion, per-key shape/dtype/chunks and episode length statistics."""
        lengths = np.diff(self.episode_ends, prepend=0)
        return {
            "path": str(self.path),
            "format": self.attrs["format"],
            "format_version": self.attrs["format_version"],
            "zarr_format": self.zarr_format,
            "complete": self.complete,
            "episodes": self.num_episodes,
            "frames": self.num_frames,
            "episode_length": {
                "min": int(lengths.min()) if len(lengths) else 0,
                "mean": float(lengths.mean()) if len(lengths) else 0.0,
                "max": int(lengths.max()) if len(lengths) else 0,
            },
            "arrays": {
                key: {
                    "shape": [self.num_frames, *self._arrays[key].shape[1:]],
                    "dtype": str(self._arrays[key].dtype),
                    "chunks": list(self._arrays[key].chunks),
                }
                for key in self.keys
            },
        }


def open_dataset(path: str | Path) -> DatasetReader:
    """Open an ``fbi-dataset`` store for reading."""
    return DatasetReader(path)
