"""Camera and vision configs: pose conventions, validation, pixel rectangles."""

from __future__ import annotations

import numpy as np
import pytest

from fbi_data.transforms import pose_to_matrix
from fbi_data.vision import CameraConfig, VisionConfig, pixel_rects


def test_look_at_pose_uses_opencv_axes():
    cam = CameraConfig(position=(0.0, -1.0, 0.0), look_at=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    m = pose_to_matrix(cam.cam_to_world())
    np.testing.assert_allclose(m[:3, 2], [0, 1, 0], atol=1e-12)  # z: viewing direction
    np.testing.assert_allclose(m[:3, 0], [1, 0, 0], atol=1e-12)  # x: right
    np.testing.assert_allclose(m[:3, 1], [0, 0, -1], atol=1e-12)  # y: down
    np.testing.assert_allclose(m[:3, 3], [0, -1, 0])
    explicit = CameraConfig(pose=tuple(cam.cam_to_world()))
    np.testing.assert_allclose(explicit.cam_to_world(), cam.cam_to_world())


def test_default_camera_is_kinect_nfov_binned_looking_at_the_palm():
    cam = CameraConfig()
    assert (cam.width, cam.height, cam.fx, cam.cx, cam.cy) == (320, 288, 252.0, 160.0, 144.0)
    full = CameraConfig.azure_kinect_nfov_unbinned()
    assert (full.width, full.height, full.fx, full.fy, full.cx, full.cy) == (640, 576, 504.0, 504.0, 320.0, 288.0)
    assert np.isclose(np.degrees(2 * np.arctan(full.width / 2 / full.fx)), 64.8, atol=0.1)
    m = pose_to_matrix(cam.cam_to_world())
    assert not cam.aimed and cam.position is None  # replay aims it; unaimed it looks at the Shadow's palm
    to_target = np.subtract(cam.target, cam.centre)
    np.testing.assert_allclose(m[:3, 2], to_target / np.linalg.norm(to_target), atol=1e-12)
    assert cam.near < np.linalg.norm(to_target) < cam.far
    assert cam.to_dict()["cam_to_world"] == pytest.approx(list(cam.cam_to_world()))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"width": 0}, "CameraConfig.width"),
        ({"fx": -1.0}, "CameraConfig.fx"),
        ({"near": 2.0, "far": 1.0}, "CameraConfig.near/far"),
        ({"position": (1.0, 0.55, 0.8), "look_at": (1.0, 0.55, 0.8)}, "CameraConfig.look_at"),
        ({"look_at": (1.0, 0.55, 0.8)}, "CameraConfig.position/look_at"),
        ({"up": (0.0, -0.35, 0.6)}, "CameraConfig.up"),
        ({"pose": (0, 0, 0, 0, 0, 0, 0)}, "CameraConfig.pose"),
        ({"depth_noise_std": -0.1}, "CameraConfig.depth_noise_std"),
    ],
)
def test_camera_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        CameraConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"num_points": 0}, "VisionConfig.num_points"),
        ({"crop_box_center": (0, 0, 0)}, "VisionConfig.crop_box_center/crop_box_size"),
        ({"crop_box_center": (0, 0, 0), "crop_box_size": (1, -1, 1)}, "VisionConfig.crop_box_size"),
        ({"frames_per_batch": 0}, "VisionConfig.frames_per_batch"),
        ({"num_points": 512, "max_candidates": 100}, "VisionConfig.max_candidates"),
    ],
)
def test_vision_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        VisionConfig(**kwargs)


def test_pixel_rects_cover_the_projected_box():
    cam = CameraConfig(position=(0, 0, 1.0), look_at=(0, 0, 0), up=(0, 1, 0), near=0.1)
    lo, hi = np.array([[-0.1, -0.05, 0.0]]), np.array([[0.1, 0.05, 0.2]])
    u0, v0, w, h = pixel_rects(cam, lo, hi)[0]
    # nearest face (z = 0.2, depth 0.8) gives the widest image: half-width 252 * 0.1 / 0.8 = 31.5 px
    assert u0 <= 160 - 31.5 and u0 + w >= 160 + 31.5 and w <= 66
    assert v0 <= 144 - 15.75 and v0 + h >= 144 + 15.75 and h <= 35
    behind = pixel_rects(cam, np.array([[-1, -1, -1.0]]), np.array([[1, 1, 2.0]]))[0]
    assert behind.tolist() == [0, 0, 320, 288]  # box reaches behind the camera: whole image
    assert pixel_rects(cam, np.full((2, 3), -np.inf), np.full((2, 3), np.inf)).tolist() == [[0, 0, 320, 288]] * 2


@pytest.mark.parametrize("toward", [(0.0, -0.5, 0.866), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)])
def test_an_aimed_camera_sees_every_point(toward):
    """aimed_at: the points' middle on the optical axis, every point in the image and beyond the near
    plane, from the given side; looking straight down the up axis is handled."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.08, 0.08, size=(200, 3)) + [0.3, -0.2, 0.1]
    cam = CameraConfig(width=160, height=144, fx=126.0, fy=126.0, cx=80.0, cy=72.0).aimed_at(points, toward)
    assert cam.aimed
    m = np.linalg.inv(pose_to_matrix(cam.cam_to_world()))
    local = points @ m[:3, :3].T + m[:3, 3]
    assert np.all(local[:, 2] > cam.near)
    u, v = cam.fx * local[:, 0] / local[:, 2] + cam.cx, cam.fy * local[:, 1] / local[:, 2] + cam.cy
    assert np.all((u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height))
    to_cam = np.subtract(cam.position, cam.look_at)
    np.testing.assert_allclose(to_cam / np.linalg.norm(to_cam), np.asarray(toward) / np.linalg.norm(toward), atol=1e-9)
