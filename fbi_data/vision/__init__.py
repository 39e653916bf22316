"""Partial point clouds as depth cameras see them, with ground-truth flow and goal clouds.

Hidden surfaces are removed with Warp ray casts against per-body BVHs; clouds are
cropped, farthest-point sampled, and each point carries its body's segment id and
exact motion to the next frame. See ``render_point_clouds``. The configs import
lightly; the rest (Warp, torch) on first use.
"""

from fbi_data.lazy import lazy_exports
from fbi_data.vision.config import CameraConfig, VisionConfig

__getattr__, __dir__ = lazy_exports(__name__, {
    "SceneMeshes": "fbi_data.vision.scene",
    "SEGMENT_OBJECT": "fbi_data.vision.scene",
    "SEGMENT_STATIC": "fbi_data.vision.scene",
    "PointCloudFrames": "fbi_data.vision.render",
    "PointCloudRenderer": "fbi_data.vision.render",
    "render_point_clouds": "fbi_data.vision.render",
    "crop_boxes": "fbi_data.vision.render",
    "RayCaster": "fbi_data.vision.raycast",
    "pixel_rects": "fbi_data.vision.raycast",
    "farthest_point_sample": "fbi_data.vision.fps",
    "FarthestPointSampler": "fbi_data.vision.fps",
    "sample_surface_points": "fbi_data.vision.goal",
    "goal_point_cloud": "fbi_data.vision.goal",
})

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
