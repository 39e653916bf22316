"""Goal clouds: seeded samples of the object surface placed at the goal pose."""

from __future__ import annotations

import numpy as np
import trimesh

from fbi_data.transforms import transform_points


def sample_surface_points(vertices: np.ndarray, faces: np.ndarray, num_points: int, seed: int = 0) -> np.ndarray:
    """``num_points`` area-uniform samples ``(N, 3)`` on a mesh surface (its own frame, m), reproducible by seed."""
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    points, _ = trimesh.sample.sample_surface(mesh, int(num_points), seed=int(seed))
    return np.asarray(points, dtype=np.float64)


def goal_point_cloud(vertices: np.ndarray, faces: np.ndarray, goal_pose: np.ndarray | None, num_frames: int,
                     num_points: int, seed: int = 0) -> np.ndarray:
    """Object surface points at the goal pose, ``(T, Ng, 3) float32 m world``.

    goal_pose: (7,) or (T, 7) [x, y, z, qw, qx, qy, qz], or None (zeros, as the
    dataset stores an episode without goal). The same body-frame samples are
    used for every frame, so a fixed goal gives an identical cloud each frame.
    """
    if goal_pose is None or num_points == 0:
        return np.zeros((num_frames, num_points, 3), dtype=np.float32)
    goal_pose = np.asarray(goal_pose, dtype=np.float64)
    if goal_pose.shape == (7,):
        goal_pose = np.broadcast_to(goal_pose, (num_frames, 7))
    if goal_pose.shape != (num_frames, 7):
        raise ValueError(f"goal_pose: shape {goal_pose.shape}, expected (7,) or ({num_frames}, 7)")
    local = sample_surface_points(vertices, faces, num_points, seed)
    return transform_points(goal_pose, np.broadcast_to(local, (num_frames,) + local.shape)).astype(np.float32)
