"""Generate a keypoint layout from a declarative spec by projecting grids onto link surfaces.

    python -m fbi_data.layouts.generate keypoint_layouts/specs/shadow_456.spec.json [-o OUT.json]

Each grid point of a region is cast as a ray along ``-side`` (towards the link from the palm
side) onto the link's contact surface (``LinkGeometry.contact_surface``: collision geometry where the link has it); the first hit
is the keypoint, the hit face's normal its outward normal. For MANO the hit face also gives
the keypoint's face id and barycentric coordinates on the MANO mesh.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import trimesh

from fbi_data.hands import get_hand
from fbi_data.layouts.format import LAYOUT_DIR, Layout, adopt_reference, load_layout
from fbi_data.layouts.spec import GridSpec, LayoutSpec, RegionSpec, load_spec
from fbi_data.output import check_output_file

#: extra distance (m) outside the link's bounding box the rays start from
_RAY_START = 0.05


def link_surface(hand, link: str) -> trimesh.Trimesh:
    """Surface mesh of ``link`` in its link frame; ValueError when the hand lacks it."""
    links = hand.links
    if link not in links:
        raise ValueError(f"hand {hand.name!r} has no link {link!r}; links: {', '.join(links)}")
    # Keypoints sit on the surface that touches in simulation (collision geometry where the
    # link has it): replayed states come from MuJoCo's collision shapes, and a visual mesh lying
    # millimetres inside or outside them would miss or invent contacts.
    surf = links[link].contact_surface
    if surf is None:
        raise ValueError(f"hand {hand.name!r}: link {link!r} has no geometry to put keypoints on")
    return surf


def resolve_region(region: RegionSpec, surface: trimesh.Trimesh) -> RegionSpec:
    """Fill default u/v ranges from the surface extent along the region's axes."""
    proj = surface.vertices @ region.frame.T  # (V, 3) u, v, s
    u_range = region.u_range or [float(proj[:, 0].min()), float(proj[:, 0].max())]
    v_range = region.v_range or [float(proj[:, 1].min()), float(proj[:, 1].max())]
    return RegionSpec(region.id, region.name, region.link, region.side, region.u_axis, region.v_axis, u_range, v_range)


def grid_uv(region: RegionSpec, grid: GridSpec) -> tuple[np.ndarray, float]:
    """(N, 2) region-local grid points (m, lower-left origin) and the cell area (m^2)."""
    (u0, u1), (v0, v1) = region.u_range, region.v_range
    w, h = u1 - u0, v1 - v0
    mu, mv = grid.margin
    if 2 * mu >= w and grid.cols > 1 or 2 * mv >= h and grid.rows > 1:
        raise ValueError(f"grid {grid.region!r}: margins {grid.margin} leave no room in a {w:.4f} x {h:.4f} m region")
    us = np.linspace(mu, w - mu, grid.cols) if grid.cols > 1 else np.array([w / 2])
    vs = np.linspace(mv, h - mv, grid.rows) if grid.rows > 1 else np.array([h / 2])
    removed = {tuple(rc) for rc in grid.remove}
    pts = [(us[c], vs[r]) for r in range(grid.rows) for c in range(grid.cols) if (r, c) not in removed]
    pts += [tuple(p) for p in grid.add_uv]
    n_cells = max(grid.rows * grid.cols, 1)
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2), w * h / n_cells


