"""Automatic dense layouts for any MJCF / URDF hand: ``fbi-data layout auto``.

For each chosen link (default: the palm and every link below it) the layout gets one region on the
link's contact-facing side and a square grid of about ``pitch`` spacing on it:

- **contact-facing side**: where a held object touches. For the palm, the palm normal
  (``hands.geometry.palm_frame``); for every other link, the direction from the link towards a
  point above the palm (``PalmFrame.grasp_point``) with the hand half closed (``readable_pose``
  curl ``GRASP_CURL``), taken perpendicular to the link's long axis on elongated links. So finger
  pads face the palm and the thumb's pad faces the fingers, whatever the hand's joint conventions.
- **grid**: the link's collision surface projected along that side spans a rectangle (u across,
  v along the link's long axis); grid points ``pitch`` apart, centred in it, are cast onto the
  surface. Points whose ray misses the link or hits it at a grazing angle (normal more than
  ``MAX_TILT_DEG`` from the side) are left out, recorded as the grid's ``remove`` list.

The result is an ordinary spec (regions with explicit side / u / v vectors, grids), so the layout
is made by :func:`generate_layout`, validated like the shipped layouts, embeds its spec, and opens
in the browser editor.
"""

from __future__ import annotations

import numpy as np

from fbi_data.hands import get_hand
from fbi_data.layouts.config import AutoLayoutConfig
from fbi_data.layouts.format import Layout
from fbi_data.layouts.generate import cast_uv, generate_layout, grid_uv, link_surface, resolve_region
from fbi_data.layouts.spec import GridSpec, LayoutSpec, RegionSpec

#: curl of the half-closed pose at which each link's contact-facing side is found
GRASP_CURL = 0.5
#: deg, grid points whose surface normal is tilted further than this from the region's side are left out
MAX_TILT_DEG = 70.0
#: a link longer than this ratio of its second extent counts as elongated (its side is made perpendicular to it)
ELONGATED = 1.5
#: ``sides``: ``all`` (every collision surface of a link), ``contact`` (its contact-facing side)
SIDES = ("all", "contact")
#: deg, with ``sides="all"`` each of a link's six faces (contact side, back, across, along) keeps the points
#: within this of its direction (45 deg splits a box's faces and a capsule's round; a little more leaves no gaps)
ALL_SIDES_TILT_DEG = 55.0
#: region-name suffixes of the five faces besides the contact-facing side
_FACE_NAMES = (":back", ":across+", ":across-", ":along+", ":along-")


