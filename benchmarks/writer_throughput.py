"""Store writes alone: frames of the default array set through ``DatasetWriter``, frames/s and MB/s.

A frame of the default set is 38,268 bytes: a 1,024-point cloud with segment ids and flow, 456 keypoints
with binary and continuous contact, 24 link contacts, 148 sensor taxels, a 256-point goal cloud, state,
action and object pose. The frames come from ``--store`` (a replayed store, e.g. the one
``benchmarks/train_step.py`` makes from ``examples/shadow_cube.h5``), tiled to ``--frames``, or else are
made up (smooth motion plus noise, 5 % contact) with about the compressibility of replayed frames.
They are written in groups of ``--group`` frames (replay's ``write_frames``) of 100-frame episodes.

Rows, measured in the same run, all writing a format-2 store to ``--dir``:
  * ``writer`` with each codec of ``--codecs`` and each thread count of ``--threads`` (the default codec
    is the format's, :func:`fbi_data.dataset.format.compressor`); ``+crc32c`` puts a CRC32C checksum
    filter on every array (``--crc32c``), ``chunks N`` writes chunks of N frames (``--chunks``);
  * ``writer @ REV``: the writer as it was at ``--peer-rev`` (zarr's own array writes, one thread per array),
    loaded from git, with the same codec;
  * ``zarr arrays``: plain ``zarr`` writes of each group (``array[a:b] = value``), one thread;
  * ``Blosc encode``: the codec alone over the same chunks in memory, one thread: the ceiling of one core.

"frames per CPU s" is frames over the process's CPU time (all threads): on a shared machine it moves far less
than the wall-clock rate, and a quiet machine's wall-clock rate is at most it times the cores.

    python benchmarks/writer_throughput.py                       # 10,000 made-up frames, zstd1 / zstd3 / lz4
    python benchmarks/writer_throughput.py --store /tmp/work/shadow_cube.zarr --frames 20000 --repeats 3
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numcodecs
import numpy as np
import zarr

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from fbi_data.dataset import DatasetWriter  # noqa: E402
from fbi_data.dataset.format import compressor  # noqa: E402
from fbi_data.dataset.writer import ARRAY_CONFIG  # noqa: E402

EPISODE = 100  #: frames per episode
CODECS = {"zstd1": ("zstd", 1), "zstd3": ("zstd", 3), "lz4": ("lz4", 5)}


def made_up_episode(rng: np.random.Generator, T: int = EPISODE) -> dict[str, np.ndarray]:
    """One episode ``(T, ...)`` of the default array set (1,024 points, 456 keypoints, 148 taxels)."""
    t = np.linspace(0.0, 1.0, T, dtype=np.float32)[:, None, None]
    cloud = rng.uniform(-0.1, 0.1, (1, 1024, 3)).astype(np.float32) + 0.02 * t
    cloud = cloud + rng.normal(0, 1e-3, (T, 1024, 3)).astype(np.float32)
    force = np.where(rng.random((T, 456)) < 0.05, rng.exponential(1.0, (T, 456)), 0.0).astype(np.float32)
    goal = np.broadcast_to(rng.uniform(-0.05, 0.05, (1, 256, 3)).astype(np.float32), (T, 256, 3))
    return {
        "point_cloud": cloud,
        "point_segment": rng.integers(-1, 25, (T, 1024)).astype(np.int16),
        "point_flow": np.diff(cloud, axis=0, append=cloud[-1:]),
        "keypoints": (rng.uniform(-0.1, 0.1, (1, 456, 3)) + 0.01 * np.sin(6 * t)).astype(np.float32),
        "tactile": (force > 0).astype(np.uint8),
        "tactile_force": force,
        "tactile_link": (rng.random((T, 24)) < 0.1).astype(np.uint8),
        "sensor": rng.exponential(0.1, (T, 148)).astype(np.float32),
        "state": rng.normal(0, 1, (T, 24)).astype(np.float32),
        "action": rng.normal(0, 1, (T, 20)).astype(np.float32),
        "goal_point_cloud": np.ascontiguousarray(goal),
        "object_pose": rng.normal(0, 1, (T, 7)).astype(np.float32),
    }


def source_episodes(store: Path | None, count: int) -> list[dict[str, np.ndarray]]:
    """``count`` distinct-object episodes of ``EPISODE`` frames: cut from ``store``, or made up."""
    if store is None:
        rng = np.random.default_rng(0)
        return [made_up_episode(rng) for _ in range(count)]
    data = zarr.open_group(str(store), mode="r")["data"]
    arrays = {key: arr[:] for key, arr in data.arrays()}
    frames = len(arrays["state"]) // EPISODE * EPISODE
    return [{k: v[i:i + EPISODE] for k, v in arrays.items()} for i in range(0, frames, EPISODE)][:count]


def groups_of(episodes: list[dict], frames: int, group: int) -> list[list[tuple[str, dict]]]:
    """The episodes tiled to ``frames`` frames, named, in groups of ``group`` frames."""
    named = [(f"ep{i}", episodes[i % len(episodes)]) for i in range(frames // EPISODE)]
    per = max(group // EPISODE, 1)
    return [named[i:i + per] for i in range(0, len(named), per)]


def blosc(codec: str) -> numcodecs.Blosc:
    cname, level = CODECS[codec]
    return numcodecs.Blosc(cname=cname, clevel=level, shuffle=numcodecs.Blosc.SHUFFLE)


def create_arrays(writer, sample: dict[str, np.ndarray], codec, filters, chunk: int) -> None:
    """Make the writer's data arrays with ``codec`` and ``filters`` before its first write."""
    for key, value in sample.items():
        writer.arrays[key] = writer.data.create_array(
            key, shape=(0,) + value.shape[1:], chunks=(chunk,) + value.shape[1:], dtype=value.dtype,
            fill_value=0, compressors=codec, filters=filters, config=ARRAY_CONFIG)


