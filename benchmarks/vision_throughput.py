"""Point-cloud stage throughput on a Shadow Hand scene, against named ray-casting peers.

Scene: the registry's Shadow Hand (``get_hand("shadow")``: 25 links, visual
surfaces) and a mesh object above the palm, moving along a smooth random joint
trajectory (MuJoCo forward kinematics); the crop box is around the link origins. One default camera (Azure Kinect NFOV binned,
320 x 288 rays). Measured in the same run:

* ray-cast stage, same rays and scene for every caster, frames/s:
  ours (Warp, per-body BVHs, one launch per batch of frames), Open3D
  ``RaycastingScene.cast_rays`` (Embree; its scene is static, so it is rebuilt
  from the posed meshes every frame; its cast-only time is shown too) and
  trimesh ``RayMeshIntersector`` (numpy, on the merged posed mesh);
* the whole stage of ours (cast + crop around the hand + FPS to N_p + flow).

The table prints ratios ours / peer and the agreement of the peers' depths with ours.
Run: ``python benchmarks/vision_throughput.py [--quick] [--device cuda]``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import mujoco
import numpy as np
import torch
import trimesh
import warp as wp

from fbi_data.hands import get_hand
from fbi_data.transforms import quat_from_axis_angle, transform_points
from fbi_data.vision import CameraConfig, RayCaster, SceneMeshes, VisionConfig, render_point_clouds

OBJECT_STL = (Path(mujoco.__file__).parents[1] / "envpool_assets_mujoco_large/mujoco/myosuite/assets/myosuite/"
              "simhive/object_sim/duck/duck.stl")


def hand_scene(num_frames: int, seed: int = 0):
    """Shadow Hand links (visual surfaces, link frame) + an object on the palm.

    Returns bodies [(V, 3), (F, 3)], segment ids (object 0, link i -> 1 + i),
    poses (T, B, 7) world from MuJoCo kinematics of a smooth random joint
    trajectory, and the crop points (T, K, 3): link origins without the forearm.
    """
    hand = get_hand("shadow")
    model, data = hand.model, mujoco.MjData(hand.model)
    names = [n for n in hand.link_names if hand.links[n].surface is not None]
    duck = trimesh.load_mesh(OBJECT_STL) if OBJECT_STL.exists() else trimesh.creation.box((0.05,) * 3)
    duck.apply_translation(-duck.bounds.mean(0))
    bodies = [(np.asarray(duck.vertices), np.asarray(duck.faces))]
    bodies += [(np.asarray(hand.links[n].surface.vertices), np.asarray(hand.links[n].surface.faces)) for n in names]
    segments = [0] + [1 + i for i in range(len(names))]

    rng = np.random.default_rng(seed)
    lo, hi = hand.joint_limits.T
    phase = rng.uniform(0, 2 * np.pi, len(lo))
    t = np.arange(num_frames) / 25.0
    body_ids = [model.body(n).id for n in names]
    poses = np.zeros((num_frames, len(bodies), 7))
    for i in range(num_frames):
        wave = np.sin(2 * np.pi * 0.5 * t[i] + phase)  # 0.5 Hz, 40 % of each joint's half range
        data.qpos[:] = (lo + hi) / 2 + 0.4 * (hi - lo) / 2 * wave
        mujoco.mj_kinematics(model, data)
        poses[i, 1:, :3] = data.xpos[body_ids]
        poses[i, 1:, 3:] = data.xquat[body_ids]
    poses[:, 0, :3] = np.array([1.0, 0.87, 0.2]) + np.array([0.0, 0.0, 0.01]) * np.sin(t)[:, None]
    poses[:, 0, 3:] = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.3 * t)
    crop = poses[:, [1 + i for i, n in enumerate(names) if not n.endswith("forearm")], :3]
    return bodies, segments, poses, crop


def camera_rays(cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """World ray origin (3,) and directions (H*W, 3) with unit camera-z (t = z-depth)."""
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, dtype=np.float64)], -1).reshape(-1, 3)
    pose = cam.cam_to_world()
    return pose[:3], transform_points(np.concatenate([[0, 0, 0], pose[3:]]), d)


def posed_meshes(bodies, poses_t):
    return [(transform_points(p, v), f) for (v, f), p in zip(bodies, poses_t)]


class Clock:
    """Accumulates wall-clock and process CPU seconds (CPU counts every thread)."""

    def __init__(self):
        self.wall = self.cpu = 0.0

    def __enter__(self):
        self._w, self._c = time.perf_counter(), time.process_time()

    def __exit__(self, *exc):
        self.wall += time.perf_counter() - self._w
        self.cpu += time.process_time() - self._c


def bench_open3d(bodies, poses, cam):
    """Open3D's scene is static: rebuild it from the posed meshes, then cast. Returns depth and clocks."""
    import open3d as o3d

    origin, dirs = camera_rays(cam)
    rays = o3d.core.Tensor(np.hstack([np.tile(origin, (len(dirs), 1)), dirs]).astype(np.float32))
    depth, build, cast = [], Clock(), Clock()
    for i in range(poses.shape[0]):
        with build:
            scene = o3d.t.geometry.RaycastingScene()
            for v, f in posed_meshes(bodies, poses[i]):
                scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
        with cast:
            depth.append(scene.cast_rays(rays)["t_hit"].numpy())
    return np.stack(depth), build, cast


