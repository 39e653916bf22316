"""Partial point clouds as depth cameras see them, with ground-truth flow and goal clouds.

Hidden surfaces are removed with Warp ray casts against per-body BVHs; clouds are
cropped, farthest-point sampled, and each point carries its body's segment id and
exact motion to the next frame. See ``render_point_clouds``.
"""

from fbi_data.vision.config import CameraConfig, VisionConfig
from fbi_data.vision.fps import FarthestPointSampler, farthest_point_sample
from fbi_data.vision.goal import goal_point_cloud, sample_surface_points
from fbi_data.vision.raycast import RayCaster, pixel_rects
from fbi_data.vision.render import PointCloudFrames, PointCloudRenderer, crop_boxes, render_point_clouds
from fbi_data.vision.scene import SEGMENT_OBJECT, SEGMENT_STATIC, SceneMeshes

__all__ = [
    "CameraConfig",
    "VisionConfig",
    "SceneMeshes",
    "SEGMENT_OBJECT",
    "SEGMENT_STATIC",
    "PointCloudFrames",
    "PointCloudRenderer",
    "FarthestPointSampler",
    "RayCaster",
    "render_point_clouds",
    "crop_boxes",
    "pixel_rects",
    "farthest_point_sample",
    "sample_surface_points",
    "goal_point_cloud",
]
