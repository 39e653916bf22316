"""Reading ahead of a replay that runs in this process: the input validated, and the episodes of the next
batches read, by processes of their own (``ReplayConfig.readers``).

A replay in one process (the CUDA path) is bound by its main thread, and h5py holds the GIL while it
reads: a thread would not overlap the reads with the stages, a process does (docs/replay.md, "Reading
ahead"). The episodes come back in their batches' order, each what :meth:`TrajectoryReader.load_episode`
gives; the validation's report is the one made without readers.
"""

from __future__ import annotations

import collections
import multiprocessing as mp
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import h5py

from fbi_data.replay.config import ReplayConfig
from fbi_data.trajectory import Episode
from fbi_data.trajectory.io import load_episodes

#: reader processes of a replay in this process when ``ReplayConfig.readers`` is None (at most the cores
#: but one): 4 read episodes faster than the CUDA path replays them (docs/benchmarks.md)
DEFAULT_READERS = 4
#: a file with fewer episodes is read inline by default: the readers' start (about 0.3 s) would cost more
READ_AHEAD_MIN_EPISODES = 32
#: batches in flight per reader
BATCHES_AHEAD_PER_READER = 2


class ReaderLost(RuntimeError):
    """A reader process died (killed, out of memory)."""


def replays_in_this_process(cfg: ReplayConfig) -> bool:
    """Whether the batches run in this process, which then reads their episodes (workers read their own)."""
    return cfg.executor == "process" and cfg.workers == 1


def reader_count(cfg: ReplayConfig) -> int:
    """The reader processes of this replay: ``cfg.readers``, else :data:`DEFAULT_READERS` (at most the cores
    but one) for a replay in this process of a file of at least :data:`READ_AHEAD_MIN_EPISODES` episodes,
    else 0 (a replay in worker processes has each worker read its own episodes)."""
    if cfg.readers is not None:
        return cfg.readers
    if not replays_in_this_process(cfg) or _episode_count(cfg.traj) < READ_AHEAD_MIN_EPISODES:
        return 0
    return min(DEFAULT_READERS, max(0, (os.cpu_count() or 1) - 1))


def _episode_count(path: Path) -> int:
    """Episodes under ``/data`` of an fbi-rl file, 0 for one that is not (its validation says why)."""
    try:
        with h5py.File(path, "r") as h5:
            return len(h5["data"]) if isinstance(h5.get("data"), h5py.Group) else 0
    except (OSError, ValueError):
        return 0


class EpisodeReaders:
    """``readers`` spawned processes reading the trajectory file at ``traj``: :attr:`pool` (an ``Executor``)
    checks its episodes for :func:`fbi_data.trajectory.validate_file`, :meth:`read_ahead` loads the batches."""

    def __init__(self, traj: Path, readers: int):
        if readers < 1:
            raise ValueError(f"EpisodeReaders: readers must be >= 1, got {readers}")
        self.traj, self.readers = str(traj), readers
        self.pool = ProcessPoolExecutor(readers, mp_context=mp.get_context("spawn"))
        for _ in range(readers):  # each start now (a pool starts one process per task it cannot place), so
            self.pool.submit(os.getpid)  # the readers start while this process checks the device and the hand

    def read_ahead(self, batches: Sequence[list[tuple[int, str]]]) -> Iterator[list[tuple[int, Episode]]]:
        """Each batch ``[(index, name)]`` as ``[(index, episode)]``, in order, up to
        :data:`BATCHES_AHEAD_PER_READER` per reader read before the caller asks."""
        todo = iter(batches)
        pending: collections.deque = collections.deque()
        try:
            for batch in todo:
                pending.append(self.pool.submit(load_episodes, self.traj, batch))
                if len(pending) >= BATCHES_AHEAD_PER_READER * self.readers:
                    break
            while pending:
                episodes = pending.popleft().result()
                batch = next(todo, None)
                if batch is not None:
                    pending.append(self.pool.submit(load_episodes, self.traj, batch))
                yield episodes
        except BrokenProcessPool:
            raise ReaderLost(f"{self.traj}: a reader process died (killed or out of memory)") from None

    def close(self) -> None:
        """Stop the readers; no queued read starts after this."""
        self.pool.shutdown(cancel_futures=True)
