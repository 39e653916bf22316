"""Per-episode rigid scene: one Warp mesh (BVH) per body, in that body's frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

#: Segment id of static scene geometry (table); see docs/dataset-format.md.
SEGMENT_STATIC = -1
#: Segment id of the manipulated object.
SEGMENT_OBJECT = 0


@dataclass
class SceneMeshes:
    """Rigid bodies seen by the cameras, built once per episode.

    vertices / faces: host copies, ``vertices[b] (V_b, 3) m`` in body b's frame,
        ``faces[b] (F_b, 3) int32``.
    segment_ids: (B,) int16, 0 = object, 1 + i = hand link i, -1 = static scene.
    meshes: the Warp meshes (kept alive here), ``mesh_ids`` their (B,) uint64 ids.
    device: the Warp device every mesh lives on.
    bound_center, bound_radius: (B, 3) m body frame and (B,) m, a sphere holding
        each body (lets rays skip bodies they cannot hit before any BVH work).
    """

    vertices: list[np.ndarray]
    faces: list[np.ndarray]
    segment_ids: np.ndarray
    meshes: list[wp.Mesh]
    mesh_ids: wp.array
    device: wp.context.Device
    bound_center: np.ndarray
    bound_radius: np.ndarray

    @property
    def num_bodies(self) -> int:
        return len(self.meshes)

    @classmethod
    def build(cls, bodies, segment_ids, device=None) -> SceneMeshes:
        """Build BVHs for ``bodies = [(vertices (V, 3) m body frame, faces (F, 3)), ...]``.

        ``segment_ids`` gives one id per body (object 0, hand link i -> 1 + i,
        table -1). Body b's world pose is column b of ``body_poses`` later.
        """
        device = wp.get_device(device)
        bodies = list(bodies)
        segment_ids = np.asarray(segment_ids)
        if segment_ids.shape != (len(bodies),):
            raise ValueError(
                f"SceneMeshes.build: segment_ids has shape {segment_ids.shape}, expected ({len(bodies)},), one per body"
            )
        if len(bodies) == 0:
            raise ValueError("SceneMeshes.build: bodies is empty")
        if segment_ids.min() < SEGMENT_STATIC or segment_ids.max() > np.iinfo(np.int16).max:
            raise ValueError("SceneMeshes.build: segment_ids must be -1 (static), 0 (object) or 1 + link index")
        verts_host, faces_host, meshes = [], [], []
        for b, body in enumerate(bodies):
            try:
                v, f = body
            except (TypeError, ValueError):
                raise ValueError(f"SceneMeshes.build: bodies[{b}] must be a (vertices, faces) pair") from None
            v = np.ascontiguousarray(v, dtype=np.float32)
            f = np.ascontiguousarray(f, dtype=np.int32)
            if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
                raise ValueError(f"SceneMeshes.build: bodies[{b}] vertices have shape {v.shape}, expected (V>=3, 3)")
            if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
                raise ValueError(f"SceneMeshes.build: bodies[{b}] faces have shape {f.shape}, expected (F>=1, 3)")
            if f.min() < 0 or f.max() >= len(v):
                raise ValueError(f"SceneMeshes.build: bodies[{b}] faces index outside its {len(v)} vertices")
            verts_host.append(v)
            faces_host.append(f)
            meshes.append(
                wp.Mesh(
                    points=wp.array(v, dtype=wp.vec3, device=device),
                    indices=wp.array(f.reshape(-1), dtype=wp.int32, device=device),
                )
            )
        mesh_ids = wp.array(np.array([m.id for m in meshes], dtype=np.uint64), dtype=wp.uint64, device=device)
        center = np.stack([(v.min(0) + v.max(0)) / 2 for v in verts_host]).astype(np.float64)
        # padded so float32 round-off in the kernel's sphere test never culls a real hit
        radius = np.array([np.linalg.norm(v - c, axis=1).max() for v, c in zip(verts_host, center)]) * (1 + 1e-4) + 1e-6
        return cls(verts_host, faces_host, segment_ids.astype(np.int16), meshes, mesh_ids, device, center, radius)
