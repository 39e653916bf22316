"""Check a layout against its hand: schema (done by the loader), links, on-surface error, spacing.

Rules (errors):
- every keypoint link exists on the hand and has a surface;
- every keypoint lies within ``SURFACE_TOL`` (0.2 mm) of its link's surface mesh;
- its normal points out of the surface (positive dot with the closest face's normal);
- keypoints of one link are at least the layout's ``min_spacing`` apart;
- region ids refer to the layout's regions; MANO keypoints: ``face``/``bary`` give ``pos``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from fbi_data.layouts.format import Layout, layout_from_json

SURFACE_TOL = 2e-4  # m


@dataclass
class LayoutReport:
    """Outcome of :func:`validate_layout`; ``ok`` when ``errors`` is empty."""

    errors: list[str] = field(default_factory=list)
    max_surface_error: float = 0.0  # m
    nn_spacing: np.ndarray | None = None  # (K,) m, distance to the nearest keypoint of the same link

    @property
    def ok(self) -> bool:
        return not self.errors


def spacing(layout: Layout) -> np.ndarray:
    """(K,) m distance from each keypoint to the nearest other keypoint on the same link (inf if alone)."""
    nn = np.full(layout.num_keypoints, np.inf)
    for li in range(len(layout.link_names)):
        idx = np.flatnonzero(layout.kp_link == li)
        if len(idx) > 1:
            d, _ = cKDTree(layout.kp_pos_link[idx]).query(layout.kp_pos_link[idx], k=2)
            nn[idx] = d[:, 1]
    return nn


def validate_layout(layout: Layout, hand=None, max_errors: int = 20) -> LayoutReport:
    """Validate ``layout`` against its hand (loaded by name when not given)."""
    from fbi_data.hands import get_hand

    report = LayoutReport()
    errs = report.errors
    try:
        hand = hand if hand is not None else get_hand(layout.hand)
    except KeyError as exc:
        errs.append(f"hand: {exc.args[0]}")
        return report
    region_ids = {r["id"] for r in layout.regions}
    bad_regions = sorted(set(layout.kp_region.tolist()) - region_ids) if region_ids else []
    if bad_regions:
        errs.append(f"keypoints refer to undefined region id(s) {bad_regions}")
    worst = 0.0
    for li, link in enumerate(layout.link_names):
        geom = hand.links.get(link)
        surface = None if geom is None else geom.contact_surface
        if surface is None:
            errs.append(f"link {link!r} is not a link with a surface on hand {layout.hand!r}")
            continue
        idx = np.flatnonzero(layout.kp_link == li)
        pts = layout.kp_pos_link[idx]
        _, dist, tri = trimesh.proximity.closest_point(surface, pts)
        worst = max(worst, float(dist.max()))
        for j in np.flatnonzero(dist > SURFACE_TOL)[:max_errors]:
            errs.append(f"keypoint id {layout.kp_id[idx[j]]} ({link}) is {dist[j] * 1e3:.3f} mm off the link surface (limit {SURFACE_TOL * 1e3:.1f} mm)")
        dots = np.einsum("ij,ij->i", surface.face_normals[tri], layout.kp_normal_link[idx])
        for j in np.flatnonzero(dots <= 0)[:max_errors]:
            errs.append(f"keypoint id {layout.kp_id[idx[j]]} ({link}): normal points into the surface")
    report.max_surface_error = worst
    nn = spacing(layout)
    report.nn_spacing = nn
    close = np.flatnonzero(nn < layout.min_spacing - 1e-9)
    for j in close[:max_errors]:
        errs.append(f"keypoint id {layout.kp_id[j]} ({layout.link_names[layout.kp_link[j]]}) is {nn[j] * 1e3:.2f} mm from a neighbour (min_spacing {layout.min_spacing * 1e3:.2f} mm)")
    if hand.skinned and np.any(layout.kp_face >= 0):
        errs += _check_mano_faces(layout, hand)
    return report


def _check_mano_faces(layout: Layout, hand) -> list[str]:
    """Keypoints with face + bary must reproduce their link-frame position on the rest mesh."""
    rest = hand.rest_link_frames()  # link -> (4, 4)
    verts = hand.rest_vertices()
    errs = []
    for k in np.flatnonzero(layout.kp_face >= 0):
        f = int(layout.kp_face[k])
        if not 0 <= f < len(hand.faces):
            errs.append(f"keypoint id {layout.kp_id[k]}: face {f} out of range (mesh has {len(hand.faces)} faces)")
            continue
        p_world = layout.kp_bary[k] @ verts[hand.faces[f]]
        T = rest[layout.link_names[layout.kp_link[k]]]
        p_link = T[:3, :3].T @ (p_world - T[:3, 3])
        if np.linalg.norm(p_link - layout.kp_pos_link[k]) > SURFACE_TOL:
            errs.append(f"keypoint id {layout.kp_id[k]}: face/bary point differs from pos by more than {SURFACE_TOL * 1e3:.1f} mm")
    return errs[:20]


def validate_file(path: str | Path, hand=None) -> tuple[Layout | None, LayoutReport]:
    """Load and validate a layout file; schema and hash problems become report errors."""
    path = Path(path)
    report = LayoutReport()
    if not path.exists():
        report.errors.append(f"{path}: file not found")
        return None, report
    if path.is_dir():
        report.errors.append(f"{path}: is a directory, not a layout .json file")
        return None, report
    try:
        doc = json.loads(path.read_text())
        layout = layout_from_json(doc, source=str(path))
    except (json.JSONDecodeError, ValueError) as exc:
        report.errors.append(str(exc))
        return None, report
    rep = validate_layout(layout, hand)
    if doc.get("hash") != layout.hash:
        rep.errors.insert(0, f"{path}: field 'hash' {str(doc.get('hash'))[:12]}... does not match the keypoints ({layout.hash[:12]}...)")
    if doc.get("num_keypoints", layout.num_keypoints) != layout.num_keypoints:
        rep.errors.insert(0, f"{path}: field 'num_keypoints' is {doc['num_keypoints']} but the file has {layout.num_keypoints} keypoints")
    return layout, rep