def bench_trimesh(bodies, poses, cam, stride: int):
    """trimesh (no Embree here) on every ``stride``-th ray; clocks are scaled to the whole image."""
    origin, dirs = camera_rays(cam)
    dirs = dirs[::stride]
    cam_z = _cam_z(cam)
    depth, clock = [], Clock()
    for i in range(poses.shape[0]):
        with clock:
            mesh = trimesh.util.concatenate(
                [trimesh.Trimesh(v, f, process=False) for v, f in posed_meshes(bodies, poses[i])]
            )
            locs, ray_idx, _ = mesh.ray.intersects_location(np.tile(origin, (len(dirs), 1)), dirs, multiple_hits=False)
        d = np.full(len(dirs), np.inf)
        d[ray_idx] = (locs - origin) @ cam_z
        depth.append(d)
    clock.wall *= stride
    clock.cpu *= stride
    return np.stack(depth), clock


def ours_depth(scene, cam, poses, batch):
    """Our cast of the whole image (no crop): z-depth per ray (inf = no hit) and the clock."""
    num = poses.shape[0]
    caster = RayCaster(scene, [cam], poses, np.full((num, 3), -np.inf), np.full((num, 3), np.inf), 0)
    origin, cam_z = cam.cam_to_world()[:3], _cam_z(cam)
    depth, clock = [], Clock()
    for f0 in range(0, num, batch):
        with clock:
            point, _, body = caster.cast(f0, min(batch, num - f0))
            point, body = point.cpu().numpy(), body.cpu().numpy()
        hit = body >= 0
        depth.append(np.where(hit, (np.where(hit[..., None], point, 0.0) - origin) @ cam_z, np.inf))
    return np.concatenate(depth), clock


def _cam_z(cam: CameraConfig) -> np.ndarray:
    """Viewing direction (world), so z-depth = (p - origin) . z."""
    return transform_points(np.concatenate([[0, 0, 0], cam.cam_to_world()[3:]]), np.array([[0.0, 0.0, 1.0]]))[0]


def agreement(ref: np.ndarray, other: np.ndarray) -> str:
    """Share of rays with the same hit/miss and, for hits, depth within 0.1 mm."""
    same = np.isfinite(ref) == np.isfinite(other)
    both = np.isfinite(ref) & np.isfinite(other)
    close = np.abs(ref[both] - other[both]) < 1e-4
    return f"{same.mean() * 100:.2f}% hit/miss, {close.mean() * 100:.2f}% depth < 0.1 mm"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="few frames, for CI smoke runs")
    parser.add_argument("--frames", type=int, default=None, help="frames per measurement (default 64, quick 8)")
    parser.add_argument("--points", type=int, default=1024)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    num = args.frames or (8 if args.quick else 64)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()

    bodies, segments, poses, hand = hand_scene(num)
    cam = CameraConfig()
    scene = SceneMeshes.build(bodies, segments, device=args.device)
    faces = sum(len(f) for _, f in bodies)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"scene: {len(bodies)} bodies (object + {len(bodies) - 1} Shadow links), {faces} triangles; "
          f"camera {cam.width}x{cam.height} = {cam.width * cam.height} rays; {num} frames; device {args.device}; "
          f"{os.cpu_count()} CPU cores, load average {load:.1f}; torch threads {torch.get_num_threads()}")

    rows = []
    for label, cfg in (
        (f"ours: whole stage, {args.points} pts (exact FPS)", VisionConfig(num_points=args.points)),
        (f"ours: whole stage, {args.points} pts, max_candidates 2048",
         VisionConfig(num_points=args.points, max_candidates=max(2048, args.points))),
    ):
        render_point_clouds(poses[:2], scene, [cam], cfg, crop_points=hand[:2])  # compile / warm up
        clock = Clock()
        with clock:
            out = render_point_clouds(poses, scene, [cam], cfg, crop_points=hand)
        rows.append((label, num, clock, ""))
    ours_d, ours = ours_depth(scene, cam, poses, 32)
    rows.append(("ours: ray cast only, whole image", num, ours, ""))
    try:
        o3d_d, build, cast = bench_open3d(bodies, poses, cam)
        both = Clock()
        both.wall, both.cpu = build.wall + cast.wall, build.cpu + cast.cpu
        rows.append(("Open3D RaycastingScene: rebuild + cast_rays", num, both, agreement(ours_d, o3d_d)))
        rows.append(("Open3D RaycastingScene: cast_rays only", num, cast, ""))
    except ImportError as exc:
        print(f"Open3D unavailable ({exc}); skipped")
    tm_frames, stride = (1, 16) if args.quick else (2, 4)
    tm_d, tm = bench_trimesh(bodies, poses[:tm_frames], cam, stride)
    rows.append((f"trimesh RayMeshIntersector (1/{stride} rays, scaled)", tm_frames, tm,
                 agreement(ours_d[:tm_frames, ::stride], tm_d)))

    print(f"visible points in the hand crop: mean {out.num_visible.mean():.0f}, min {out.num_visible.min()}; "
          f"ratios: time per frame over that of 'ours: ray cast only' (same rays, same scene); > 1 = slower")
    header = ["frames/s", "CPU ms/frame", "time / ours cast (wall)", "time / ours cast (CPU)", "agreement with ours"]
    print(f"\n| {'method':52s} | " + " | ".join(header) + " |")
    print(f"|{'-' * 54}|" + "|".join("-" * (len(h) + 1) + ":" for h in header[:-1]) + f"|{'-' * 21}|")
    ref_wall, ref_cpu = ours.wall / num, ours.cpu / num
    for name, frames, clock, agree in rows:
        wall, cpu = clock.wall / frames, clock.cpu / frames
        print(f"| {name:52s} | {1 / wall:8.3g} | {cpu * 1e3:12.1f} | {wall / ref_wall:22.2f}x | "
              f"{cpu / ref_cpu:21.2f}x | {agree} |")


if __name__ == "__main__":
    main()
