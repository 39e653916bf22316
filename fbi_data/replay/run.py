"""``replay()``: plan, open the store, run the episodes where the executor runs them, write them in groups
(on a thread of their own, overlapping the next batch)."""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from concurrent.futures.process import BrokenProcessPool

from fbi_data.dataset import DatasetWriter
from fbi_data.dataset.format import DatasetError
from fbi_data.replay.config import ReplayConfig, ReplayError
from fbi_data.replay.episode import EpisodeReplayer, replay_items
from fbi_data.replay.executors import (
    ExecutorUnavailable,
    WorkerLost,
    import_ray,
    make_executor,
)
from fbi_data.replay.plan import ReplayPlan, plan
from fbi_data.replay.reading import EpisodeReaders, ReaderLost, reader_count, replays_in_this_process
from fbi_data.replay.summary import ReplayProgress, ReplaySummary

#: groups of finished episodes waiting for the writer thread: the replay runs at most this many
#: groups ahead of the store (memory: about ``write_frames`` frames each)
WRITE_QUEUE_GROUPS = 2


class BackgroundWrites:
    """Finished episodes held until they reach ``write_frames`` frames, then written as one group by a
    thread of their own, so the store's compression and writes overlap the next batch's replay.

    The groups are written in order by that one thread through the writer's own commit protocol, so
    the store is what a write in the loop would make. At most :data:`WRITE_QUEUE_GROUPS` groups wait.
    A failed write stops the thread's writing (no later group is written after a missing one) and is
    raised again, the same exception, by the next :meth:`add` or by :meth:`close`."""

    def __init__(self, writer: DatasetWriter, write_frames: int):
        self.writer, self.write_frames = writer, write_frames
        self.pending: list[tuple[str, dict]] = []
        self.error: BaseException | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=WRITE_QUEUE_GROUPS)
        self._closed = False
        self._thread = threading.Thread(target=self._write_groups, name="fbi-store-writes")
        self._thread.start()

    def _write_groups(self) -> None:
        while (group := self._queue.get()) is not None:
            if self.error is None:  # after a failure the rest is dropped: the store keeps its committed prefix
                try:
                    self.writer.write_episodes(group)
                except BaseException as exc:  # noqa: BLE001 - handed to the replay's thread, which raises it
                    self.error = exc

    def _raise_error(self) -> None:
        if self.error is not None:
            raise self.error

    def add(self, name: str, arrays: dict) -> None:
        self._raise_error()
        self.pending.append((name, arrays))
        if sum(len(a["state"]) for _, a in self.pending) >= self.write_frames:
            self._submit()

    def _submit(self) -> None:
        group = list(self.pending)
        self.pending.clear()  # before the write: a failed write is not retried on the way out
        if group:
            self._queue.put(group)  # waits while WRITE_QUEUE_GROUPS groups wait: the replay keeps pace

    def close(self, flush: bool = True) -> None:
        """Write what is held (``flush``; not after a failed write), wait for the thread to finish every
        group, and raise a write's failure. Once closed, later calls only wait."""
        if not self._closed:
            self._closed = True
            if flush and self.error is None:
                self._submit()
            self._queue.put(None)
        self._thread.join()
        if flush:
            self._raise_error()


def open_store(cfg: ReplayConfig, p: ReplayPlan) -> DatasetWriter:
    """The store to write (new, resumed, appended to or overwritten); refuses one whose episodes are not
    this file's (resume) or whose settings are not this run's (append)."""
    attrs = p.attrs()
    if cfg.append:
        attrs = _append_attrs(cfg, attrs)
    try:
        writer = DatasetWriter(cfg.out, attrs, resume=cfg.resume or cfg.append, overwrite=cfg.overwrite,
                               zarr_format=cfg.zarr_format)
    except DatasetError as exc:
        raise ReplayError(str(exc)) from None
    done = writer.num_episodes
    if not cfg.append and done and list(writer.episode_names) != p.episode_names[:done]:
        writer.close()
        raise ReplayError(f"{cfg.out}: its episodes do not match the first {done} of {cfg.traj}; use --overwrite")
    return writer


