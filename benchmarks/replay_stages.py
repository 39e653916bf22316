"""Where a replay's time goes: wall seconds per stage of one in-process ``fbi-data replay``.

    python benchmarks/replay_stages.py [--device cuda] [--episodes 200] [--batch-frames 1024] [--sync]
                                       [--writer-threads N] [--no-write] [--readers N] [--traj FILE]

Each stage function is wrapped by a timer for this run only (the replay itself is the shipped code);
``--sync`` brackets every device stage by a device synchronisation, so that a stage's kernels are
charged to it rather than to the next host wait (slower overall, but attributable). Stages on the
writer's thread are marked ``[writer thread]``: they overlap the main thread, so the main thread's
stages are the ones that add up to the wall time. The named peer of the table is the whole replay:
each stage's share of its wall time. ``--no-write`` drops the store writes (the main thread's ceiling),
``--writer-threads`` sets ``DatasetWriter(threads=)``. A warm-up replay of 2 episodes compiles the
kernels first.
"""

from __future__ import annotations

import argparse
import collections
import functools
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.replay_throughput import bench_rollouts, machine, run_replay  # noqa: E402

# (module, owner, function, label, device stage): the stages of fbi_data.replay.episode and its writer
STAGES = [
    ("fbi_data.replay.episode", "EpisodeReplayer", "_replay_together", "all stages of a batch", True),
    ("fbi_data.kinematics.fk", "HandKinematics", "link_poses", "link poses (FK)", True),
    ("fbi_data.replay.episode", "EpisodeReplayer", "_keypoints", "keypoints (FK; host copy on the CPU)", True),
    ("fbi_data.replay.episode", None, "_float32_host", "keypoints to the host (float32)", True),
    ("fbi_data.contact", "ContactEngine", "compute", "dense + sensor contact", True),
    ("fbi_data.contact.engine", None, "_validate_frames", "  input checks", True),
    ("fbi_data.contact.engine", "ContactEngine", "stage", "  staging", True),
    ("fbi_data.contact.engine", "ContactEngine", "fetch", "  results to the host", True),
    ("fbi_data.contact.link_contact", "LinkContactEngine", "compute", "link contact", True),
    ("fbi_data.vision.render", "PointCloudRenderer", "render", "point clouds (all)", True),
    ("fbi_data.vision.raycast", "RayCaster", "set_frames", "  ray cast set-up", True),
    ("fbi_data.vision.raycast", "RayCaster", "cast", "  ray casts", True),
    ("fbi_data.vision.render", None, "farthest_point_sample", "  farthest point sampling", True),
    ("fbi_data.vision.render", None, "_goal_clouds", "  goal clouds", True),
    ("fbi_data.vision.render", None, "crop_boxes", "  crop boxes", True),
    ("fbi_data.replay.episode", None, "matrix_to_pose", "link poses from matrices (host)", False),
    ("fbi_data.replay.episode", None, "matrix_to_pose_torch", "link poses from matrices (device)", True),
    ("fbi_data.replay.episode", None, "_sensor_per_frame", "sensor model", False),
    ("fbi_data.replay.episode", "EpisodeReplayer", "_scene_structures", "scene structures (first batch builds)", True),
    ("fbi_data.trajectory", "TrajectoryReader", "load_episode", "load_episode (HDF5)", False),
    ("fbi_data.replay.run", "BackgroundWrites", "add", "main thread waits on the writer queue", False),
    ("fbi_data.dataset.writer", "DatasetWriter", "write_episodes", "store writes", False),
    ("fbi_data.dataset.writer", "DatasetWriter", "_write_frames", "  chunks encoded and written", False),
    ("fbi_data.dataset.writer", "DatasetWriter", "_commit_ends", "  commit (episode ends)", False),
    ("zarr.core.attributes", "Attributes", "__setitem__", "  store attributes set", False),
    ("fbi_data.replay.run", None, "plan", "plan (whole-file validation)", False),
    ("fbi_data.replay.run", None, "open_store", "open the store", False),
]