def cast_uv(region: RegionSpec, surface: trimesh.Trimesh, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast region-local points onto the surface along -side; the first hit of each ray.

    Returns pos (N, 3) m and normal (N, 3) in the link frame (normals flipped towards the palm
    side), and the hit face index (N,) into ``surface.faces``, -1 (and NaN) where a ray misses.
    """
    frame = region.frame
    s_max = float((surface.vertices @ frame[2]).max())
    origins_plane = (uv + np.array([region.u_range[0], region.v_range[0]])) @ frame[:2]
    origins = origins_plane + (s_max + _RAY_START) * frame[2]
    dirs = np.tile(-frame[2], (len(uv), 1))
    locs, ray_idx, tri_idx = surface.ray.intersects_location(origins, dirs, multiple_hits=True)
    pos = np.full((len(uv), 3), np.nan)
    face = np.full(len(uv), -1, dtype=np.int64)
    best = np.full(len(uv), np.inf)
    for loc, r, t in zip(locs, ray_idx, tri_idx):
        d = float(np.dot(origins[r] - loc, frame[2]))
        if d < best[r]:
            best[r], pos[r], face[r] = d, loc, t
    normal = np.full((len(uv), 3), np.nan)
    hit = face >= 0
    normal[hit] = surface.face_normals[face[hit]]
    flip = hit & ((normal @ frame[2]) < 0)  # outward means towards the palm side
    normal[flip] *= -1
    return pos, normal, face


def project_uv(region: RegionSpec, surface: trimesh.Trimesh, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`cast_uv`, raising ValueError naming the region when a ray misses."""
    pos, normal, face = cast_uv(region, surface, uv)
    if np.any(face < 0):
        i = int(np.flatnonzero(face < 0)[0])
        raise ValueError(f"region {region.name!r} ({region.link}): the ray at uv={uv[i].round(4).tolist()} m misses the link surface; shrink the grid or ranges")
    return pos, normal, face


def generate_layout(spec: LayoutSpec, hand=None, reference: Layout | None = None) -> Layout:
    """Build the :class:`Layout` a spec describes (deterministic up to float noise).

    ``reference``: the stored layout this spec made before (its file). A result within
    ``REGEN_TOL`` of it is returned as the reference itself, stored values and hash, so the
    layout keeps its identity under library-level float noise (see ``format.adopt_reference``).
    """
    hand = hand if hand is not None else get_hand(spec.hand)
    regions = {}
    link_names: list[str] = []
    cols: dict[str, list] = {k: [] for k in ("link", "pos", "normal", "area", "region", "uv", "face", "bary")}
    for grid in spec.grids:
        reg0 = spec.region(grid.region)
        surface = link_surface(hand, reg0.link)
        reg = regions.setdefault(reg0.name, resolve_region(reg0, surface))
        uv, cell_area = grid_uv(reg, grid)
        if len(uv) == 0:
            continue
        pos, normal, face = project_uv(reg, surface, uv)
        # A grid cell seen along -side covers cell_area / cos(tilt) of the curved surface.
        cos = np.clip(np.abs(normal @ reg.frame[2]), 0.3, 1.0)
        if reg.link not in link_names:
            link_names.append(reg.link)
        face_ids, bary = _mano_faces(hand, reg.link, surface, face, pos)
        cols["link"] += [link_names.index(reg.link)] * len(uv)
        cols["pos"].append(pos)
        cols["normal"].append(normal)
        cols["area"].append(cell_area / cos)
        cols["region"] += [reg.id] * len(uv)
        cols["uv"].append(uv)
        cols["face"].append(face_ids)
        cols["bary"].append(bary)
    if not cols["pos"]:
        raise ValueError(f"spec {spec.name!r}: no keypoints (all grids empty)")
    k = len(cols["link"])
    used = {g.region for g in spec.grids}
    region_docs = [_region_doc(regions.get(r.name) or r) for r in spec.regions if r.name in used]
    resolved = LayoutSpec(spec.name, spec.hand, [regions.get(r.name, r) for r in spec.regions], spec.grids, spec.min_spacing, spec.description)
    generated = Layout(
        name=spec.name,
        hand=spec.hand,
        link_names=link_names,
        kp_link=np.asarray(cols["link"], dtype=np.int64),
        kp_pos_link=np.concatenate(cols["pos"]),
        kp_normal_link=np.concatenate(cols["normal"]),
        kp_area=np.concatenate(cols["area"]),
        kp_region=np.asarray(cols["region"], dtype=np.int64),
        kp_uv=np.concatenate(cols["uv"]),
        kp_id=np.arange(k, dtype=np.int64),
        kp_face=np.concatenate(cols["face"]),
        kp_bary=np.concatenate(cols["bary"]),
        regions=region_docs,
        min_spacing=spec.min_spacing,
        spec=resolved.to_json(inline_regions=True),
        hand_sha256=hand.identity.removeprefix("sha256:") if hand.identity.startswith("sha256:") else None,
    )
    return adopt_reference(generated, reference)


def _region_doc(r: RegionSpec) -> dict:
    return {
        "id": r.id,
        "name": r.name,
        "link": r.link,
        "side": r.side,
        "u_axis": r.u_axis,
        "v_axis": r.v_axis,
        "u_range": [round(x, 7) for x in r.u_range],
        "v_range": [round(x, 7) for x in r.v_range],
    }


def _mano_faces(hand, link: str, surface: trimesh.Trimesh, face: np.ndarray, pos: np.ndarray):
    """Global MANO face ids + barycentric coordinates of hits; (-1, zeros) for rigid hands."""
    if not hand.skinned:
        return np.full(len(face), -1, dtype=np.int64), np.zeros((len(face), 3))
    tri = surface.triangles[face]
    bary = trimesh.triangles.points_to_barycentric(tri, pos)
    return np.asarray(hand.link_face_ids[link])[face].astype(np.int64), bary


def _stored_layout(path: Path) -> Layout | None:
    """The layout file already at ``path`` (the reference a regeneration keeps), None if none loads."""
    if not path.is_file():
        return None
    try:
        return load_layout(path)
    except ValueError:  # a damaged or hand-edited file is no reference: it gets rewritten
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fbi_data.layouts.generate", description=__doc__.split("\n\n")[0])
    ap.add_argument("spec", nargs="+", help="spec file(s) (*.spec.json)")
    ap.add_argument("-o", "--out", help="output layout file (one spec only); default keypoint_layouts/<name>.json")
    ap.add_argument("--overwrite", action="store_true", help="replace existing layout files")
    args = ap.parse_args(argv)
    if args.out and len(args.spec) > 1:
        ap.error("--out takes one spec")
    specs = [load_spec(s) for s in args.spec]
    outs = [Path(args.out) if args.out else LAYOUT_DIR / f"{spec.name}.json" for spec in specs]
    built = []
    for spec, out in zip(specs, outs):
        reference = _stored_layout(out)
        layout = generate_layout(spec, reference=reference)
        if reference is not None and layout.hash == reference.hash:  # nothing to write: no --overwrite needed
            print(f"{out}: unchanged (the spec regenerates it within float tolerance), hash {layout.hash[:12]}")
            continue
        built.append((layout, out))
    for _, out in built:  # all refused before any is written
        check_output_file(out, args.overwrite)
    for layout, out in built:
        out.parent.mkdir(parents=True, exist_ok=True)
        layout.save(out)
        print(f"{out}: {layout.num_keypoints} keypoints on {len(layout.link_names)} links, hash {layout.hash[:12]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
