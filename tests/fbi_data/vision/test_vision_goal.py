"""Goal clouds: on the object surface at the goal pose, seeded, zeros without goal."""

from __future__ import annotations

import numpy as np
import trimesh

from fbi_data.transforms import quat_from_axis_angle, transform_points
from fbi_data.vision import SceneMeshes, VisionConfig, goal_point_cloud, render_point_clouds


def test_goal_cloud_on_object_surface_at_goal_pose(device, vis):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    mesh = trimesh.Trimesh(mesh.vertices * [1.0, 0.6, 0.4], mesh.faces)  # an ellipsoid: orientation matters
    goal = np.concatenate([[0.1, 0.2, 0.3], quat_from_axis_angle([0.0, 1.0, 1.0], 0.9)])
    scene = SceneMeshes.build([(mesh.vertices, mesh.faces)], [0], device=device)
    out = render_point_clouds(vis.static_poses([[0, 0, 0]], 3), scene, [vis.down_camera()],
                              VisionConfig(num_points=32, goal_points=256), goal_pose=goal, device=device)
    assert out.goal_points.shape == (3, 256, 3) and out.goal_points.dtype == np.float32
    np.testing.assert_array_equal(out.goal_points[0], out.goal_points[2])
    at_goal = trimesh.Trimesh(transform_points(goal, mesh.vertices), mesh.faces)
    _, dist, _ = trimesh.proximity.closest_point(at_goal, out.goal_points[0].astype(np.float64))
    assert dist.max() < 1e-6
    none = goal_point_cloud(mesh.vertices, mesh.faces, None, 3, 256)
    assert none.shape == (3, 256, 3) and not none.any()
    per_frame = goal_point_cloud(mesh.vertices, mesh.faces, np.stack([goal, goal]), 2, 16, seed=4)
    np.testing.assert_array_equal(per_frame, goal_point_cloud(mesh.vertices, mesh.faces, goal, 2, 16, seed=4))


def test_batched_goal_clouds_are_bitwise_each_episode_alone(vis):
    """Episodes laid end to end (fixed and per-frame goals, one without a goal) against the per-episode path
    the replay took before (a mesh, its samples and a transform per episode)."""
    import trimesh

    from fbi_data.transforms import transform_points
    from fbi_data.vision.goal import goal_point_clouds

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    rng = np.random.default_rng(2)
    lengths, seeds = [5, 3, 4, 6], [7, 8, 9, 10]
    q = rng.normal(size=(6, 4))
    goals = [np.r_[0.1, 0.0, 0.2, 1.0, 0, 0, 0], None, np.r_[0.0, 0.1, 0.3, 0.0, 1.0, 0, 0],
             np.concatenate([rng.normal(0, 0.1, (6, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)], 1)]
    batched = goal_point_clouds(mesh.vertices, mesh.faces, goals, lengths, 64, seeds)

    def alone(goal, n, seed):
        if goal is None:
            return np.zeros((n, 64, 3), np.float32)
        local, _ = trimesh.sample.sample_surface(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), 64, seed=seed)
        goal = np.broadcast_to(goal, (n, 7))
        return transform_points(goal, np.broadcast_to(local, (n,) + local.shape)).astype(np.float32)

    np.testing.assert_array_equal(batched, np.concatenate([alone(*a) for a in zip(goals, lengths, seeds)]))
    assert not batched[5:8].any() and batched[:5].any()
