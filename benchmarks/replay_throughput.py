"""End-to-end replay throughput: Shadow 456 keypoints + 1024-point clouds, frames per second.

Rows measured in the same run:
  * fbi-data replay on the chosen device with 1 and N workers (the full pipeline: validation, FK,
    Warp contact at 456 + 148 taxels, Warp ray casts, FPS, flow, goal cloud, Zarr writing);
  * a naive peer doing the same two heavy stages with trimesh on the CPU
    (``trimesh.proximity.signed_distance`` at the keypoints, ``trimesh`` ray casts for the depth
    image), timed on a few frames and extrapolated per frame.

    python benchmarks/replay_throughput.py [--device cpu|cuda] [--episodes 40] [--steps 100] [--workers 2 [N ...]]
                                           [--batch-frames 1 500 [N ...]] [--traj FILE] [--quick]

``--workers`` takes several counts (one row each, 1 is always measured): on a GPU host the workers
share the device, and the counts show how far more processes overlap its host-side work.
``--batch-frames`` takes several ``ReplayConfig.batch_frames`` values (a row per value and worker
count; 1, the one-episode path, is always measured and is the named peer of the ``vs 1 ep`` column).
``--traj`` replays a given ``fbi-rl`` file (e.g. PPO demonstrations) instead of a fresh scripted rollout.

40 episodes by default: worker processes take about 3 s to start (imports), which a run of a few
hundred frames would mostly measure.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np


def machine() -> str:
    cpu = platform.processor() or "cpu"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        cpu = next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, StopIteration):
        pass
    gpu = ""
    try:
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True).stdout.strip()
    except OSError:
        pass
    import os

    return f"{cpu} ({os.cpu_count()} cores)" + (f", GPU {gpu}" if gpu else "")


def run_replay(traj: Path, out: Path, device: str, workers: int, fps_method: str = "auto",
               batch_frames: int | None = None, readers: int | None = None) -> dict:
    from fbi_data.replay import ReplayConfig, replay
    from fbi_data.vision import VisionConfig

    t0 = time.perf_counter()
    s = replay(ReplayConfig(traj=traj, out=out, device=device, workers=workers, overwrite=True, progress=False,
                            vision=VisionConfig(fps_method=fps_method), batch_frames=batch_frames, readers=readers))
    return {"frames": s.frames, "seconds": time.perf_counter() - t0, "peak_mb": s.peak_rss_mb}


def bench_rollouts(tmp: Path, episodes: int, steps: int, traj: Path | None = None,
                   warm_episodes: int = 1) -> tuple[Path, Path]:
    """(the file to time, a short warm-up file) in ``tmp``: scripted cube rollouts of ``steps`` frames; ``traj``,
    when given, is timed instead of a fresh rollout."""
    from fbi_data.sim.rollout import RolloutConfig, rollout

    if traj is None:
        traj = tmp / "bench.h5"
        rollout(RolloutConfig(object="cube", episodes=episodes, steps=steps, seed=0), traj, progress=False)
    warm = tmp / "warm.h5"
    rollout(RolloutConfig(object="cube", episodes=warm_episodes, steps=steps, seed=1), warm, progress=False)
    return traj, warm


def naive_peer(traj: Path, frames: int) -> float:
    """Seconds per frame of a trimesh pipeline: signed distance at 456 keypoints + a depth image by ray casts."""
    import trimesh

    from fbi_data.hands import get_hand
    from fbi_data.kinematics import HandKinematics, keypoints_world
    from fbi_data.layouts.format import load_layout
    from fbi_data.objects import get_object
    from fbi_data.trajectory import read_trajectory
    from fbi_data.transforms import pose_to_matrix
    from fbi_data.vision import CameraConfig

    header, eps = read_trajectory(traj)
    ep = eps[0]
    hand = get_hand(header.hand)
    layout = load_layout("shadow_456")
    links = hand.link_names
    kin = HandKinematics(hand.mjcf, hand.root_body, links, header.joint_names)
    L = kin.link_poses(ep.hand_qpos[:frames])
    idx = {n: i for i, n in enumerate(links)}
    kp, _ = keypoints_world(L, np.array([idx[layout.link_names[i]] for i in layout.kp_link]), layout.kp_pos_link, layout.kp_normal_link)
    obj = get_object(ep.object).mesh
    cam = CameraConfig()
    cam_T = pose_to_matrix(cam.cam_to_world())
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    dirs = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    dirs = dirs @ cam_T[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t0 = time.perf_counter()
    for t in range(frames):
        world_obj = obj.copy()
        world_obj.apply_transform(pose_to_matrix(ep.object_pose[t]))
        trimesh.proximity.signed_distance(world_obj, kp[t].numpy())
        parts = [world_obj] + [hand.links[n].surface.copy().apply_transform(L[t, i].numpy()) for i, n in enumerate(links) if hand.links[n].surface is not None]
        scene = trimesh.util.concatenate(parts)
        scene.ray.intersects_location(np.repeat(cam_T[None, :3, 3], len(dirs), 0), dirs, multiple_hits=False)
    return (time.perf_counter() - t0) / frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--workers", type=int, nargs="+", default=[2])
    ap.add_argument("--batch-frames", type=int, nargs="+", default=[1, 500],
                    help="ReplayConfig.batch_frames values (1, the one-episode path, always measured)")
    ap.add_argument("--readers", nargs="+", default=["auto"],
                    help="ReplayConfig.readers values of the one-worker rows (auto: its default; 0: read inline)")
    ap.add_argument("--fps-method", default="auto", help="VisionConfig.fps_method (same picks, other speed)")
    ap.add_argument("--traj", type=Path, help="replay this file instead of a fresh cube rollout")
    ap.add_argument("--peer-frames", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="2 episodes x 30 frames")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.steps = 2, 30
    tmp = Path(tempfile.mkdtemp(prefix="fbi-bench-"))
    traj, warm = bench_rollouts(tmp, args.episodes, args.steps, args.traj)
    # warm-up on a short rollout: compile / load kernels once so the table measures steady state
    run_replay(warm, tmp / "warm.zarr", args.device, 1, args.fps_method)
    rows = []  # (name, frames/s, peak MB, frames, frames/s of the one-episode path with these workers)
    readers = [None if r == "auto" else int(r) for r in args.readers]
    for workers in sorted({1, *args.workers}):
        one_episode = None
        for batch in sorted({1, *args.batch_frames}):
            for n in readers if workers == 1 else [None]:
                r = run_replay(traj, tmp / f"w{workers}b{batch}r{n}.zarr", args.device, workers, args.fps_method, batch, n)
                fps = r["frames"] / r["seconds"]
                one_episode = fps if batch == 1 and one_episode is None else one_episode
                fps_note = "" if args.fps_method == "auto" else f", FPS {args.fps_method}"
                read_note = "" if len(readers) == 1 else f", readers {'auto' if n is None else n}"
                name = (f"fbi-data replay ({args.device}, {workers} worker{'s' if workers > 1 else ''}, batch {batch}"
                        f"{read_note}{fps_note})")
                rows.append((name, fps, r["peak_mb"], r["frames"], one_episode))
    peer = naive_peer(traj, args.peer_frames)
    rows.append(("naive trimesh pipeline (cpu, 1 process)", 1.0 / peer, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                 args.peer_frames, None))
    source = str(args.traj) if args.traj else f"{args.episodes} x {args.steps}-frame cube rollout"
    print(f"\nreplay throughput, Shadow 456 keypoints + 148 taxels, 1024 points, {rows[0][3]} frames ({source})")
    print(f"machine: {machine()}\n")
    print(f"{'pipeline':<70} {'frames/s':>10} {'vs 1 ep':>8} {'vs trimesh':>11} {'peak MB':>9}")
    for name, fps, mb, _, one_episode in rows:
        vs_one = f"{fps / one_episode:>7.2f}x" if one_episode else f"{'':>8}"
        print(f"{name:<70} {fps:>10.1f} {vs_one} {fps * peer:>10.1f}x {mb:>9.0f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine(), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
