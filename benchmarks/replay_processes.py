"""Independent replay processes on one device, each its own file and store: do host-bound replays add up?

A CUDA replay is host-bound (docs/benchmarks.md: the GPU is mostly idle while one process's Python, FK set-up,
point-cloud bookkeeping and store writes run). ``replay --workers N`` sends every worker's arrays back to one
writing process, which then bounds them all; this benchmark measures the ceiling of the other design, N whole
replays side by side that share nothing but the device: each process replays its own scripted rollout
(``--episodes`` x ``--steps`` frames) into its own store after a one-episode warm-up, all start their timed
replay together (a barrier), and the aggregate is all frames over the span from the first start to the last end.
The peer row is one process (the ``vs 1`` column).

    python benchmarks/replay_processes.py --device cuda --processes 1 2 4 8 16 [--episodes 200] [--batch-frames 1024]
    python benchmarks/replay_processes.py --device cpu --processes 1 2 --episodes 4 --steps 50    # the plumbing
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import queue
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.replay_throughput import machine  # noqa: E402


def _rollout(path: str, episodes: int, steps: int, seed: int) -> None:
    from fbi_data.sim.rollout import RolloutConfig, rollout

    rollout(RolloutConfig(object="cube", episodes=episodes, steps=steps, seed=seed), Path(path), progress=False)


def _replay(k: int, traj: str, warm: str, out: str, device: str, batch: int | None, barrier, results) -> None:
    from fbi_data.replay import ReplayConfig, replay

    def cfg(src: str, dst: str) -> ReplayConfig:
        return ReplayConfig(traj=Path(src), out=Path(dst), device=device, overwrite=True, progress=False,
                            batch_frames=batch)

    try:
        replay(cfg(warm, out + ".warm"))  # kernels loaded, the device context made
        barrier.wait()
        t0 = time.perf_counter()
        frames = replay(cfg(traj, out)).frames
        results.put((k, frames, t0, time.perf_counter(), None))
    except Exception as exc:  # reported by the parent, which must not wait on a dead worker
        barrier.abort()
        results.put((k, 0, 0.0, 0.0, f"{type(exc).__name__}: {exc}"))


def run(n: int, files: list[str], warm: str, tmp: Path, device: str, batch: int | None) -> dict:
    """``n`` processes, process k replaying ``files[k % len(files)]``; the aggregate and each one's frames/s."""
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_replay, args=(k, files[k % len(files)], warm, str(tmp / f"out{n}_{k}.zarr"), device,
                                              batch, barrier, results)) for k in range(n)]
    for p in procs:
        p.start()
    rows = []
    while len(rows) < n:  # a worker that dies without a word (a crash) must not leave the parent waiting
        try:
            rows.append(results.get(timeout=5))
        except queue.Empty:
            if any(p.exitcode not in (None, 0) for p in procs):
                for p in procs:
                    p.kill()
                raise RuntimeError(f"a replay process died: exit codes {[p.exitcode for p in procs]}") from None
    for p in procs:
        p.join()
    errors = [f"process {r[0]}: {r[4]}" for r in rows if r[4]]
    if errors:
        raise RuntimeError("; ".join(errors))
    frames = sum(r[1] for r in rows)
    wall = max(r[3] for r in rows) - min(r[2] for r in rows)
    each = [r[1] / (r[3] - r[2]) for r in rows]
    return {"processes": n, "frames": frames, "wall_s": wall, "fps": frames / wall, "each_min": min(each),
            "each_max": max(each)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--processes", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--episodes", type=int, default=200, help="episodes of each process's file")
    p.add_argument("--steps", type=int, default=100, help="frames per episode")
    p.add_argument("--files", type=int, default=8, help="distinct rollouts (process k replays file k mod this)")
    p.add_argument("--batch-frames", type=int, default=None, help="ReplayConfig.batch_frames (default: the device's)")
    a = p.parse_args(argv)
    counts = sorted(set([1, *a.processes]))
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        files = [str(tmp / f"traj{k}.h5") for k in range(min(a.files, max(counts)))]
        warm = str(tmp / "warm.h5")
        ctx = mp.get_context("spawn")
        makers = [ctx.Process(target=_rollout, args=(f, a.episodes, a.steps, k)) for k, f in enumerate(files)]
        makers.append(ctx.Process(target=_rollout, args=(warm, 1, a.steps, 99)))
        for m in makers:
            m.start()
        for m in makers:
            m.join()
        if any(m.exitcode for m in makers):
            p.exit(1, "replay_processes: error: a rollout failed\n")
        rows = [run(n, files, warm, tmp, a.device, a.batch_frames) for n in counts]
    base = rows[0]["fps"]
    print(f"machine: {machine()}; device {a.device}; {a.episodes} x {a.steps} frames per process, "
          f"batch_frames {a.batch_frames or 'default'}")
    print("| processes | frames | wall s | frames/s, all | vs 1 | frames/s, each (min-max) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['processes']} | {r['frames']:,} | {r['wall_s']:.2f} | {r['fps']:,.0f} | {r['fps'] / base:.2f}x | "
              f"{r['each_min']:,.0f}-{r['each_max']:,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
