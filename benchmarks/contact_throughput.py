"""Throughput of the dense-contact engine against Open3D and trimesh on realistic stand-in frames.

Scene (the Shadow 456 layout is not used here; a stand-in with the same keypoint count):
the envpool ``torusmedium`` mesh (8.6k triangles; ``--object duck`` for the duck, or a trimesh
torus when envpool assets are absent) held by a hand made of a flat palm patch under the object
(288 keypoints on a 16 x 18 grid, normals up) and 14 finger capsules (radius 9 mm) laid tangent to
the object surface at random points with 0 to 1.5 mm penetration (12 keypoints each on the
object-facing half) = 456 keypoints. Each frame moves the object (slow rotation and drift) and the
hand with it, plus 0.5 mm keypoint jitter, so about 40 % of the keypoints lie within 4 mm of the
surface (the measured fraction is printed).

Peers, measured in the same run on the same points: Open3D ``RaycastingScene.compute_signed_distance``
(Embree, all CPU threads; the world-to-object transform is included in its time), and
``trimesh.proximity.signed_distance`` on a subset of points, extrapolated per query.
MuJoCo's native ``tactile`` sensor is not measured: it needs the taxels as a mesh attached to a geom of
the sensing body and only reports geoms already in MuJoCo contact, so it does not apply to replayed
keypoint frames without building a different model (noted in the table).

    python benchmarks/contact_throughput.py --device cpu --frames 2000 --workers 2
    python benchmarks/contact_throughput.py --traj examples/shadow_torus.h5   # replayed frames

``--traj FILE`` replaces the stand-in by realistic replayed frames: the Shadow 456 keypoints of every
frame of an fbi-rl file, from replay's own forward kinematics, against the episode's object mesh
(frames repeated up to ``--frames``).
    python benchmarks/contact_throughput.py --device cuda --frames 200000
"""

from __future__ import annotations

import argparse
import glob
import itertools
import multiprocessing as mp
import os
import platform
import subprocess
import time

import numpy as np
import trimesh
import warp as wp

from fbi_data.contact import ContactConfig, ContactEngine, ContactMeshes, compute
from fbi_data.contact.engine import previous_frames
from fbi_data.transforms import quat_from_axis_angle, quat_to_matrix

NUM_FINGER_LINKS = 14


@wp.kernel
def _bare_query(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), max_dist: float, distance: wp.array(dtype=float)):
    """Reference: the bare culled BVH query (object-frame points, no sign, nothing else)."""
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, points[i], max_dist)
    distance[i] = wp.inf
    if q.result:
        distance[i] = wp.length(points[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))


def load_object(name: str) -> tuple[np.ndarray, np.ndarray, str]:
    """Object mesh (vertices m, faces) and a description."""
    try:
        import envpool_assets_mujoco_large as assets

        root = os.path.dirname(assets.__file__)
        files = glob.glob(os.path.join(root, "**", "object_sim", name, f"{name}.stl"), recursive=True)
    except ImportError:
        files = []
    if files:
        mesh = trimesh.load(files[0])
        mesh.vertices -= mesh.bounds.mean(axis=0)
        return np.asarray(mesh.vertices), np.asarray(mesh.faces), f"envpool {name}.stl"
    mesh = trimesh.creation.torus(major_radius=0.03, minor_radius=0.013, major_sections=96, minor_sections=48)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), "trimesh torus (envpool assets absent)"


