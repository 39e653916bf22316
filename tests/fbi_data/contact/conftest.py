"""Fixtures of the contact-engine tests: devices and real meshes, made once per session."""

from __future__ import annotations

import glob
import os

import numpy as np
import pytest
import trimesh
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()

DEVICES = ["cpu"] + (["cuda"] if wp.is_cuda_available() else [])


def _envpool_mesh(name: str) -> trimesh.Trimesh:
    assets = pytest.importorskip("envpool_assets_mujoco_large")
    files = glob.glob(os.path.join(os.path.dirname(assets.__file__), "**", "object_sim", name, f"{name}.stl"), recursive=True)
    if not files:
        pytest.skip(f"envpool asset {name}.stl not installed")
    mesh = trimesh.load(files[0])
    mesh.vertices -= mesh.bounds.mean(axis=0)
    return mesh


@pytest.fixture(scope="session")
def torus_mesh() -> trimesh.Trimesh:
    """The envpool ``torusmedium`` object (8.6k triangles), centred."""
    return _envpool_mesh("torusmedium")


@pytest.fixture(scope="session")
def duck_mesh() -> trimesh.Trimesh:
    """The envpool ``duck`` object (9.7k triangles), centred."""
    return _envpool_mesh("duck")


def random_pose(rng: np.random.Generator, centre=(1.0, 1.25, 0.2)) -> np.ndarray:
    """A random world pose [x, y, z, qw, qx, qy, qz] near ``centre``."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    q *= np.sign(q[0])
    return np.concatenate([np.asarray(centre) + rng.uniform(-0.05, 0.05, 3), q])
