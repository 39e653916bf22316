"""The flat tactile map of a keypoint layout, laid out per link, and the force colours of every picture.

Each region of the layout is drawn in its own region coordinates ``uv`` (m, the grid it was generated
on), so no two keypoints coincide; the regions of a link sit side by side in the link's cell. Cells are
arranged like an opened hand: one column per finger (the links below each child of the palm link in the
kinematic tree, ordered across the palm, headed by the finger's name in ``Hand.link_groups``, as the
replay summary names it), fingertips in the top row, the palm link's cell below all columns. Regions are turned so that ``v`` points towards the fingertips at the hand's zero pose.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

#: colours shared by every picture and the viewer (RGB in 0..1)
NO_CONTACT = (0.78, 0.78, 0.78)
OBJECT = (0.95, 0.55, 0.15)
HAND = (0.80, 0.78, 0.74)
HAND_POINTS = (0.45, 0.52, 0.62)
GOAL = (0.15, 0.62, 0.25)
FLOW = (0.10, 0.10, 0.10)
#: contact force colour map: cyan (light contact) to magenta (strong): neither grey nor orange
CONTACT_CMAP = "cool"

_GAP = 0.006  # m between regions and rows on the map
_COLUMN_GAP = 0.012  # m between fingers (room for the cell labels)


@dataclass
class TactileMap:
    """Positions of K keypoints on a flat map and the labelled cell of each link.

    xy: (K, 2) m. radius: (K,) m, a disc radius per keypoint that no other keypoint's disc overlaps.
    cells: [(label, x0, y0, x1, y1)] m, one per link. columns: [(label, x, y)] m, a finger's name above its column.
    """

    xy: np.ndarray
    radius: np.ndarray
    cells: list[tuple[str, float, float, float, float]]
    columns: list[tuple[str, float, float]] = field(default_factory=list)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        x0 = min(c[1] for c in self.cells) if self.cells else float(self.xy[:, 0].min())
        y0 = min(c[2] for c in self.cells) if self.cells else float(self.xy[:, 1].min())
        x1 = max(c[3] for c in self.cells) if self.cells else float(self.xy[:, 0].max())
        y1 = max(c[4] for c in self.cells) if self.cells else float(self.xy[:, 1].max())
        return x0, y0, x1, y1


def short_link_name(name: str) -> str:
    """``robot0:ffdistal`` -> ``ffdistal``."""
    return name.split(":")[-1].split("/")[-1]


def tactile_map(layout, hand=None) -> TactileMap:
    """The per-link flat map of ``layout`` (see the module docstring); ``hand`` defaults to the layout's."""
    from fbi_data.hands import get_hand
    from fbi_data.layouts.posing import keypoints_world

    hand = hand if hand is not None else get_hand(layout.hand)
    kp_flat, _ = keypoints_world(layout, hand.link_transforms(np.zeros(len(hand.joint_names))))
    ids, counts = np.unique(layout.kp_region, return_counts=True)
    palm_region = int(ids[np.argmax(counts)])
    palm_link = int(layout.kp_link[layout.kp_region == palm_region][0])
    palm_u, palm_v = _uv_axes(layout, kp_flat, palm_region)
    if (kp_flat[layout.kp_link != palm_link].mean(0) - kp_flat[layout.kp_link == palm_link].mean(0)) @ palm_v < 0:
        palm_v = -palm_v  # v points from the palm towards the fingers
        palm_u = -palm_u

    # each region in its own uv, turned to the palm's directions; a link's regions side by side
    xy = np.zeros((layout.num_keypoints, 2))
    cell_size: dict[int, tuple[float, float]] = {}
    for link in np.unique(layout.kp_link):
        x = 0.0
        height = 0.0
        for r in [int(r) for r in np.unique(layout.kp_region[layout.kp_link == link])]:
            m = layout.kp_region == r
            uv = layout.kp_uv[m].astype(float)
            du, dv = _uv_axes(layout, kp_flat, r)
            if du @ palm_u < 0:
                uv[:, 0] = -uv[:, 0]
            if dv @ palm_v < 0:
                uv[:, 1] = -uv[:, 1]
            uv -= uv.min(0)
            xy[m] = uv + [x, 0.0]
            x += uv[:, 0].max() + _GAP
            height = max(height, uv[:, 1].max())
        cell_size[int(link)] = (x - _GAP, height)

    # cells: one column per finger (ordered across the palm), fingertips on top, the palm link below
    chain, depth = _chains(layout, hand, palm_link)
    centre = {c: kp_flat[np.isin(layout.kp_link, [k for k, v in chain.items() if v == c])].mean(0) @ palm_u
              for c in set(chain.values())}
    columns = sorted(set(chain.values()), key=lambda c: centre[c])
    row_of = {k: max(depth[j] for j in chain if chain[j] == chain[k]) - depth[k] for k in chain}
    widths = [max(cell_size[k][0] for k in chain if chain[k] == c) for c in columns]
    n_rows = 1 + max(row_of.values(), default=-1)
    heights = [max((cell_size[k][1] for k in chain if row_of[k] == r), default=0.0) for r in range(n_rows)]
    label_h = 0.006  # m of room for a cell's label
    cells, heads = [], []
    palm_w, palm_h = cell_size[palm_link]
    fingers_w = sum(widths) + _COLUMN_GAP * max(len(widths) - 1, 0)
    y_top = palm_h + label_h + _GAP
    row_y = [y_top + sum(heights[r + 1:]) + (label_h + _GAP) * (n_rows - 1 - r) for r in range(n_rows)]
    x_col = np.cumsum([0.0] + [w + _COLUMN_GAP for w in widths])[:-1] + max(0.0, (palm_w - fingers_w) / 2)
    for col, c in enumerate(columns):
        links = [k for k in chain if chain[k] == c]
        names = [short_link_name(layout.link_names[k]) for k in links]
        prefix = os.path.commonprefix(names) if len(names) > 1 else ""
        top = row_y[min(row_of[k] for k in links)] + max(cell_size[k][1] for k in links if row_of[k] == min(
            row_of[j] for j in links))
        # the finger's name as the hand groups it (the replay summary's: index, not ff, on the Shadow)
        group = hand.link_groups.get(layout.link_names[links[0]]) or prefix.rstrip("_:") or names[0]
        heads.append((group, x_col[col] + widths[col] / 2, top + label_h + 0.002))
        for k, name in zip(links, names):
            w, h = cell_size[k]
            off = np.array([x_col[col] + (widths[col] - w) / 2, row_y[row_of[k]]])
            xy[layout.kp_link == k] += off
            cells.append((name[len(prefix):].lstrip("_") or name, off[0], off[1], off[0] + w, off[1] + h))
    off = np.array([max(0.0, (fingers_w - palm_w) / 2), 0.0])
    xy[layout.kp_link == palm_link] += off
    cells.append((short_link_name(layout.link_names[palm_link]), off[0], 0.0, off[0] + palm_w, palm_h))
    return TactileMap(xy=xy, radius=_disc_radius(xy), cells=cells, columns=heads)


