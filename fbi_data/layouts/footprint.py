"""Where each keypoint's taxel lies on its link: the samples of its contact footprint.

A keypoint stands for a taxel of area ``kp_area`` (a pitch x pitch cell of its grid) and reads the
object's nearest approach over it (``ContactConfig.taxel_footprint``): its centre and two rings of
samples, at half and the full radius ``sqrt(area / pi)``, laid on the link's collision surface. The
kernel builds each ring in the keypoint's tangent plane, its axis towards a neighbouring keypoint of
the same link (so the rings ride with the link), and lowers every sample along the normal by the drop
found here: how far the surface lies below the tangent plane there (a rounded link curves away from
it). A sample whose nearest surface point lies more than ``LATERAL_TOL`` to the side of it, or faces
more than ``MAX_TILT_DEG`` away, lies off the link (beyond the edge of a face) and is not read. The ring order is the kernel's (``fbi_data.contact.kernels``).
"""

from __future__ import annotations

import numpy as np
import trimesh

from fbi_data.contact.engine import FOOTPRINT_SAMPLES, Footprint
from fbi_data.contact.kernels import FOOTPRINT_RING

#: m, a sample whose nearest surface point lies further than this to its side is off the link (it would
#: stand in the air beside the link: beyond the edge of a face, or past a rounded end)
LATERAL_TOL = 1e-4
#: deg, a sample whose surface faces further than this from the keypoint's normal is off the link
MAX_TILT_DEG = 60.0
#: m, the drop that marks a sample off the link (above the kernel's NO_SAMPLE)
OFF_LINK = 2.0


def ring_offsets() -> tuple[np.ndarray, np.ndarray]:
    """(S,) angles (rad) and radius fractions of the ring samples, in the kernel's order."""
    s = np.arange(FOOTPRINT_SAMPLES)
    ring, j = s // FOOTPRINT_RING, s % FOOTPRINT_RING
    return 2 * np.pi * (j + 0.5 * ring) / FOOTPRINT_RING, 0.5 + 0.5 * ring


def footprints(layout, hand) -> Footprint:
    """The footprint of every keypoint of ``layout`` on ``hand`` (see module docstring); a skinned hand's
    keypoints (MANO: a deforming mesh), and a link's lone keypoint, read at their centres (radius 0)."""
    from fbi_data.layouts.generate import link_surface

    K = layout.num_keypoints
    radius = np.sqrt(np.asarray(layout.kp_area, dtype=np.float64) / np.pi)
    out = Footprint(np.zeros(K), np.full(K, -1), np.zeros((K, FOOTPRINT_SAMPLES)))
    if hand.skinned:
        return out
    angles, fractions = ring_offsets()
    for li, name in enumerate(layout.link_names):
        ids = np.flatnonzero(layout.kp_link == li)
        if len(ids) < 2:
            continue
        p, n = layout.kp_pos_link[ids], layout.kp_normal_link[ids]
        neighbour, e2 = _neighbours(p, n)
        has = neighbour >= 0
        e1 = np.cross(e2, n)
        r = radius[ids][:, None] * fractions[None]  # (k, S) m
        ring = (np.cos(angles)[None, :, None] * e1[:, None] + np.sin(angles)[None, :, None] * e2[:, None]) * r[..., None]
        plane = p[:, None] + ring  # (k, S, 3) the samples in the tangent plane
        # a fresh mesh: a cached search tree does not survive the pickling that takes a hand to a worker
        mesh = link_surface(hand, name)
        surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        q, _, tri = surface.nearest.on_surface(plane.reshape(-1, 3))
        q, tri = q.reshape(plane.shape), tri.reshape(plane.shape[:2])
        rel = q - plane
        drop = -np.einsum("ksi,ki->ks", rel, n)
        side = np.linalg.norm(rel + drop[..., None] * n[:, None], axis=-1)
        facing = np.einsum("ksi,ki->ks", surface.face_normals[tri], n) >= np.cos(np.deg2rad(MAX_TILT_DEG))
        on_link = (side <= LATERAL_TOL) & facing
        out.radius[ids[has]] = radius[ids[has]]
        out.neighbour[ids[has]] = ids[neighbour[has]]
        out.drop[ids] = np.where(on_link, drop, OFF_LINK)
    return out


def _neighbours(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point, the nearest other point whose offset lies mostly in its tangent plane (index, -1
    for none) and the unit tangent towards it (k, 3)."""
    from scipy.spatial import cKDTree

    k = min(len(p), 9)
    dist, idx = cKDTree(p).query(p, k=k)
    nb = np.full(len(p), -1)
    axis = np.zeros_like(p)
    for i in range(len(p)):
        for d, j in zip(dist[i, 1:], idx[i, 1:]):
            t = p[j] - p[i]
            t = t - (t @ n[i]) * n[i]
            if d > 0 and np.linalg.norm(t) > 0.7 * d:
                nb[i], axis[i] = j, t / np.linalg.norm(t)
                break
    return nb, axis
