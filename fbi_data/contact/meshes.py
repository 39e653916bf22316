"""Object meshes prepared once per episode for the contact kernel."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import warp as wp


def box_mesh(half_extents: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Closed box centred at the origin, faces wound outward.

    Returns ``vertices (8, 3) m`` and ``faces (12, 3) int``. A table is a box whose top face is
    the table plane (e.g. half extents (0.5, 0.5, 0.02) posed 0.02 m below the table height).
    """
    hx, hy, hz = (float(h) for h in half_extents)
    if min(hx, hy, hz) <= 0:
        raise ValueError(f"box_mesh: half_extents must be > 0, got {half_extents!r}")
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    vertices = signs * np.array([hx, hy, hz])
    # vertex index = 4*(x>0) + 2*(y>0) + (z>0); two triangles per face, counter-clockwise seen from outside
    faces = np.array(
        [
            [0, 1, 3], [0, 3, 2],  # -x
            [4, 6, 7], [4, 7, 5],  # +x
            [0, 4, 5], [0, 5, 1],  # -y
            [2, 3, 7], [2, 7, 6],  # +y
            [0, 2, 6], [0, 6, 4],  # -z
            [1, 5, 7], [1, 7, 3],  # +z
        ],
        dtype=np.int32,
    )
    return vertices, faces


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def feature_pseudonormals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Angle-weighted pseudonormals (Baerentzen and Aanaes 2005) of every face's 7 features.

    Returns ``(F, 7, 3)`` unit vectors: row ``[face, vertex a, b, c, edge ab, ac, bc]``. The sign of
    ``dot(p - closest, pseudonormal of the closest feature)`` is the inside/outside test for closed,
    consistently (outward) wound meshes, also when the closest point is on an edge or a vertex.
    """
    tri = vertices[faces]  # (F, 3, 3)
    face_n = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    vertex_n = np.zeros_like(vertices)
    for i in range(3):
        e1 = _unit(tri[:, (i + 1) % 3] - tri[:, i])
        e2 = _unit(tri[:, (i + 2) % 3] - tri[:, i])
        angle = np.arccos(np.clip(np.sum(e1 * e2, axis=1), -1.0, 1.0))
        np.add.at(vertex_n, faces[:, i], angle[:, None] * face_n)
    pairs = ((0, 1), (0, 2), (1, 2))
    keys = np.concatenate([np.sort(faces[:, list(p)], axis=1) for p in pairs])
    _, edge_id = np.unique(keys, axis=0, return_inverse=True)
    edge_id = edge_id.reshape(-1)
    edge_n = np.zeros((edge_id.max() + 1, 3))
    np.add.at(edge_n, edge_id, np.tile(face_n, (3, 1)))
    edge_rows = _unit(edge_n)[edge_id].reshape(3, len(faces), 3).transpose(1, 0, 2)
    return np.concatenate([face_n[:, None], _unit(vertex_n)[faces], edge_rows], axis=1)


@dataclass
class ContactMeshes:
    """M closed, outward-wound triangle meshes, each in its own object frame, on one device.

    Build with :meth:`build`; pass to :func:`fbi_data.contact.compute` with ``obj_poses (T, M, 7)``.
    """

    device: str
    vertices: list[np.ndarray]
    """Per object ``(V_m, 3) m`` float64 vertices in the object frame (host copies)."""
    faces: list[np.ndarray]
    """Per object ``(F_m, 3)`` int32 vertex indices (host copies)."""
    meshes: list[wp.Mesh] = field(repr=False)
    """Warp BVH meshes (float32 points, winding-number support) used for the culled query."""
    mesh_ids: wp.array = field(repr=False)
    """``(M,)`` uint64 ids of :attr:`meshes`."""
    verts64: wp.array = field(repr=False)
    """``(sum V_m,)`` vec3d: all vertices, for the float64 closest-point refinement."""
    tris: wp.array = field(repr=False)
    """``(sum F_m,)`` vec3i: all faces with indices into :attr:`verts64`."""
    pseudonormals: wp.array = field(repr=False)
    """``(sum F_m, 7)`` vec3d: :func:`feature_pseudonormals` of every face, for the inside test."""
    face_offset: wp.array = field(repr=False)
    """``(M,)`` int32: index of object m's first face in :attr:`tris`."""

    @property
    def num_objects(self) -> int:
        return len(self.meshes)

    @classmethod
    def build(cls, objects: Sequence[tuple[np.ndarray, np.ndarray]], device: str = "cpu") -> ContactMeshes:
        """Prepare meshes ``[(vertices (V, 3) m, faces (F, 3) int), ...]``, one per object, on ``device``.

        Meshes must be closed and wound outward (the inside test is a winding number).
        """
        if len(objects) == 0:
            raise ValueError("ContactMeshes.build: objects is empty; pass at least one (vertices, faces) pair")
        device = str(wp.get_device(device))
        vertices, faces, meshes = [], [], []
        for m, item in enumerate(objects):
            if len(item) != 2:
                raise ValueError(f"ContactMeshes.build: objects[{m}] must be (vertices, faces)")
            v = np.asarray(item[0], dtype=np.float64)
            f = np.asarray(item[1])
            if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.all(np.isfinite(v)):
                raise ValueError(f"ContactMeshes.build: objects[{m}] vertices must be finite (V >= 4, 3), got {v.shape}")
            if f.ndim != 2 or f.shape[1] != 3 or len(f) < 4 or not np.issubdtype(f.dtype, np.integer):
                raise ValueError(f"ContactMeshes.build: objects[{m}] faces must be integer (F >= 4, 3), got {f.shape} {f.dtype}")
            if f.min() < 0 or f.max() >= len(v):
                raise ValueError(f"ContactMeshes.build: objects[{m}] faces index outside 0..{len(v) - 1}")
            f = f.astype(np.int32)
            vertices.append(v)
            faces.append(f)
            meshes.append(
                wp.Mesh(
                    points=wp.array(v.astype(np.float32), dtype=wp.vec3, device=device),
                    indices=wp.array(f.reshape(-1), dtype=wp.int32, device=device),
                    support_winding_number=True,
                )
            )
        v_offsets = np.cumsum([0] + [len(v) for v in vertices])[:-1]
        f_offsets = np.cumsum([0] + [len(f) for f in faces])[:-1]
        all_tris = np.concatenate([f + o for f, o in zip(faces, v_offsets)]).astype(np.int32)
        return cls(
            device=device,
            vertices=vertices,
            faces=faces,
            meshes=meshes,
            mesh_ids=wp.array(np.array([mesh.id for mesh in meshes], dtype=np.uint64), dtype=wp.uint64, device=device),
            verts64=wp.array(np.concatenate(vertices), dtype=wp.vec3d, device=device),
            tris=wp.array(all_tris, dtype=wp.vec3i, device=device),
            pseudonormals=wp.array(
                np.concatenate([feature_pseudonormals(v, f) for v, f in zip(vertices, faces)]), dtype=wp.vec3d, device=device
            ),
            face_offset=wp.array(f_offsets.astype(np.int32), dtype=wp.int32, device=device),
        )
