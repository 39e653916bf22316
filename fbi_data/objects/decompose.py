"""Convex decomposition for MuJoCo collision (coacd), cached on disk by mesh hash."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import trimesh

#: coacd concavity threshold: 0.05 keeps tori/vases faithful with ~10-20 parts
COACD_THRESHOLD = 0.05


def cache_dir() -> Path:
    """``$FBI_CACHE_DIR`` or ``~/.cache/fbi_toolkit``."""
    return Path(os.environ.get("FBI_CACHE_DIR", Path.home() / ".cache" / "fbi_toolkit"))


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """Content hash of a mesh's float64 vertices and int64 faces."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def convex_decomposition(mesh: trimesh.Trimesh, threshold: float = COACD_THRESHOLD) -> tuple[list[trimesh.Trimesh], bool]:
    """Convex parts of ``mesh`` and whether they came from the cache.

    Convex meshes return their own hull. Others run coacd once; the parts are stored in
    ``cache_dir()/coacd/<hash>.npz`` and reused on later calls.
    """
    if mesh.is_convex:
        return [mesh.convex_hull], False
    key = f"{mesh_hash(mesh)}-{threshold:g}"
    path = cache_dir() / "coacd" / f"{key}.npz"
    if path.exists():
        data = np.load(path)
        n = int(data["num_parts"])
        return [trimesh.Trimesh(data[f"v{i}"], data[f"f{i}"]) for i in range(n)], True
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=threshold, seed=0)
    meshes = [trimesh.Trimesh(v, f) for v, f in parts]
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"num_parts": np.array(len(meshes))}
    for i, m in enumerate(meshes):
        arrays[f"v{i}"], arrays[f"f{i}"] = m.vertices, m.faces
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # atomic: a killed run never leaves a truncated cache entry
    return meshes, False
