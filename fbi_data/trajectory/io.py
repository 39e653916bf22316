"""Reader and writer of ``fbi-rl`` HDF5 files (the only HDF5 code in the toolkit)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import h5py
import numpy as np

from fbi_data.trajectory.format import (
    ARRAY_FIELDS,
    FORMAT_NAME,
    FORMAT_VERSION,
    Episode,
    TrajectoryHeader,
)


class TrajectoryFormatError(ValueError):
    """A trajectory file that cannot be read; the message names file, episode and field."""


def _attr_str(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


class TrajectoryReader:
    """Streaming reader: opens the file once, loads one episode at a time.

    Use as a context manager; ``episode_names`` are in replay (sorted) order.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise TrajectoryFormatError(f"{self.path}: file not found")
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise TrajectoryFormatError(f"{self.path}: not an HDF5 file ({exc})") from None
        attrs = self._h5.attrs
        for key in ("format", "format_version", "hand", "control_hz", "joint_names"):
            if key not in attrs:
                raise TrajectoryFormatError(f"{self.path}: root attribute '{key}' is missing")
        if _attr_str(attrs["format"]) != FORMAT_NAME:
            raise TrajectoryFormatError(
                f"{self.path}: root attribute 'format' is {_attr_str(attrs['format'])!r}, expected {FORMAT_NAME!r}"
            )
        if int(attrs["format_version"]) != FORMAT_VERSION:
            raise TrajectoryFormatError(
                f"{self.path}: root attribute 'format_version' is {int(attrs['format_version'])}, "
                f"this reader supports {FORMAT_VERSION}"
            )
        self.header = TrajectoryHeader(
            hand=_attr_str(attrs["hand"]),
            control_hz=float(attrs["control_hz"]),
            joint_names=[_attr_str(n) for n in np.atleast_1d(attrs["joint_names"])],
            model_xml=_attr_str(attrs["model_xml"]) if "model_xml" in attrs else None,
        )
        if "data" not in self._h5 or not isinstance(self._h5["data"], h5py.Group):
            raise TrajectoryFormatError(f"{self.path}: group '/data' is missing")
        self.episode_names = sorted(self._h5["data"].keys())

    def __enter__(self) -> TrajectoryReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._h5.close()

    def __len__(self) -> int:
        return len(self.episode_names)

    def raw_group(self, name: str) -> h5py.Group:
        """The HDF5 group of an episode (for the validator)."""
        return self._h5["data"][name]

    def episode_object(self, name: str) -> tuple[str, float]:
        """An episode's ``(object, object_scale)`` without reading its arrays."""
        attrs = self._h5["data"][name].attrs
        if "object" not in attrs:
            raise TrajectoryFormatError(f"{self.path}: episode '{name}': attribute 'object' is missing")
        return _attr_str(attrs["object"]), float(attrs.get("object_scale", 1.0))

    def episode_num_frames(self, name: str) -> int:
        """An episode's frame count (the length of its ``hand_qpos``) without reading its arrays."""
        g = self._h5["data"][name]
        if "hand_qpos" not in g:
            raise TrajectoryFormatError(f"{self.path}: episode '{name}': field 'hand_qpos' is missing")
        return int(g["hand_qpos"].shape[0])

    def load_episode(self, name: str) -> Episode:
        """Read one episode fully into memory (arrays as float64 / bool)."""
        where = f"{self.path}: episode '{name}'"
        try:
            g = self._h5["data"][name]
        except KeyError:
            raise TrajectoryFormatError(f"{where}: no such episode") from None
        # members and attributes listed once (each h5py lookup costs about as much as a small read)
        present = set(g)
        attrs = {k: g.attrs[k] for k in g.attrs}
        if "object" not in attrs:
            raise TrajectoryFormatError(f"{where}: attribute 'object' is missing")
        arrays = {}
        for req in ("hand_qpos", "object_pose"):
            if req not in present:
                raise TrajectoryFormatError(f"{where}: field '{req}' is missing")
            arrays[req] = np.asarray(g[req][()], dtype=np.float64)
        for attr, dset in ARRAY_FIELDS.items():
            if dset in present:
                data = g[dset][()]
                arrays[attr] = np.asarray(data, dtype=bool if attr == "step_success" else np.float64)
        success = bool(attrs["success"]) if "success" in attrs else None
        known = {"object", "object_scale", "success"}
        return Episode(
            name=name,
            object=_attr_str(attrs["object"]),
            object_scale=float(attrs.get("object_scale", 1.0)),
            success=success,
            extra_attrs={k: v for k, v in attrs.items() if k not in known},
            **arrays,
        )

    def episodes(self):
        """Iterate over episodes in replay order, one in memory at a time."""
        for name in self.episode_names:
            yield self.load_episode(name)


