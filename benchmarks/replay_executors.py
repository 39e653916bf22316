"""Replay throughput per executor: Ray tasks against the local process pool, same file, same run.

Rows (frames/s of the whole ``replay()`` call: plan, worker start, episodes, store writes):
  * ``--executor process`` with N workers: the reference (ratio 1.00);
  * ``--executor process`` with 1 worker (this process), for scale;
  * ``--executor ray`` on a local Ray of N CPUs started by the call (``ray.init`` and its workers' start
    inside the timing: what a one-off run on a fresh cluster pays);
  * ``--executor ray`` again on the Ray left running (workers up, modules imported: a long-lived cluster).

and Ray's cost per task alone (a task returning one episode's arrays, no replay, round trip), and the
driver's store writes alone (the ceiling of any executor: one driver writes every frame).

    python benchmarks/replay_executors.py [--episodes 20] [--steps 100] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from replay_throughput import machine  # noqa: E402


def _episode_arrays(store: Path) -> dict[str, np.ndarray]:
    from fbi_data.dataset import open_dataset

    return open_dataset(store).episode(0)


def _echo(arrays):
    return arrays


def writer_ceiling(store: Path, out: Path, group_frames: int = 1000) -> float:
    """Frames/s of the driver's store writes alone (``DatasetWriter.write_episodes`` in groups of
    ``group_frames``, as replay writes them) for the episodes of ``store``: the ceiling of any executor,
    since one driver writes every frame."""
    from fbi_data.dataset import DatasetWriter, open_dataset

    ds = open_dataset(store)
    episodes = [(f"e{i}", ds.episode(i)) for i in range(ds.num_episodes)]
    t0 = time.perf_counter()
    with DatasetWriter(out, dict(ds.attrs), overwrite=True) as w:
        group, frames = [], 0
        for name, arrays in episodes:
            group.append((name, arrays))
            frames += len(arrays["state"])
            if frames >= group_frames:
                w.write_episodes(group)
                group, frames = [], 0
        w.write_episodes(group)
    return ds.num_frames / (time.perf_counter() - t0)


def task_overhead(arrays: dict, tasks: int) -> float:
    """Seconds per task of Ray tasks (one CPU each) that return ``arrays``, all in flight at once."""
    import ray

    echo = ray.remote(num_cpus=1)(_echo)
    ref = ray.put(arrays)
    ray.get([echo.remote(ref) for _ in range(4)])  # workers up
    t0 = time.perf_counter()
    ray.get([echo.remote(ref) for _ in range(tasks)])
    return (time.perf_counter() - t0) / tasks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2, help="pool processes, and the local Ray's CPUs")
    ap.add_argument("--repeats", type=int, default=2, help="best of this many runs per row (default 2)")
    args = ap.parse_args()
    import logging

    import ray

    from fbi_data.replay import ReplayConfig, replay
    from fbi_data.sim.rollout import RolloutConfig, rollout

    tmp = Path(tempfile.mkdtemp(prefix="fbi-bench-exec-"))
    traj = tmp / "bench.h5"
    rollout(RolloutConfig(object="cube", episodes=args.episodes, steps=args.steps, seed=0), traj, progress=False)
    warm = tmp / "warm.h5"  # kernels compiled and cached once, outside the timings
    rollout(RolloutConfig(object="cube", episodes=1, steps=args.steps, seed=1), warm, progress=False)
    replay(ReplayConfig(traj=warm, out=tmp / "warm.zarr", progress=False))

    def timed(**kw) -> float:
        t0 = time.perf_counter()
        replay(ReplayConfig(traj=traj, out=tmp / "out.zarr", overwrite=True, progress=False, **kw))
        return time.perf_counter() - t0

    n = args.workers
    frames = args.episodes * args.steps
    load = os.getloadavg()[0]
    runs: dict[str, list[float]] = {}  # row -> seconds of each repeat
    for _ in range(args.repeats):  # rows interleaved, so that a load change on a shared machine hits them all
        for name, kw in ((f"process pool, {n} workers", {"workers": n}), ("process, 1 worker (in this process)", {})):
            runs.setdefault(name, []).append(timed(**kw))
        t0 = time.perf_counter()
        ray.init(num_cpus=n, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
        started = time.perf_counter() - t0
        runs.setdefault(f"Ray, {n} CPUs, fresh cluster (+ray.init)", []).append(started + timed(executor="ray"))
        runs.setdefault(f"Ray, {n} CPUs, warm cluster", []).append(timed(executor="ray"))
        arrays = _episode_arrays(tmp / "out.zarr")
        per_task = task_overhead(arrays, 200)
        ray.shutdown()
    mb = sum(a.nbytes for a in arrays.values()) / 1e6
    writes = writer_ceiling(tmp / "out.zarr", tmp / "rewrite.zarr")
    rows = [(name, frames / min(sec), sec) for name, sec in runs.items()]
    ref = rows[0][1]
    print(f"\nreplay executors, Shadow 456 keypoints + 148 taxels, 1024 points, {args.episodes} x {args.steps}-frame "
          f"cube episodes ({frames} frames)")
    print(f"machine: {machine()}\n")
    print(f"best of {args.repeats} runs per row; 1-minute load average {load:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after (other processes share the cores)\n")
    print(f"{'executor':<44} {'frames/s':>9} {'vs pool':>8}  seconds of each run")
    for name, fps, sec in rows:
        print(f"{name:<44} {fps:>9.1f} {fps / ref:>7.2f}x  {' '.join(f'{s:.1f}' for s in sec)}")
    print(f"\nRay task returning one {args.steps}-frame episode's arrays ({mb:.1f} MB), no replay: "
          f"{1e3 * per_task:.1f} ms per task ({n} in parallel)")
    print(f"the driver's store writes alone (Blosc zstd, groups of 1000 frames): {writes:.0f} frames/s")


if __name__ == "__main__":
    main()
