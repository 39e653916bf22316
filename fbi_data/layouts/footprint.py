"""How far each keypoint's taxel reaches across its link: the radius of its contact footprint.

A keypoint stands for a taxel of area ``kp_area`` (a pitch x pitch cell of its grid), and reads the
object's nearest approach over a disc in its tangent plane (``ContactConfig.taxel_footprint``). The disc
is the taxel's own, ``sqrt(area / pi)``, only where the link is flat under it: on a rounded link, or near
the edge of a face, the tangent plane leaves the surface and a sample there would stand in the air beside
the link. So the radius is the largest of ``sqrt(area / pi)`` x ``FRACTIONS`` at which every point of a
ring of ``DIRECTIONS`` points in the tangent plane lies within ``FLAT_TOL`` of the link's collision surface
(0 where none does: the keypoint reads at its centre).
"""

from __future__ import annotations

import numpy as np
import trimesh

#: fractions of the taxel's disc radius tried, largest first
FRACTIONS = (1.0, 0.75, 0.5, 0.25)
#: directions around each keypoint at which the surface is tested
DIRECTIONS = 8
#: m, a ring point further than this from the link surface leaves the flat part of the link
FLAT_TOL = 1e-4


def footprint_radii(layout, hand) -> np.ndarray:
    """(K,) m, the footprint radius of each keypoint of ``layout`` on ``hand`` (see module docstring);
    a skinned hand's keypoints (MANO: a deforming mesh) read at their centres (0)."""
    from fbi_data.layouts.generate import link_surface

    full = np.sqrt(np.asarray(layout.kp_area, dtype=np.float64) / np.pi)
    out = np.zeros(layout.num_keypoints)
    if hand.skinned:
        return out
    angles = 2 * np.pi * np.arange(DIRECTIONS) / DIRECTIONS
    for li, name in enumerate(layout.link_names):
        ids = np.flatnonzero(layout.kp_link == li)
        if not len(ids):
            continue
        # a fresh mesh: a cached search tree does not survive the pickling that takes a hand to a worker
        mesh = link_surface(hand, name)
        surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        p, n = layout.kp_pos_link[ids], layout.kp_normal_link[ids]
        a = np.where(np.abs(n[:, :1]) > 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
        e1 = np.cross(n, a)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(n, e1)
        ring = np.cos(angles)[None, :, None] * e1[:, None] + np.sin(angles)[None, :, None] * e2[:, None]  # (k, D, 3)
        todo = np.ones(len(ids), dtype=bool)
        for f in FRACTIONS:
            if not todo.any():
                break
            pts = p[todo, None] + (f * full[ids][todo])[:, None, None] * ring[todo]
            _, dist, _ = surface.nearest.on_surface(pts.reshape(-1, 3))
            flat = np.all(dist.reshape(-1, DIRECTIONS) <= FLAT_TOL, axis=1)
            rows = np.flatnonzero(todo)[flat]
            out[ids[rows]] = f * full[ids[rows]]
            todo[rows] = False
    return out
