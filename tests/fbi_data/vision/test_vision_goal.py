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
