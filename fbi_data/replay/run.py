"""``replay()``: plan, open the store, run the episodes where the executor runs them, write them in groups."""

from __future__ import annotations

import contextlib
import time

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
from fbi_data.replay.summary import ReplayProgress, ReplaySummary


class GroupedWrites:
    """Finished episodes held until they reach ``write_frames`` frames, then written in one group."""

    def __init__(self, writer: DatasetWriter, write_frames: int):
        self.writer, self.write_frames = writer, write_frames
        self.pending: list[tuple[str, dict]] = []

    def add(self, name: str, arrays: dict) -> None:
        self.pending.append((name, arrays))
        if sum(len(a["state"]) for _, a in self.pending) >= self.write_frames:
            self.flush()

    def flush(self) -> None:
        group = list(self.pending)
        self.pending.clear()  # before the write: a failed write is not retried on the way out
        if group:
            self.writer.write_episodes(group)


def open_store(cfg: ReplayConfig, p: ReplayPlan) -> DatasetWriter:
    """The store to write (new, resumed or overwritten); refuses one whose episodes are not this file's."""
    try:
        writer = DatasetWriter(cfg.out, p.attrs(), resume=cfg.resume, overwrite=cfg.overwrite, zarr_format=cfg.zarr_format)
    except DatasetError as exc:
        raise ReplayError(str(exc)) from None
    done = writer.num_episodes
    if done and list(writer.episode_names) != p.episode_names[:done]:
        writer.close()
        raise ReplayError(f"{cfg.out}: its episodes do not match the first {done} of {cfg.traj}; use --overwrite")
    return writer


def replay(cfg: ReplayConfig) -> ReplaySummary:
    """Replay ``cfg.traj`` into ``cfg.out``; see :mod:`fbi_data.replay` for the stages."""
    t0 = time.perf_counter()
    p = plan(cfg)  # 1. the whole input validated
    if cfg.executor == "ray":  # before the store is made
        try:
            import_ray()
        except ModuleNotFoundError as exc:
            raise ReplayError(str(exc)) from None
    writer = open_store(cfg, p)
    done = writer.num_episodes
    todo = list(enumerate(p.episode_names))[done:]
    batches = p.batches(todo)  # consecutive episodes, up to cfg.frames_per_batch frames each
    progress = ReplayProgress(p, len(todo), t0, enabled=cfg.progress)
    writes = GroupedWrites(writer, cfg.write_frames)
    try:
        try:
            executor = make_executor(cfg.executor, EpisodeReplayer, replay_items, p, workers=cfg.workers,
                                     items=len(batches), ray_address=cfg.ray_address, device=cfg.device)
        except ExecutorUnavailable as exc:  # Ray not reached, or without the resources a task asks for
            raise ReplayError(f"{cfg.out}: {exc}") from None
        try:
            for batch in executor.map(batches):  # 2-7. each batch's stages (fbi_data.replay.episode)
                for _, name, arrays in batch:
                    progress.add(arrays)
                    writes.add(name, arrays)
        except WorkerLost as exc:
            raise ReplayError(
                f"{cfg.out}: {exc} after {progress.frames} frames; the complete episodes are kept: rerun with --resume"
                + (" (or fewer --workers)" if cfg.executor == "process" else "")) from None
        finally:
            executor.close()
        writes.flush()
        writer.finalize()
    except BaseException:
        # the episodes finished before the failure are complete: keep them for --resume; the
        # failure itself is what the caller needs to see, not a second one from this write
        with contextlib.suppress(Exception):
            writes.flush()
        raise
    finally:
        writer.close()
        progress.close()
    return progress.summary(cfg.out, len(todo), done, cfg.workers)