def instrument(device: str, sync: bool) -> tuple[dict, collections.Counter]:
    """Wrap every stage of :data:`STAGES` with a timer; returns (seconds, calls) keyed by label."""
    import importlib

    import warp as wp

    seconds: dict[str, float] = collections.defaultdict(float)
    calls: collections.Counter = collections.Counter()

    def barrier():
        if sync and device == "cuda":
            import torch

            wp.synchronize()
            torch.cuda.synchronize()

    for module, owner, name, label, on_device in STAGES:
        target = importlib.import_module(module)
        target = getattr(target, owner) if owner else target
        original = getattr(target, name)

        def timed(*args, _f=original, _label=label, _dev=on_device, **kwargs):
            if _dev:
                barrier()
            t = time.perf_counter()
            out = _f(*args, **kwargs)
            if _dev:
                barrier()
            key = _label if threading.current_thread() is threading.main_thread() else f"{_label} [writer thread]"
            seconds[key] += time.perf_counter() - t
            calls[key] += 1
            return out

        setattr(target, name, functools.wraps(original)(timed))
    return seconds, calls


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--batch-frames", type=int, default=None, help="ReplayConfig.batch_frames (default: the device's)")
    ap.add_argument("--sync", action="store_true", help="a device synchronisation around each device stage")
    ap.add_argument("--writer-threads", type=int, default=None)
    ap.add_argument("--no-write", action="store_true", help="drop the store writes")
    ap.add_argument("--readers", type=int, default=None, help="ReplayConfig.readers (default: its own)")
    ap.add_argument("--traj", type=Path, help="replay this file instead of a fresh cube rollout")
    args = ap.parse_args()

    from fbi_data.dataset.writer import DatasetWriter
    from fbi_data.replay import run as replay_run

    tmp = Path(tempfile.mkdtemp(prefix="replay_stages_"))
    traj, warm = bench_rollouts(tmp, args.episodes, args.steps, args.traj, warm_episodes=2)
    run_replay(warm, tmp / "warm.zarr", args.device, 1, batch_frames=args.batch_frames)  # kernels compiled, caches warm
    if args.writer_threads:
        init = DatasetWriter.__init__
        DatasetWriter.__init__ = lambda self, *a, **k: init(self, *a, **{**k, "threads": args.writer_threads})
    if args.no_write:
        replay_run.BackgroundWrites.add = lambda self, name, arrays: None
    seconds, calls = instrument(args.device, args.sync)
    timed = run_replay(traj, tmp / "stages.zarr", args.device, 1, batch_frames=args.batch_frames, readers=args.readers)
    frames, wall = timed["frames"], timed["seconds"]

    print(f"replay stages: {frames} frames in {wall:.2f} s = {frames / wall:,.0f} frames/s; device {args.device}, "
          f"batch {args.batch_frames or 'default'}, sync {args.sync}, writer threads {args.writer_threads or 'default'}"
          f"{', no writes' if args.no_write else ''}, readers {'default' if args.readers is None else args.readers}")
    print(f"machine: {machine()}\n")
    print(f"| {'stage':52s} | {'s':>7s} | {'calls':>6s} | {'ms/call':>8s} | {'share of wall':>13s} |")
    print(f"|{'-' * 54}|{'-' * 9}:|{'-' * 8}:|{'-' * 10}:|{'-' * 15}:|")
    order = {label: i for i, (*_, label, _d) in enumerate(STAGES)}
    for key in sorted(seconds, key=lambda k: order.get(k.replace(" [writer thread]", ""), 99)):
        n = calls[key]
        print(f"| {key:52s} | {seconds[key]:7.3f} | {n:6d} | {1e3 * seconds[key] / n:8.2f} | {seconds[key] / wall:12.1%} |")


if __name__ == "__main__":
    main()