def _append_attrs(cfg: ReplayConfig, attrs: dict) -> dict:
    """The attributes of a store that ``cfg.traj`` is appended to: its own source (the writer's
    provenance check then compares every setting that shapes the data), this file in ``appended``."""
    from fbi_data.dataset import open_dataset

    if not cfg.out.exists():
        raise ReplayError(f"{cfg.out}: no store to append to (replay the first file without --append)")
    try:
        stored = dict(open_dataset(cfg.out).attrs)
    except (DatasetError, ValueError) as exc:
        raise ReplayError(f"{cfg.out}: cannot append: {exc}") from None
    source = {"file": attrs["source_file"], "sha256": attrs["source_sha256"]}
    appended = [s for s in stored.get("appended", []) if s["sha256"] != source["sha256"]] + [source]
    return {**attrs, "source_file": stored.get("source_file"), "source_sha256": stored.get("source_sha256"),
            "appended": appended}


def episodes_to_do(cfg: ReplayConfig, p: ReplayPlan, writer: DatasetWriter) -> list[tuple[int, str]]:
    """(index in the file, name) of the episodes this run replays: those after the store's last complete one
    (new store, resume), or the file's episodes the store lacks (append; their names must be new to it)."""
    if not cfg.append:
        return list(enumerate(p.episode_names))[writer.num_episodes:]
    have = set(writer.episode_names)
    todo = [(i, n) for i, n in enumerate(p.episode_names) if n not in have]
    done = len(p.episode_names) - len(todo)
    if done and [n for _, n in todo] != p.episode_names[done:]:  # a cut-off append has written a prefix
        writer.close()
        raise ReplayError(f"{cfg.out}: holds some episodes of {cfg.traj} but not its first {done}: "
                          "episode names must be new to the store (rename them in the file)")
    return todo


def replay(cfg: ReplayConfig) -> ReplaySummary:
    """Replay ``cfg.traj`` into ``cfg.out``; see :mod:`fbi_data.replay` for the stages."""
    t0 = time.perf_counter()
    readers = reader_count(cfg)
    reading = EpisodeReaders(cfg.traj, readers) if readers else None  # validation and reads off this process
    try:
        return _replay(cfg, t0, reading)
    except BrokenProcessPool:  # a reader died while it validated the file
        raise ReplayError(f"{cfg.traj}: a reader process died (killed or out of memory); rerun, or --readers 0") from None
    finally:
        if reading is not None:
            reading.close()


def _replay(cfg: ReplayConfig, t0: float, reading: EpisodeReaders | None) -> ReplaySummary:
    p = plan(cfg, None if reading is None else reading.pool)  # 1. the whole input validated
    if cfg.executor == "ray":  # before the store is made
        try:
            import_ray()
        except ModuleNotFoundError as exc:
            raise ReplayError(str(exc)) from None
    writer = open_store(cfg, p)
    done = writer.num_episodes
    if done and "goal_pose" not in writer.arrays:  # a store begun before goals were written keeps its keys
        p.goal_pose = False
    todo = episodes_to_do(cfg, p, writer)
    batches = p.batches(todo)  # consecutive episodes, up to cfg.frames_per_batch frames each
    progress = ReplayProgress(p, len(todo), t0, enabled=cfg.progress)
    writes = BackgroundWrites(writer, cfg.write_frames)
    try:
        try:
            executor = make_executor(cfg.executor, EpisodeReplayer, replay_items, p, workers=cfg.workers,
                                     items=len(batches), ray_address=cfg.ray_address, device=cfg.device)
        except ExecutorUnavailable as exc:  # Ray not reached, or without the resources a task asks for
            raise ReplayError(f"{cfg.out}: {exc}") from None
        try:
            ahead = reading is not None and replays_in_this_process(cfg)  # workers read their own episodes
            items = reading.read_ahead(batches) if ahead else batches
            for batch in executor.map(items):  # 2-7. each batch's stages (fbi_data.replay.episode)
                for _, name, arrays in batch:
                    progress.add(arrays)
                    writes.add(name, arrays)
        except (WorkerLost, ReaderLost) as exc:
            raise ReplayError(
                f"{cfg.out}: {exc} after {progress.frames} frames; the complete episodes are kept: rerun with --resume"
                + (" (or fewer --workers)" if cfg.executor == "process" else "")) from None
        finally:
            executor.close()
        writes.close()  # the last groups written; a failed write raised here
        writer.finalize()
    except BaseException:
        # the episodes finished before the failure are complete: keep them for --resume; the
        # failure itself is what the caller needs to see, not a second one from this write
        with contextlib.suppress(Exception):
            writes.close()
        raise
    finally:
        writes.close(flush=False)  # the writer thread done before the store's lock is released
        writer.close()
        progress.close()
    return progress.summary(cfg.out, len(todo), done, cfg.workers)
