"""Whole-file validation of an ``fbi-rl`` file, in this process and on reader processes: episodes/s.

The file is made up: ``--episodes`` episodes of ``--frames`` frames of the Shadow hand on the cube (the joints,
object pose, actions, goal and rewards a collected PPO episode carries, gzip as the toolkit writes), or
``--traj`` is timed instead. Rows, measured in the same run, each the median of ``--repeats``:

  * ``validate_file`` in this process (the peer: what replay did before ``ReplayConfig.readers``);
  * ``validate_file(pool=)`` on N spawned reader processes for each N of ``--readers``, their start included
    (a pool made, used once, shut down: what one replay pays).

    python benchmarks/validation_throughput.py                        # 1,000 x 100 frames, readers 1 2 4
    python benchmarks/validation_throughput.py --traj rl.h5 --readers 4 8 16
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.replay_throughput import machine  # noqa: E402


def made_up_file(path: Path, episodes: int, frames: int) -> Path:
    """``episodes`` episodes of ``frames`` frames with every field a collected PPO episode has."""
    from fbi_data.hands import get_hand
    from fbi_data.trajectory import Episode, TrajectoryHeader, write_trajectory

    joints = get_hand("shadow").joint_names
    rng = np.random.default_rng(0)

    def episode(i: int) -> Episode:
        pose = np.zeros((frames, 7))
        pose[:, :3] = [1.0, 0.87, 0.17] + 0.01 * rng.normal(size=(frames, 3))
        pose[:, 3] = 1.0
        return Episode(name=f"episode_{i:05d}", object="cube", hand_qpos=rng.uniform(0, 0.3, (frames, len(joints))),
                       object_pose=pose, actions=rng.uniform(-1, 1, (frames, 20)), goal_pose=pose[0].copy(),
                       rewards=rng.normal(size=frames), step_success=np.zeros(frames, bool), success=True)

    header = TrajectoryHeader(hand="shadow", control_hz=25.0, joint_names=list(joints))
    return write_trajectory(path, header, (episode(i) for i in range(episodes)))


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--traj", type=Path, help="time this file instead of a made-up one")
    ap.add_argument("--readers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from fbi_data.trajectory import validate_file

    traj = args.traj or made_up_file(Path(tempfile.mkdtemp(prefix="fbi-validate-")) / "rl.h5", args.episodes,
                                     args.frames)
    report = validate_file(traj)  # also imports and warms what the rows share
    if not report.ok:
        sys.exit(report.format())
    n = report.summary["episodes"]

    def pooled(readers: int):
        with ProcessPoolExecutor(readers, mp_context=mp.get_context("spawn")) as pool:
            assert validate_file(traj, pool=pool).problems == []

    rows = [("validate_file, this process", timed(lambda: validate_file(traj), args.repeats))]
    for readers in args.readers:
        rows.append((f"validate_file, {readers} reader process{'es' if readers > 1 else ''} (start included)",
                     timed(lambda r=readers: pooled(r), args.repeats)))
    print(f"\nwhole-file validation, {n} episodes x {report.summary['frames'] // n} frames ({traj})")
    print(f"machine: {machine()}\n")
    print(f"| {'validation':58} | {'s':>7} | {'episodes/s':>10} | {'vs this process':>15} |")
    print(f"|{'-' * 60}|{'-' * 8}:|{'-' * 11}:|{'-' * 16}:|")
    for name, s in rows:
        print(f"| {name:58} | {s:7.3f} | {n / s:10,.0f} | {rows[0][1] / s:14.2f}x |")


if __name__ == "__main__":
    main()