def grid_map(num_keypoints: int) -> TactileMap:
    """A square grid of the keypoints in index order, for a store whose layout is not available."""
    cols = int(np.ceil(np.sqrt(num_keypoints)))
    idx = np.arange(num_keypoints)
    xy = np.stack([idx % cols, -(idx // cols)], axis=1) * 0.004
    return TactileMap(xy=xy, radius=np.full(num_keypoints, 0.0018), cells=[])


def store_map(attrs: dict, num_keypoints: int, stored=None) -> TactileMap:
    """The per-link map of a store's layout (its root ``attrs``; ``stored``: its ``store_hand`` when already
    found), or a grid when neither the layout nor its hand can be found."""
    from fbi_data.store_hand import store_hand

    stored = stored if stored is not None else store_hand(attrs)
    if stored.layout is None or stored.hand is None or stored.layout.num_keypoints != num_keypoints:
        return grid_map(num_keypoints)
    return tactile_map(stored.layout, stored.hand)


def _uv_axes(layout, kp_world: np.ndarray, region: int) -> tuple[np.ndarray, np.ndarray]:
    """World directions (unit) of increasing u and v of a region, fitted on its keypoints."""
    m = layout.kp_region == region
    uv = layout.kp_uv[m].astype(float)
    A = np.c_[uv - uv.mean(0), np.ones(m.sum())]
    coef = np.linalg.lstsq(A, kp_world[m], rcond=None)[0]  # rows: d/du, d/dv, offset
    out = []
    for axis in coef[:2]:
        n = np.linalg.norm(axis)
        out.append(axis / n if n > 1e-12 else np.zeros(3))
    return out[0], out[1]


def _chains(layout, hand, palm_link: int) -> tuple[dict[int, int], dict[int, int]]:
    """For every layout link but the palm's: its finger (the layout link nearest the palm on its branch
    of the kinematic tree) and its depth along that branch (layout links only)."""
    parent = _parents(hand)
    names = {n: i for i, n in enumerate(layout.link_names)}
    present = {int(k) for k in np.unique(layout.kp_link)}
    chain, depth = {}, {}
    for k in present - {palm_link}:
        path = []  # layout links from k up to (excluding) the palm link or the root
        node = layout.link_names[k]
        while node is not None and names.get(node) != palm_link:
            if node in names and names[node] in present:
                path.append(names[node])
            node = parent.get(node)
        chain[k], depth[k] = path[-1], len(path) - 1
    return chain, depth


def _parents(hand) -> dict[str, str | None]:
    """Link name -> parent link name in the hand's kinematic tree."""
    return hand.link_parents


def _disc_radius(xy: np.ndarray) -> np.ndarray:
    """(K,) 0.45 x each keypoint's nearest-neighbour distance on the map (at most 2 mm): discs never overlap."""
    from scipy.spatial import cKDTree

    if len(xy) < 2:
        return np.full(len(xy), 0.002)
    d, _ = cKDTree(xy).query(xy, k=2)
    return np.minimum(0.45 * d[:, 1], 0.002)


def force_colors(force: np.ndarray, contact: np.ndarray, vmax: float) -> np.ndarray:
    """(..., 3) RGB in 0..1: grey where ``contact`` is 0, else the contact colour map at force / vmax (N)."""
    import matplotlib

    cmap = matplotlib.colormaps[CONTACT_CMAP]
    rgb = cmap(np.clip(np.asarray(force, float) / max(vmax, 1e-9), 0.0, 1.0))[..., :3]
    return np.where(np.asarray(contact, bool)[..., None], rgb, NO_CONTACT)


def draw_tactile_map(ax, tmap: TactileMap, colors: np.ndarray, edge: np.ndarray | None = None, labels: bool = True) -> None:
    """Draw keypoints as discs of ``colors`` (K, 3) on ``ax``, with each link's cell outlined and labelled;
    ``edge`` (K, 3) colours the disc outlines (default a thin dark grey)."""
    from matplotlib.collections import EllipseCollection
    from matplotlib.patches import Rectangle

    for label, x0, y0, x1, y1 in tmap.cells:
        pad = 0.0015
        ax.add_patch(Rectangle((x0 - pad, y0 - pad), x1 - x0 + 2 * pad, y1 - y0 + 2 * pad, fill=False,
                               edgecolor="0.75", linewidth=0.6))
        if labels:
            ax.text((x0 + x1) / 2, y1 + pad + 0.0005, label, ha="center", va="bottom", fontsize=6, color="0.3")
    for label, x, y in tmap.columns if labels else []:
        ax.text(x, y, label, ha="center", va="bottom", fontsize=8, fontweight="bold", color="0.15")
    d = 2 * tmap.radius
    ax.add_collection(EllipseCollection(d, d, np.zeros_like(d), units="xy", offsets=tmap.xy,
                                        offset_transform=ax.transData, facecolors=colors,
                                        edgecolors="0.35" if edge is None else edge, linewidths=0.3))
    x0, y0, x1, y1 = tmap.extent
    ax.set_xlim(x0 - 0.004, x1 + 0.004)
    y1 = max([y1] + [y + 0.006 for _, _, y in tmap.columns])
    ax.set_ylim(y0 - 0.004, y1 + 0.006)
    ax.set_aspect("equal")
    ax.set_axis_off()
