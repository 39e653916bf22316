"""Shared helpers of the vision tests: devices, analytic meshes, a camera looking down."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
import warp as wp

from fbi_data.vision import CameraConfig

DEVICES = ["cpu"] + (["cuda"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    return request.param


def box_mesh(extents) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.box(extents=extents)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def sphere_mesh(radius: float, subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def static_poses(positions, num_frames: int = 1) -> np.ndarray:
    """(T, B, 7) identity-rotation poses at ``positions (B, 3)``."""
    poses = np.zeros((num_frames, len(positions), 7))
    poses[..., :3] = np.asarray(positions, dtype=np.float64)
    poses[..., 3] = 1.0
    return poses


def down_camera(height: float = 1.0, **kwargs) -> CameraConfig:
    """Camera on the +z axis at ``height`` m looking at the origin, image +v along world -y."""
    return CameraConfig(position=(0.0, 0.0, height), look_at=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                        near=0.05, **kwargs)


@pytest.fixture(scope="session")
def vis() -> SimpleNamespace:
    """The helpers above, for the test modules (conftest is not importable by name)."""
    return SimpleNamespace(box_mesh=box_mesh, sphere_mesh=sphere_mesh, static_poses=static_poses,
                           down_camera=down_camera, devices=DEVICES)