def time_writer(cls, out: Path, groups, codec, threads: int | None, crc: bool = False, chunk: int = 100) -> float:
    """Seconds to write ``groups`` with writer class ``cls`` (its store made, its lock taken and released)."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    kwargs = {} if threads is None else {"threads": threads}
    with cls(out, {"hand": "benchmark"}, chunk_frames=chunk, **kwargs) as writer:
        create_arrays(writer, groups[0][0][1], codec, [numcodecs.CRC32C()] if crc else None, chunk)
        for group in groups:
            writer.write_episodes(group)
    return time.perf_counter() - t0


def time_zarr(out: Path, groups, codec) -> float:
    """Seconds of plain zarr writes: one array per key, each group appended with ``array[a:b] = value``."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    data = zarr.open_group(str(out), mode="w", zarr_format=2).create_group("data")
    arrays, start = {}, 0
    for group in groups:
        stop = start + sum(len(e["state"]) for _, e in group)
        for key in group[0][1]:
            value = np.concatenate([e[key] for _, e in group])
            if key not in arrays:
                arrays[key] = data.create_array(key, shape=(0,) + value.shape[1:], chunks=(EPISODE,) + value.shape[1:],
                                                dtype=value.dtype, fill_value=0, compressors=codec)
            arrays[key].resize((stop,) + value.shape[1:])
            arrays[key][start:stop] = value
        start = stop
    return time.perf_counter() - t0


def time_encode(groups, codec) -> float:
    """Seconds to encode every 100-frame chunk of ``groups`` with ``codec`` in memory, one thread."""
    numcodecs.blosc.use_threads = False  # Blosc's own threads off, as in the writer's threads
    t0 = time.perf_counter()
    for group in groups:
        for key in group[0][1]:
            value = np.concatenate([e[key] for _, e in group])
            for i in range(0, len(value), EPISODE):
                codec.encode(value[i:i + EPISODE])
    return time.perf_counter() - t0


