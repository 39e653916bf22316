"""Goal clouds: seeded samples of the object surface placed at the goal pose."""

from __future__ import annotations

import numpy as np
import trimesh

from fbi_data.transforms import transform_points


def sample_surface_points(vertices: np.ndarray, faces: np.ndarray, num_points: int, seed: int = 0) -> np.ndarray:
    """``num_points`` area-uniform samples ``(N, 3)`` on a mesh surface (its own frame, m), reproducible by seed."""
    return _surface_samples(_mesh(vertices, faces), num_points, [seed])[0]


def _mesh(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)


def _surface_samples(mesh: trimesh.Trimesh, num_points: int, seeds: list[int]) -> list[np.ndarray]:
    """One :func:`sample_surface_points` per seed on one mesh (its face areas computed once)."""
    return [np.asarray(trimesh.sample.sample_surface(mesh, int(num_points), seed=int(s))[0], dtype=np.float64)
            for s in seeds]


def goal_point_cloud(vertices: np.ndarray, faces: np.ndarray, goal_pose: np.ndarray | None, num_frames: int,
                     num_points: int, seed: int = 0) -> np.ndarray:
    """Object surface points at the goal pose, ``(T, Ng, 3) float32 m world``.

    goal_pose: (7,) or (T, 7) [x, y, z, qw, qx, qy, qz], or None (zeros, as the
    dataset stores an episode without goal). The same body-frame samples are
    used for every frame, so a fixed goal gives an identical cloud each frame.
    """
    return goal_point_clouds(vertices, faces, [goal_pose], [num_frames], num_points, [seed])


def goal_point_clouds(vertices: np.ndarray, faces: np.ndarray, goal_poses: list, lengths: list[int], num_points: int,
                      seeds: list[int]) -> np.ndarray:
    """:func:`goal_point_cloud` of episodes laid end to end, ``(sum(lengths), Ng, 3) float32 m``, each episode with
    its goal pose (or None) and seed, as if made alone: the mesh's areas once and one transform of all frames."""
    total = int(sum(lengths))
    out = np.zeros((total, num_points, 3), dtype=np.float32)
    poses, spans, with_goal = [], [], []
    for goal_pose, n, start, seed in zip(goal_poses, lengths, np.cumsum([0, *lengths[:-1]]), seeds, strict=True):
        if goal_pose is None or num_points == 0:
            continue
        goal_pose = np.asarray(goal_pose, dtype=np.float64)
        if goal_pose.shape == (7,):
            goal_pose = np.broadcast_to(goal_pose, (n, 7))
        if goal_pose.shape != (n, 7):
            raise ValueError(f"goal_pose: shape {goal_pose.shape}, expected (7,) or ({n}, 7)")
        poses.append(goal_pose)
        spans.append((int(start), int(n)))
        with_goal.append(seed)
    if not poses:
        return out
    local = _surface_samples(_mesh(vertices, faces), num_points, with_goal)
    for x, pose, (start, n) in zip(local, poses, spans, strict=True):
        if np.all(pose == pose[0]):  # the usual fixed goal: its cloud placed once, not once per frame
            out[start:start + n] = transform_points(pose[:1], x[None]).astype(np.float32)
        else:
            out[start:start + n] = transform_points(pose, np.broadcast_to(x, (n,) + x.shape)).astype(np.float32)
    return out
