"""Reader of ``fbi-dataset`` Zarr stores (format 2 or 3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from fbi_data.dataset.format import DATA_GROUP, EPISODE_ENDS, FORMAT_NAME, FORMAT_VERSION, DatasetError
from fbi_data.dataset.writer import committed_episodes, is_zarr_store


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
        if self.attrs.get("format_version") != FORMAT_VERSION:
            raise DatasetError(
                f"{self.path}: root attribute 'format_version' is {self.attrs.get('format_version')!r}, "
                f"this reader supports {FORMAT_VERSION}"
            )
        if DATA_GROUP not in self.root or EPISODE_ENDS not in self.root:
            raise DatasetError(f"{self.path}: '{DATA_GROUP}' or '{EPISODE_ENDS}' is missing")
        self.zarr_format = self.root.metadata.zarr_format
        self._arrays = {name: arr for name, arr in self.root[DATA_GROUP].arrays()}
        self.keys = sorted(self._arrays)
        ends = np.asarray(self.root[EPISODE_ENDS][:], dtype=np.int64)
        shortest = min((a.shape[0] for a in self._arrays.values()), default=0)
        self.episode_ends = ends[: committed_episodes(ends, shortest)]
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