def make_hand(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator):
    """Stand-in keypoints in the object frame: points (456, 3) m, outward normals, link index."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    lo, hi = mesh.bounds
    pts, nrm, link = [], [], []
    # palm: grid under the object, 0.5 mm below its lowest point, normals towards the object (+z)
    centre, half = (lo + hi) / 2, 0.6 * (hi - lo)
    gx, gy = np.meshgrid(np.linspace(centre[0] - half[0], centre[0] + half[0], 16),
                         np.linspace(centre[1] - half[1], centre[1] + half[1], 18), indexing="ij")
    pts.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, lo[2] - 0.0005)], axis=1))
    nrm.append(np.tile([0.0, 0.0, 1.0], (gx.size, 1)))
    link.append(np.full(gx.size, NUM_FINGER_LINKS))
    # fingers: capsules tangent to the surface at random points away from the bottom
    surface, face_idx = trimesh.sample.sample_surface(mesh, 400, seed=int(rng.integers(1 << 31)))
    normals = mesh.face_normals[face_idx]
    keep = np.flatnonzero(normals[:, 2] > -0.3)[:NUM_FINGER_LINKS]
    radius, half_len = 0.009, 0.012
    for j, i in enumerate(keep):
        n = normals[i]
        axis = np.cross(n, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        side = np.cross(n, axis)
        centre = surface[i] + n * (radius - rng.uniform(0.0, 0.0015))
        for s in np.linspace(-half_len, half_len, 4):
            for ang in np.radians([-50.0, 0.0, 50.0]):
                out = -n * np.cos(ang) + side * np.sin(ang)  # on the object-facing half
                pts.append((centre + axis * s + radius * out)[None])
                nrm.append(out[None])
                link.append(np.array([j]))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(link).astype(np.int32)


def replayed_frames(traj: str, frames: int):
    """Shadow 456 keypoints of the frames of ``traj`` as replay computes them: object mesh, keypoints
    (T, K, 3) m, normals, object poses (T, 1, 7), keypoint link index, number of links, a description."""
    from pathlib import Path

    from fbi_data.replay import EpisodeReplayer, ReplayConfig, plan
    from fbi_data.trajectory import TrajectoryReader

    p = plan(ReplayConfig(traj=Path(traj), out=Path(traj).with_suffix(".unused.zarr")))
    rep = EpisodeReplayer(p)
    kp, kn, poses, obj = [], [], [], None
    with TrajectoryReader(p.cfg.traj) as reader:
        for name in reader.episode_names:
            ep = reader.load_episode(name)
            obj = obj or rep._object(ep)
            a, b = rep._keypoints(rep.kin.link_poses(ep.hand_qpos, ep.hand_root), p.layout, rep.kp, ep)
            kp.append(a)
            kn.append(b)
            poses.append(ep.object_pose[:, None])
    idx = np.arange(frames) % sum(len(x) for x in kp)
    desc = f"{obj.name} of {Path(traj).name} ({len(kp)} episodes, {p.layout.name})"
    return (obj.mesh.vertices, obj.mesh.faces, np.concatenate(kp)[idx], np.concatenate(kn)[idx],
            np.concatenate(poses)[idx], p.layout.kp_link.astype(np.int32), len(p.layout.link_names), desc)


def make_frames(kp_obj, n_obj, frames: int, rng: np.random.Generator):
    """World keypoints (T, K, 3), normals (T, K, 3), object poses (T, 1, 7) for a slowly moving grasp."""
    t = np.arange(frames)
    quat = quat_from_axis_angle(np.tile([0.3, 0.2, 1.0], (frames, 1)), 0.01 * t)
    pos = np.stack([1.0 + 0.01 * np.sin(0.02 * t), 1.25 + 0.01 * np.cos(0.02 * t), np.full(frames, 0.2)], axis=1)
    rot = quat_to_matrix(quat)
    jitter = rng.uniform(-0.0005, 0.0005, size=(frames, len(kp_obj), 1)) * n_obj[None]
    kp_world = np.einsum("tij,tkj->tki", rot, kp_obj[None] + jitter) + pos[:, None]
    n_world = np.einsum("tij,kj->tki", rot, n_obj)
    poses = np.concatenate([pos, quat], axis=1)[:, None, :]
    return kp_world, n_world, poses


_WORKER: dict = {}


def _worker_init(vertices, faces, kp_world, n_world, poses, kwargs) -> None:
    """One engine process (as ``fbi-data replay --workers N`` runs them): its own Warp meshes, warmed up."""
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    meshes = ContactMeshes.build([(vertices, faces)], device="cpu")
    _WORKER.update(meshes=meshes, kp=kp_world, n=n_world, poses=poses, kwargs=kwargs)
    compute(kp_world[:2], n_world[:2], poses[:2], meshes, **kwargs)


def _worker_compute(frames: tuple[int, int]) -> int:
    a, b = frames
    w = _WORKER
    return int(compute(w["kp"][a:b], w["n"][a:b], w["poses"][a:b], w["meshes"], **w["kwargs"]).binary.sum())


def timed(fn, repeat: int = 3) -> tuple[float, float]:
    """Best wall time and best process CPU time (all threads), in s, of ``repeat`` calls."""
    wall = cpu = np.inf
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", help="Warp device for the engine (cpu, cuda, cuda:0)")
    parser.add_argument("--frames", type=int, default=2000, help="frames per measurement (K = 456 keypoints each)")
    parser.add_argument("--object", default="torusmedium", help="envpool object name (torusmedium, duck, ...)")
    parser.add_argument("--traj", default=None, help="an fbi-rl file: time replayed Shadow 456 frames instead of the stand-in")
    parser.add_argument("--trimesh-points", type=int, default=2000, help="queries timed for trimesh (extrapolated)")
    parser.add_argument("--workers", type=int, default=2,
                        help="CPU only: also time the engine in this many processes, each on its share of the frames")
    parser.add_argument("--quick", action="store_true", help="small run (200 frames) for a smoke test")
    parser.add_argument("--no-footprint", action="store_true",
                        help="keypoints read at their centres (ContactConfig.taxel_footprint off; default: on)")
    args = parser.parse_args()
    if args.frames < 2:
        parser.error("--frames must be >= 2")
    frames = 200 if args.quick else args.frames
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    rng = np.random.default_rng(0)

    if args.traj:
        vertices, faces, kp_world, n_world, poses, kp_link, num_links, obj_desc = replayed_frames(args.traj, frames)
    else:
        vertices, faces, obj_desc = load_object(args.object)
        kp_obj, n_obj, kp_link = make_hand(vertices, faces, rng)
        kp_world, n_world, poses = make_frames(kp_obj, n_obj, frames, rng)
        num_links = NUM_FINGER_LINKS + 1
    T, K = kp_world.shape[:2]
    Q = T * K
    cfg = ContactConfig(batch_frames=min(frames, 65536 if args.device.startswith("cuda") else 4096),
                        taxel_footprint=not args.no_footprint)
    meshes = ContactMeshes.build([(vertices, faces)], device=args.device)
    kwargs = {"kp_link": kp_link, "num_links": num_links, "dt": 1.0 / 25.0, "cfg": cfg}

    res = compute(kp_world, n_world, poses, meshes, **kwargs)  # warm-up (compiles / loads the kernel)
    t_engine = timed(lambda: compute(kp_world, n_world, poses, meshes, **kwargs))

    t_workers = None
    if args.device == "cpu" and args.workers > 1:
        bounds = np.linspace(0, T, args.workers + 1).astype(int)
        chunks = list(itertools.pairwise(bounds))
        init = (vertices, faces, kp_world, n_world, poses, kwargs)
        with mp.get_context("spawn").Pool(args.workers, initializer=_worker_init, initargs=init) as pool:
            pool.map(_worker_compute, [(0, 2)] * args.workers)
            t0 = time.perf_counter()
            assert sum(pool.map(_worker_compute, chunks, chunksize=1)) == int(res.binary.sum())
            wall = time.perf_counter() - t0
            for _ in range(2):
                t0 = time.perf_counter()
                pool.map(_worker_compute, chunks, chunksize=1)
                wall = min(wall, time.perf_counter() - t0)
        t_workers = (wall, float("nan"))  # CPU time is spent in the worker processes: not reported

    # kernel alone on one staged batch (all its frames in one launch)
    B = cfg.batch_frames
    engine = ContactEngine(meshes, cfg, K, kp_link, num_links, np.full(K, cfg.default_area), B, args.device)
    rot_all = quat_to_matrix(poses[..., 3:7])
    engine.stage(kp_world, n_world, rot_all, poses[..., :3], previous_frames([B]), 0, B)

    def kernel_only():
        engine.launch(B, 1.0 / 25.0, 0)
        wp.synchronize_device(args.device)

    t_kernel = tuple(x * (T / B) for x in timed(kernel_only, repeat=5))

    # the bare query the engine is built on, on the same points (object frame, all frames in one launch)
    local32 = np.einsum("tji,tkj->tki", rot_all[:, 0], kp_world - poses[:, None, 0, :3]).reshape(-1, 3).astype(np.float32)
    bare_points = wp.array(local32, dtype=wp.vec3, device=args.device)
    bare_out = wp.empty(len(local32), dtype=float, device=args.device)

    def bare():
        wp.launch(_bare_query, dim=len(local32), inputs=[meshes.meshes[0].id, bare_points, cfg.query_distance, bare_out],
                  device=args.device)
        wp.synchronize_device(args.device)

    bare()
    t_bare = timed(bare, repeat=5)

    # peers on the same points, in the object frame (Open3D is optional: the GPU machine lacks it)
    try:
        import open3d as o3d
    except ImportError as exc:
        o3d = None
        print(f"Open3D unavailable ({exc}); its row is skipped")
    sdf_o3d, t_o3d = None, None
    if o3d is not None:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))

        def open3d_sdf():
            local = np.einsum("tji,tkj->tki", rot_all[:, 0], kp_world - poses[:, None, 0, :3]).astype(np.float32)
            return scene.compute_signed_distance(o3d.core.Tensor(local.reshape(-1, 3))).numpy()

        sdf_o3d = open3d_sdf()
        t_o3d = timed(open3d_sdf, repeat=3)

    tm = trimesh.Trimesh(vertices, faces, process=False)
    local_all = np.einsum("tji,tkj->tki", rot_all[:, 0], kp_world - poses[:, None, 0, :3]).reshape(-1, 3)
    sub = local_all[rng.choice(len(local_all), size=min(args.trimesh_points, len(local_all)), replace=False)]
    t_trimesh = tuple(x * Q / len(sub) for x in timed(lambda: trimesh.proximity.signed_distance(tm, sub), repeat=1))

    dist = res.distance.reshape(-1)
    near = np.abs(sdf_o3d) < 0.004 if sdf_o3d is not None else np.abs(dist) < 0.004
    hit = res.object_id.reshape(-1) >= 0
    agree = np.abs(dist[hit] - sdf_o3d[hit]) if sdf_o3d is not None else np.zeros(1)
    cpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
    model = next((l.split(":", 1)[1].strip() for l in cpu.splitlines() if l.startswith("Model name")), platform.processor())
    print(f"machine: {model}, {os.cpu_count()} cores; Warp device {args.device}; object {obj_desc} ({len(faces)} triangles)")
    print(f"frames {T}, keypoints {K}, queries {Q}; within 4 mm of the surface: {near.mean():.1%}; "
          f"binary contacts/frame {res.binary.sum() / T:.1f}; |warp - open3d| where queried (d <= {cfg.query_distance * 1e3:.0f} mm) "
          f"max {agree.max():.2e} m")
    rows_out = [
        ("Warp engine, compute() end to end", t_engine),
        *([(f"Warp engine, compute() in {args.workers} processes (as replay --workers {args.workers})", t_workers)]
          if t_workers is not None else []),
        ("Warp engine, kernel only (1 launch/batch)", t_kernel),
        (f"bare Warp BVH query, {cfg.query_distance * 1e3:.0f} mm, no sign (reference)", t_bare),
        *([("Open3D compute_signed_distance", t_o3d)] if t_o3d is not None else []),
        (f"trimesh signed_distance (extrapolated from {len(sub)} queries)", t_trimesh),
    ]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.1f}; wall = best of 3 runs; CPU = process CPU time of all threads")
    print("\n| method | wall (s) | queries/s (wall) | frames/s (wall) | CPU (s) | time / engine (wall) | time / engine (CPU) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, (wall, cpu_s) in rows_out:
        cpu_time, cpu_ratio = ("-", "-") if np.isnan(cpu_s) else (f"{cpu_s:.4g}", f"{cpu_s / t_engine[1]:.1f}x")
        print(f"| {name} | {wall:.4g} | {Q / wall:.3g} | {T / wall:.3g} | {cpu_time} | "
              f"{wall / t_engine[0]:.2f}x | {cpu_ratio} |")
    if t_workers is not None:
        print(f"\nAll cores on both sides: Open3D (all threads) / Warp engine in {args.workers} processes = "
              + (f"{t_o3d[0] / t_workers[0]:.1f}x (wall)" if t_o3d is not None else "n/a (no Open3D)"))
    print("| MuJoCo native `tactile` sensor | - | - | - | - | - | not applicable to replayed keypoints (see docstring) |")


if __name__ == "__main__":
    main()