def writer_at(rev: str):
    """``DatasetWriter`` of ``fbi_data/dataset/writer.py`` at git revision ``rev`` (None without git)."""
    try:
        text = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:fbi_data/dataset/writer.py"],
                              capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / f"writer_{rev}.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location(f"writer_{rev}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.DatasetWriter


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--group", type=int, default=1000, help="frames per write_episodes call (replay's write_frames)")
    p.add_argument("--store", type=Path, help="take the frames from this store (default: made up)")
    p.add_argument("--codecs", nargs="+", default=["zstd1", "zstd3", "lz4"], choices=sorted(CODECS))
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="writer thread counts")
    p.add_argument("--chunks", type=int, nargs="*", default=[500], help="larger chunk sizes (frames) to try")
    p.add_argument("--crc32c", action="store_true", default=True)
    p.add_argument("--no-crc32c", dest="crc32c", action="store_false")
    p.add_argument("--peer-rev", default="79db959")
    p.add_argument("--repeats", type=int, default=2, help="best of this many runs per row")
    p.add_argument("--dir", type=Path, help="where the stores go (default: a temporary directory)")
    args = p.parse_args(argv)
    groups = groups_of(source_episodes(args.store, 10), args.frames, args.group)
    frames = sum(len(e["state"]) for g in groups for _, e in g)
    frame_bytes = sum(v.nbytes for v in groups[0][0][1].values()) / EPISODE
    work = args.dir or Path(tempfile.mkdtemp(prefix="writer_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    out = work / "store.zarr"
    old = writer_at(args.peer_rev)
    default = compressor(2)
    rows = []  # (name, codec, threads, seconds)

    def best(fn, *a, **k) -> tuple[float, float]:
        """(wall s, process CPU s) of the fastest of ``--repeats`` runs."""
        runs = []
        for _ in range(args.repeats):
            c0 = time.process_time()
            wall = fn(*a, **k)
            runs.append((wall, time.process_time() - c0))
        return min(runs)

    cores = os.cpu_count()
    time_writer(DatasetWriter, out, groups, default, None)  # untimed: the first run pays the fresh memory's page faults
    rows.append(("writer (format default)", f"{default.cname}{default.clevel}", cores,
                 best(time_writer, DatasetWriter, out, groups, default, None)))
    for name in args.codecs:
        codec = blosc(name)
        for n in args.threads:
            rows.append(("writer", name, n, best(time_writer, DatasetWriter, out, groups, codec, n)))
        if args.crc32c:
            rows.append(("writer +crc32c", name, cores, best(time_writer, DatasetWriter, out, groups, codec, None, crc=True)))
        for c in args.chunks:
            rows.append((f"writer, chunks {c}", name, cores, best(time_writer, DatasetWriter, out, groups, codec, None, chunk=c)))
        if old is not None:
            rows.append((f"writer @ {args.peer_rev}", name, min(12, cores), best(time_writer, old, out, groups, codec, None)))
        rows.append(("zarr arrays", name, 1, best(time_zarr, out, groups, codec)))
        rows.append(("Blosc encode (memory)", name, 1, best(time_encode, groups, codec)))
    if args.dir is None:
        shutil.rmtree(work, ignore_errors=True)

    src = args.store or "made-up frames"
    print(f"{frames} frames of {frame_bytes:,.0f} bytes ({src}), groups of {args.group}, {os.cpu_count()} cores, "
          f"zarr {zarr.__version__}, numcodecs {numcodecs.__version__}, best of {args.repeats}")
    print("| what | codec | threads | frames/s | MB/s | frames per CPU s | vs writer @ rev |")
    print("|---|---|---:|---:|---:|---:|---:|")
    peers = {codec: s for name, codec, _, (s, _) in rows if name.startswith("writer @")}
    for name, codec, n, (s, cpu) in rows:
        ratio = f"{peers[codec] / s:.2f}x" if codec in peers else ""
        print(f"| {name} | {codec} | {n} | {frames / s:,.0f} | {frames * frame_bytes / s / 1e6:,.0f} | "
              f"{frames / cpu:,.0f} | {ratio} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
