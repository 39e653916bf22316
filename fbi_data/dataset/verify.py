"""``fbi-data verify``: read every chunk of a store and check it against docs/dataset-format.md.

Checks: the store opens as ``fbi-dataset``; ``meta/episode_ends`` is int64, positive and strictly
increasing, matches ``episode_names`` and the arrays' lengths; every ``data/`` array has its
documented dtype and a trailing shape consistent with the others (``point_flow`` like
``point_cloud``, ``tactile`` like ``keypoints``, ...) and with the provenance attributes
(``keypoint_link``, ``link_names``, ``num_points``, ``segment_names``); every chunk of the committed
frames is on disk and decodes; every float is finite; binary arrays hold 0 or 1. In a store of format
version 3 every array carries a checksum of each chunk's stored bytes, so a changed byte anywhere in a
chunk file fails its read; stores of versions 1-2 carry none, and the report says so.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fbi_data.dataset.format import (
    CHECKSUM_VERSION,
    DATA_GROUP,
    EPISODE_ENDS,
    PROVENANCE_KEYS,
    DatasetError,
    has_checksum,
)
from fbi_data.dataset.reader import DatasetReader, missing_chunks

#: documented dtype and trailing shape of each array; letters name sizes that must agree across arrays
ARRAY_SPEC = {
    "point_cloud": ("float32", ("Np", 3)),
    "point_flow": ("float32", ("Np", 3)),
    "point_segment": ("int16", ("Np",)),
    "keypoints": ("float32", ("K", 3)),
    "tactile": ("uint8", ("K",)),
    "tactile_force": ("float32", ("K",)),
    "tactile_link": ("uint8", ("L",)),
    "sensor": ("float32", ("S",)),
    "state": ("float32", ("J",)),
    "action": ("float32", ("A",)),
    "goal_point_cloud": ("float32", ("Ng", 3)),
    "object_pose": ("float32", (7,)),
    "goal_pose": ("float32", (7,)),
}
BINARY = ("tactile", "tactile_link")
#: the largest magnitude an array may hold and still be a hand on a table (m, or rad for ``state``); a
#: trajectory of 1e30 m is refused by validate, and a store holding one is damaged or hostile
PLAUSIBLE_MAGNITUDE = {key: 100.0 for key in
                       ("point_cloud", "point_flow", "keypoints", "goal_point_cloud", "object_pose", "goal_pose", "state")}


@dataclass
class VerifyReport:
    path: Path
    problems: list[str] = field(default_factory=list)
    episodes: int = 0
    frames: int = 0
    chunks_read: int = 0
    #: the store's format version when it predates chunk checksums (1 or 2), else None
    unchecksummed_version: int | None = None

    @property
    def ok(self) -> bool:
        return not self.problems

    def format(self) -> str:
        if self.ok:
            note = "" if self.unchecksummed_version is None else (
                f" (format version {self.unchecksummed_version}: its chunks carry no checksum, so a changed byte "
                "inside a chunk that still decodes is not detected; replay it again for checksums)")
            return (f"{self.path}: ok, {self.episodes} episodes, {self.frames} frames, {self.chunks_read} chunks "
                    f"read{note}")
        return "\n".join(f"{self.path}: {p}" for p in self.problems)


def verify_store(path: str | Path, progress: bool = False) -> VerifyReport:
    """Every problem of the store ``path``, one line each naming the array and chunk."""
    report = VerifyReport(Path(path))
    try:
        ds = DatasetReader(path)
    except DatasetError as exc:
        report.problems.append(str(exc).removeprefix(f"{path}: "))
        return report
    except Exception as exc:  # noqa: BLE001 - unreadable metadata is a finding, not a crash
        report.problems.append(f"cannot be opened: {type(exc).__name__}: {exc}")
        return report
    report.episodes, report.frames = ds.num_episodes, ds.num_frames
    problems = report.problems
    problems += ds.cheap_problems(chunks=False)  # chunks: read below, one line each
    if not ds.complete:
        problems.append("incomplete: a replay was interrupted (or is running); finish it with "
                        "fbi-data replay --resume (same --traj and --out)")
    _check_attrs(ds, problems)
    if ds.root[EPISODE_ENDS].dtype != np.int64:
        problems.append(f"{EPISODE_ENDS}: dtype {ds.root[EPISODE_ENDS].dtype}, expected int64")
    sizes: dict[str, tuple[int, str]] = {}  # size letter -> (value, the array that fixed it)
    for key in ds.keys:
        arr = ds.array(key)
        spec = ARRAY_SPEC.get(key)
        if spec is None:
            continue
        dtype, trailing = spec
        if str(arr.dtype) != dtype:
            problems.append(f"{DATA_GROUP}/{key}: dtype {arr.dtype}, expected {dtype}")
        if len(arr.shape) - 1 != len(trailing):
            problems.append(f"{DATA_GROUP}/{key}: shape {arr.shape}, expected (T, {', '.join(map(str, trailing))})")
            continue
        for size, want in zip(arr.shape[1:], trailing):
            if isinstance(want, int):
                if size != want:
                    problems.append(f"{DATA_GROUP}/{key}: shape {arr.shape}, expected trailing {trailing}")
            elif want in sizes and sizes[want][0] != size:
                problems.append(f"{DATA_GROUP}/{key}: {want} = {size}, but {DATA_GROUP}/{sizes[want][1]} has "
                                f"{want} = {sizes[want][0]}")
            else:
                sizes.setdefault(want, (size, key))
    _check_sizes_against_attrs(ds.attrs, sizes, problems)
    _check_checksums(ds, report)
    _read_chunks(ds, report, progress)
    _check_clouds(ds, problems)
    return report


def _check_checksums(ds: DatasetReader, report: VerifyReport) -> None:
    """Stores of version 3 on: every array's last codec is a checksum (a store rewritten without one would
    pass for checked); older stores: noted in the report."""
    version = ds.attrs.get("format_version")
    if not isinstance(version, int) or version < CHECKSUM_VERSION:
        report.unchecksummed_version = version
        return
    for name, arr in [(f"{DATA_GROUP}/{key}", ds.array(key)) for key in ds.keys] + [(EPISODE_ENDS, ds.root[EPISODE_ENDS])]:
        if not has_checksum(arr):
            report.problems.append(f"{name}: its codecs end without a chunk checksum (crc32 / crc32c), which format "
                                   f"version {version} requires")


#: below this fraction of frames whose cloud has a point on the object, a store's clouds miss the object
MIN_OBJECT_SEEN = 0.95


def _check_clouds(ds: DatasetReader, problems: list[str]) -> None:
    """Empty point clouds (all zeros: the camera saw nothing in the crop) and clouds without the object
    (segment 0) in more than ``1 - MIN_OBJECT_SEEN`` of the frames: the camera looked elsewhere."""
    if not {"point_cloud", "point_segment"} <= set(ds.keys) or ds.num_frames == 0:
        return
    cloud, segment = ds.array("point_cloud"), ds.array("point_segment")
    step = cloud.chunks[0]
    empty, unseen, first = 0, 0, None
    for lo in range(0, ds.num_frames, step):
        pts, seg = np.asarray(cloud[lo : lo + step]), np.asarray(segment[lo : lo + step])
        blank = ~np.any(pts != 0, axis=(1, 2))
        missing = blank | ~np.any(seg == 0, axis=1)
        empty += int(blank.sum())
        unseen += int(missing.sum())
        if first is None and missing.any():
            first = lo + int(np.argmax(missing))
    fix = "aim the camera at the hand (fbi-data replay --camera, or leave its position out to let replay aim it)"
    if empty:
        problems.append(f"{DATA_GROUP}/point_cloud: {empty} of {ds.num_frames} frames are empty (all zeros; first at "
                        f"{_frame_name(ds, first)}): {fix}")
    if unseen > (1 - MIN_OBJECT_SEEN) * ds.num_frames:
        problems.append(f"{DATA_GROUP}/point_segment: the object (segment 0) is in no point of {unseen} of "
                        f"{ds.num_frames} frames (first at {_frame_name(ds, first)}): {fix}")


def _frame_name(ds: DatasetReader, frame: int) -> str:
    """``episode 'name' frame f`` of a global frame index."""
    ends = np.asarray(ds.episode_ends)
    e = int(np.searchsorted(ends, frame, side="right"))
    start = int(ends[e - 1]) if e else 0
    name = ds.episode_names[e] if e < len(ds.episode_names) else str(e)
    return f"episode {name!r} frame {frame - start}"


def _check_attrs(ds: DatasetReader, problems: list[str]) -> None:
    a = ds.attrs
    missing = [k for k in PROVENANCE_KEYS if k not in a]
    if missing:
        problems.append(f"root attributes missing: {', '.join(missing)}")
    names = a.get("episode_names")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        problems.append("root attribute 'episode_names': not a list of names")
    elif len(set(names)) != len(names):
        problems.append("root attribute 'episode_names': names repeat")
    if not isinstance(a.get("complete"), bool):
        problems.append(f"root attribute 'complete': {a.get('complete')!r}, expected true or false")


def _check_sizes_against_attrs(a: dict, sizes: dict, problems: list[str]) -> None:
    checks = [("K", "keypoint_link", len(a["keypoint_link"]) if isinstance(a.get("keypoint_link"), list) else None),
              ("L", "link_names", len(a["link_names"]) if isinstance(a.get("link_names"), list) else None),
              ("Np", "num_points", a.get("num_points"))]
    for letter, attr, value in checks:
        if letter in sizes and value is not None and sizes[letter][0] != value:
            problems.append(f"{DATA_GROUP}/{sizes[letter][1]}: {letter} = {sizes[letter][0]}, root attribute "
                            f"'{attr}' says {value}")


def _truncated_blosc(store: Path, arr, i: int) -> str | None:
    """How a Blosc chunk file of time index ``i`` is shorter than its header says (Blosc itself may
    decode a cut-off chunk into garbage without an error), or None."""
    grid = [range(-(-s // c)) for s, c in zip(arr.shape[1:], arr.chunks[1:])]
    for rest in itertools.product(*grid):
        file = store / arr.path / arr.metadata.encode_chunk_key((i, *rest))
        with open(file, "rb") as f:
            head = f.read(16)
        size = file.stat().st_size
        if len(head) < 16:
            return f"{size} bytes, shorter than a Blosc header"
        compressed = int.from_bytes(head[12:16], "little")  # Blosc 1 header: cbytes at bytes 12-15
        if compressed != size:
            return f"{size} bytes on disk, its Blosc header says {compressed}"
    return None


def _read_chunks(ds: DatasetReader, report: VerifyReport, progress: bool) -> None:
    frames = ds.num_frames
    segments = len(ds.attrs.get("segment_names") or []) or None
    jobs = [(key, i) for key in ds.keys for i in range(-(-frames // ds.array(key).chunks[0]))]
    check_present = ds.attrs.get("format_version") != 1  # version 1 did not store all-zero chunks
    lost = {key: set(missing_chunks(ds.path, ds.array(key), frames)) if check_present else set() for key in ds.keys}
    for key, i in tqdm(jobs, desc="verify", unit="chunk", disable=not progress):
        arr = ds.array(key)
        lo, hi = i * arr.chunks[0], min((i + 1) * arr.chunks[0], frames)
        where = f"{DATA_GROUP}/{key} chunk {i} (frames {lo}-{hi - 1})"
        if i in lost[key]:
            report.problems.append(f"{where}: missing (it reads as zeros)")
            continue
        checked = has_checksum(arr)  # the checksum covers every byte: a cut-off chunk fails it too
        short = None if checked else _truncated_blosc(ds.path, arr, i)
        if short:
            report.problems.append(f"{where}: truncated ({short})")
            continue
        try:
            values = np.asarray(arr[lo:hi])
        except Exception as exc:  # noqa: BLE001 - a damaged chunk raises whatever its codec raises
            what = "checksum mismatch, its bytes changed on disk" if "checksum" in str(exc) else "cannot be decoded"
            report.problems.append(f"{where}: {what} ({type(exc).__name__}: {exc})")
            continue
        report.chunks_read += 1
        if values.dtype.kind == "f":
            bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
            if bad.any():
                report.problems.append(f"{where}: non-finite value at frame {lo + int(np.argmax(bad))} "
                                       f"({int(bad.sum())} frames of the chunk)")
            else:
                _check_magnitude(key, values, lo, where, report)
        elif key in BINARY and values.size and values.max() > 1:
            report.problems.append(f"{where}: value {int(values.max())}, expected 0 or 1")
        elif key == "point_segment" and segments and values.size and (values.min() < -1 or values.max() >= segments):
            report.problems.append(f"{where}: segment {int(values.max())} outside -1..{segments - 1} "
                                   "(root attribute 'segment_names')")


def _check_magnitude(key: str, values: np.ndarray, lo: int, where: str, report: VerifyReport) -> None:
    """A problem line when ``values`` (frames ``lo``...) exceed :data:`PLAUSIBLE_MAGNITUDE` for ``key``."""
    bound = PLAUSIBLE_MAGNITUDE.get(key)
    if bound is None or not values.size:
        return
    big = np.abs(values.reshape(len(values), -1)).max(axis=1) > bound
    if big.any():
        i = int(np.argmax(big))
        report.problems.append(f"{where}: value {float(np.abs(values[i]).max()):.3g} at frame {lo + i} is beyond the "
                               f"plausible +-{bound:g} ({int(big.sum())} frames of the chunk)")