#: this process's open files for :func:`load_episodes`, by (path, size, mtime): a reader process keeps its file
#: open from one task to the next
_OPEN_READERS: dict[tuple[str, int, int], TrajectoryReader] = {}


def load_episodes(path: str, items: list[tuple[int, str]]) -> list[tuple[int, Episode]]:
    """``[(index, episode)]`` of ``items = [(index, name)]`` in the file at ``path``: a reader process's task
    (``fbi_data.replay.reading``); the file stays open in this process for the next."""
    st = Path(path).stat()
    key = (path, st.st_size, st.st_mtime_ns)
    if key not in _OPEN_READERS:
        for old in _OPEN_READERS.values():  # a file rewritten since is another file
            old.close()
        _OPEN_READERS.clear()
        _OPEN_READERS[key] = TrajectoryReader(path)
    reader = _OPEN_READERS[key]
    return [(index, reader.load_episode(name)) for index, name in items]


class TrajectoryWriter:
    """Streaming writer: header at open, then one ``write_episode`` per episode."""

    def __init__(self, path: str | Path, header: TrajectoryHeader, compression: str | None = "gzip"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._h5 = h5py.File(self.path, "w")
        self._compression = compression
        a = self._h5.attrs
        a["format"] = FORMAT_NAME
        a["format_version"] = FORMAT_VERSION
        a["hand"] = header.hand
        a["control_hz"] = float(header.control_hz)
        a["joint_names"] = np.array(header.joint_names, dtype=h5py.string_dtype())
        if header.model_xml is not None:
            a["model_xml"] = header.model_xml
        self._data = self._h5.create_group("data")

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._h5.close()

    def write_episode(self, ep: Episode) -> None:
        g = self._data.create_group(ep.name)
        g.attrs["object"] = ep.object
        g.attrs["object_scale"] = float(ep.object_scale)
        if ep.success is not None:
            g.attrs["success"] = bool(ep.success)
        for k, v in ep.extra_attrs.items():
            g.attrs[k] = v
        opts = {"compression": self._compression} if self._compression else {}
        g.create_dataset("hand_qpos", data=np.asarray(ep.hand_qpos, dtype=np.float64), **opts)
        g.create_dataset("object_pose", data=np.asarray(ep.object_pose, dtype=np.float64), **opts)
        for attr, dset in ARRAY_FIELDS.items():
            value = getattr(ep, attr)
            if value is not None:
                dtype = bool if attr == "step_success" else np.float64
                g.create_dataset(dset, data=np.asarray(value, dtype=dtype), **opts)


def write_trajectory(path: str | Path, header: TrajectoryHeader, episodes) -> Path:
    """Write a whole file from a header and an iterable of episodes."""
    with TrajectoryWriter(path, header) as w:
        for ep in episodes:
            w.write_episode(ep)
    return Path(path)


def read_trajectory(path: str | Path) -> tuple[TrajectoryHeader, list[Episode]]:
    """Read a whole file into memory (small files and tests; replay streams instead)."""
    with TrajectoryReader(path) as r:
        return r.header, list(r.episodes())


def file_sha256(path: str | Path) -> str:
    """Content hash of a file, recorded as provenance in datasets."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