def _principal_axes(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) rows = principal axes of the vertex cloud (longest first) and their extents (3,) m."""
    c = vertices - vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    ext = np.ptp(c @ vt.T, axis=0)
    return vt, ext


def default_links(hand, palm: str) -> list[str]:
    """The palm and every link below it that has a contact surface (forearm and wrist are left out)."""
    from fbi_data.hands.geometry import links_above

    above = links_above(hand, palm)
    out = []
    for n in hand.link_names:
        if n not in above and hand.links[n].contact_surface is not None:
            out.append(n)
    return out


def contact_sides(hand, links: list[str], palm_normal=None) -> dict[str, np.ndarray]:
    """Unit contact-facing direction of each link, in its link frame (see module docstring)."""
    from fbi_data.hands.geometry import palm_frame

    palm = palm_frame(hand, normal=palm_normal)
    T_open = hand.link_transforms(hand.readable_pose(0.0))
    T_grasp = hand.link_transforms(hand.readable_pose(GRASP_CURL))
    # the grasp point rides with the palm (a wrist joint may move it between the two poses)
    to_grasp = T_grasp[palm.link] @ np.linalg.inv(T_open[palm.link])
    target = to_grasp[:3, :3] @ palm.grasp_point() + to_grasp[:3, 3]
    sides = {}
    for n in links:
        R, p = T_grasp[n][:3, :3], T_grasp[n][:3, 3]
        if n == palm.link:
            d = T_open[n][:3, :3].T @ palm.normal
        else:
            verts = link_surface(hand, n).vertices
            d = R.T @ (target - (R @ verts.mean(axis=0) + p))
            axes, ext = _principal_axes(verts)
            if ext[0] > ELONGATED * max(ext[1], 1e-9):
                d -= (d @ axes[0]) * axes[0]
        norm = np.linalg.norm(d)
        if norm < 1e-9:
            raise ValueError(f"hand {hand.name!r}: link {n!r} has no contact-facing side (it sits on the grasp point)")
        sides[n] = d / norm
    return sides


def _region_axes(side: np.ndarray, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """u (across) and v (along the link's long axis) perpendicular to ``side``."""
    axes, _ = _principal_axes(verts)
    long = next((a - (a @ side) * side for a in axes if np.linalg.norm(a - (a @ side) * side) > 0.3), None)
    v = long / np.linalg.norm(long)
    u = np.cross(v, side)
    return u / np.linalg.norm(u), v


def auto_spec(hand_name: str, pitch: float = AutoLayoutConfig.pitch, links: list[str] | None = None, palm_normal=None,
              name: str | None = None, hand=None, sides: str = AutoLayoutConfig.sides) -> LayoutSpec:
    """The spec of a dense layout on ``hand_name`` (a registered hand or an MJCF / URDF path); ``sides``:
    ``all`` covers each link's whole collision surface, ``contact`` its contact-facing side only."""
    from scipy.spatial import cKDTree

    from fbi_data.hands.geometry import palm_link

    if not pitch > 0:
        raise ValueError(f"pitch must be a positive length in m, got {pitch!r}")
    if sides not in SIDES:
        raise ValueError(f"sides must be one of {', '.join(SIDES)}, got {sides!r}")
    hand = hand if hand is not None else get_hand(hand_name)
    palm = palm_link(hand)
    links = list(links) if links else default_links(hand, palm)
    unknown = [n for n in links if n not in hand.links]
    if unknown:
        raise ValueError(f"hand {hand.name!r} has no link(s) {', '.join(unknown)}; links: {', '.join(hand.link_names)}")
    contact = contact_sides(hand, links, palm_normal)
    min_spacing = round(0.9 * pitch, 7)
    regions, grids = [], []
    for n in links:
        surface = link_surface(hand, n)
        kept = np.zeros((0, 3))  # keypoints of this link's earlier regions
        side = contact[n]
        u, v = _region_axes(side, surface.vertices)
        faces = [("", side)] if sides == "contact" else [("", side), *zip(_FACE_NAMES, (-side, u, -u, v, -v))]
        for suffix, d in faces:
            du, dv = (u, v) if suffix == "" else _region_axes(d, surface.vertices)
            reg = resolve_region(RegionSpec(len(regions), n + suffix, n, _vec(d), _vec(du), _vec(dv)), surface)
            grid, pos = _grid(reg, surface, pitch, MAX_TILT_DEG if sides == "contact" else ALL_SIDES_TILT_DEG)
            if grid is None:
                continue  # nothing of this link faces that way (a tiny knuckle seen edge-on)
            if len(kept):  # where two faces' grids meet, keep the first's points
                near = cKDTree(kept).query(pos)[0] < min_spacing
                grid.remove += [[int(i // grid.cols), int(i % grid.cols)] for i in np.flatnonzero(near & _live(grid))]
                grid.remove.sort()
            live = _live(grid)
            if not live.any():
                continue
            kept = np.concatenate([kept, pos[live]])
            regions.append(reg)
            grids.append(grid)
    if not grids:
        raise ValueError(f"hand {hand.name!r}: no link surface faces the palm side; give --palm-normal")
    what = "its whole collision surface" if sides == "all" else "its contact-facing side"
    return LayoutSpec(name or f"auto_{pitch * 1e3:g}mm", hand_name, regions, grids, min_spacing=min_spacing,
                      description=f"fbi-data layout auto --pitch {pitch:g} --sides {sides}: a grid on {what} of each link")


def _grid(reg, surface, pitch: float, max_tilt_deg: float):
    """The grid of about ``pitch`` centred on ``reg``, without the points whose ray misses the link or
    meets it more than ``max_tilt_deg`` from the region's side; and the cast positions (N, 3) link frame.
    (None, None) when no point is left."""
    w, h = reg.u_range[1] - reg.u_range[0], reg.v_range[1] - reg.v_range[0]
    cols, rows = max(int(w // pitch), 1), max(int(h // pitch), 1)
    grid = GridSpec(reg.name, rows, cols, margin=[round((w - (cols - 1) * pitch) / 2, 7), round((h - (rows - 1) * pitch) / 2, 7)])
    if cols == 1 or rows == 1:  # a single row / column sits in the middle (grid_uv), no margin needed
        grid.margin = [grid.margin[0] if cols > 1 else 0.0, grid.margin[1] if rows > 1 else 0.0]
    uv, _ = grid_uv(reg, grid)
    pos, normal, face = cast_uv(reg, surface, uv)
    keep = (face >= 0) & (np.nan_to_num(normal @ reg.frame[2], nan=-1.0) >= np.cos(np.deg2rad(max_tilt_deg)))
    if not keep.any():
        return None, None
    grid.remove = [[int(i // cols), int(i % cols)] for i in np.flatnonzero(~keep)]
    return grid, np.nan_to_num(pos, nan=1e9)


def _live(grid) -> np.ndarray:
    """(rows * cols,) bool: the grid's points not in its ``remove`` list."""
    live = np.ones(grid.rows * grid.cols, dtype=bool)
    for r, c in grid.remove:
        live[r * grid.cols + c] = False
    return live


def _vec(a: np.ndarray) -> list[float]:
    return [round(float(x), 9) for x in a]


def auto_layout(hand_name: str, pitch: float = AutoLayoutConfig.pitch, links: list[str] | None = None, palm_normal=None,
                name: str | None = None, hand=None, sides: str = AutoLayoutConfig.sides) -> Layout:
    """A dense layout on any MJCF / URDF hand (see module docstring)."""
    hand = hand if hand is not None else get_hand(hand_name)
    return generate_layout(auto_spec(hand_name, pitch, links, palm_normal, name, hand, sides), hand)


def coverage(layout: Layout, reference: Layout, radius: float) -> float:
    """Fraction of ``reference``'s keypoints with a ``layout`` keypoint on the same link within ``radius`` m."""
    from scipy.spatial import cKDTree

    hit = 0
    for li, link in enumerate(reference.link_names):
        ref = reference.kp_pos_link[reference.kp_link == li]
        if link not in layout.link_names:
            continue
        mine = layout.kp_pos_link[layout.kp_link == layout.link_names.index(link)]
        d, _ = cKDTree(mine).query(ref)
        hit += int(np.sum(d <= radius))
    return hit / reference.num_keypoints
