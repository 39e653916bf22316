"""Pixels drawn with numpy, for pictures that change every frame (``inspect --video``, the viewer's panels).

A matplotlib figure draws what stays (axes, ticks, labels, the tactile map's cells) once; these functions
draw what moves straight into its pixels: triangles with a depth buffer (``draw_triangles``), discs
(``draw_discs``), and ``Axes2Pixels`` maps an axes' data coordinates to the figure's pixel rows and columns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_COVER = 0.4  # px: a pixel centre this close to a triangle counts as covered, so small triangles leave no holes


@dataclass(frozen=True)
class Axes2Pixels:
    """The affine map from an axes' data coordinates (x, y) to (column, row) pixels of its figure, and the
    axes' pixel box (c0, r0, c1, r1) with rows counted from the top."""

    origin: np.ndarray
    """(2,) px: the (column, row) of data (0, 0)."""
    basis: np.ndarray
    """(2, 2) px per data unit: rows are the (column, row) steps of data x and y."""
    box: tuple[int, int, int, int]

    @classmethod
    def of(cls, ax) -> Axes2Pixels:
        """The map of a drawn matplotlib axes (limits fixed, linear scales)."""
        height = ax.figure.canvas.get_width_height()[1]
        p = ax.transData.transform(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
        p[:, 1] = height - p[:, 1]
        b = ax.get_window_extent()
        box = (int(np.ceil(b.x0)), int(np.ceil(height - b.y1)), int(np.floor(b.x1)), int(np.floor(height - b.y0)))
        return cls(origin=p[0], basis=np.stack([p[1] - p[0], p[2] - p[0]]), box=box)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) data -> (N, 2) float (column, row) px."""
        return self.origin + np.asarray(xy, float) @ self.basis

    @property
    def scale(self) -> float:
        """px per data unit along x (the axes are drawn with an equal aspect)."""
        return float(np.linalg.norm(self.basis[0]))


def draw_triangles(image: np.ndarray, box: tuple[int, int, int, int], tri: np.ndarray, colors: np.ndarray) -> None:
    """Fill triangles into ``image`` (H, W, 3) uint8 within ``box`` (c0, r0, c1, r1), nearest on top.

    tri: (F, 3, 3) corners as (column px, row px, depth; larger is nearer). colors: (F, 3) in 0..1. Each
    triangle is filled row by row between its edges (a pixel whose centre lies within ``_COVER`` px of it
    counts), at its mean depth; a depth buffer keeps the nearest triangle per pixel."""
    c0, r0, c1, r1 = box
    if len(tri) == 0:
        return
    order = np.argsort(tri[:, :, 2].mean(1))  # far to near: a pixel shows the last triangle covering it
    tri, colors = tri[order], colors[order]
    y_lo, y_hi = tri[:, :, 1].min(1), tri[:, :, 1].max(1)
    first = np.maximum(np.ceil(y_lo - _COVER - 0.5), r0).astype(int)
    last = np.minimum(np.floor(y_hi + _COVER - 0.5), r1 - 1).astype(int)
    face, row = _expand(first, last)
    y = np.clip(row + 0.5, y_lo[face], y_hi[face])  # rows just outside a corner take the corner's span
    x_lo, x_hi = np.full(len(face), np.inf), np.full(len(face), -np.inf)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        p, q = tri[face, i, :2], tri[face, j, :2]
        dy = q[:, 1] - p[:, 1]
        flat = np.abs(dy) < 1e-12
        u = np.where(flat, 0.0, (y - p[:, 1]) / np.where(flat, 1.0, dy))
        hit = (u >= 0) & (u <= 1) & (~flat | (np.abs(y - p[:, 1]) < 1e-9))
        for x in (p[:, 0] + u * (q[:, 0] - p[:, 0]), np.where(flat, q[:, 0], np.nan)):
            ok = hit & np.isfinite(x)
            x_lo = np.where(ok, np.minimum(x_lo, x), x_lo)
            x_hi = np.where(ok, np.maximum(x_hi, x), x_hi)
    start = np.maximum(np.ceil(x_lo - _COVER - 0.5), c0)
    stop = np.minimum(np.floor(x_hi + _COVER - 0.5), c1 - 1)
    good = np.isfinite(start) & np.isfinite(stop)
    span, col = _expand(start[good].astype(int), stop[good].astype(int))
    owner = face[good][span]
    width = c1 - c0
    top = np.full((r1 - r0) * width, -1)  # the depth buffer of the box: index of the nearest triangle
    np.maximum.at(top, (row[good][span] - r0) * width + col - c0, owner)
    shown = np.flatnonzero(top >= 0)
    rgb = np.round(255 * np.clip(colors[top[shown]], 0, 1)).astype(np.uint8)
    image[r0 + shown // width, c0 + shown % width] = rgb


def _expand(first: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges ``first[i]..last[i]`` (inclusive; empty where last < first): (range index, value) of every
    member."""
    n = np.maximum(last - first + 1, 0)
    owner = np.repeat(np.arange(len(n)), n)
    offset = np.arange(len(owner)) - np.repeat(np.cumsum(n) - n, n)
    return owner, first[owner] + offset


def shaded_front_faces(vertices: np.ndarray, faces: np.ndarray, view: np.ndarray,
                       base) -> tuple[np.ndarray, np.ndarray]:
    """The faces of a closed mesh facing a view (its back faces lie behind them), in view coordinates (F, 3, 3)
    (screen x, screen y, towards the viewer; ``view``: (3, 3) rows), and their colours (F, 3): ``base``
    shaded by how squarely they face the viewer."""
    tri = (np.asarray(vertices) @ view.T)[np.asarray(faces)]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    front = normal[:, 2] > 0
    tri, normal = tri[front], normal[front]
    shade = 0.55 + 0.45 * normal[:, 2] / np.maximum(np.linalg.norm(normal, axis=1), 1e-12)
    return tri, shade[:, None] * np.asarray(base, float)[None]


def disc_offsets(radius: float) -> np.ndarray:
    """(n, 2) integer (column, row) offsets of the pixels of a disc of ``radius`` px."""
    r = max(int(np.ceil(radius)), 0)
    g = np.arange(-r, r + 1)
    offs = np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    return offs[(offs ** 2).sum(1) <= max(radius, 0.5) ** 2]


def disc_pixels(centres: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pixel (n, 2) (column, row) of the discs and the disc (n,) it belongs to."""
    pix, owner = [], []
    for k, (c, r) in enumerate(zip(np.round(centres).astype(int), radii)):
        offs = disc_offsets(float(r))
        pix.append(c + offs)
        owner.append(np.full(len(offs), k))
    return np.concatenate(pix), np.concatenate(owner)


def draw_discs(image: np.ndarray, box: tuple[int, int, int, int], centres: np.ndarray, radius: float,
               colors: np.ndarray, edge: tuple[float, float, float] | None = None) -> None:
    """Discs of ``radius`` px at ``centres`` (N, 2) (column, row) px, ``colors`` (N, 3) or (3,) in 0..1, drawn
    in order (later on top) within ``box``; ``edge``: a one-pixel outline colour."""
    colors = np.broadcast_to(np.asarray(colors, float), (len(centres), 3))
    layers = [(disc_offsets(radius + 1), np.broadcast_to(np.asarray(edge, float), colors.shape))] if edge else []
    c = np.round(np.asarray(centres, float)).astype(int)
    c0, r0, c1, r1 = box
    for offs, col in layers + [(disc_offsets(radius), colors)]:
        pix = (c[:, None, :] + offs[None]).reshape(-1, 2)
        idx = np.repeat(np.arange(len(c)), len(offs))
        ok = (pix[:, 0] >= c0) & (pix[:, 0] < c1) & (pix[:, 1] >= r0) & (pix[:, 1] < r1)
        image[pix[ok, 1], pix[ok, 0]] = np.round(255 * np.clip(col[idx[ok]], 0, 1)).astype(np.uint8)


def figure_pixels(fig) -> np.ndarray:
    """(H, W, 3) uint8 of a matplotlib figure (drawn now)."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


class ClusteredMesh:
    """A mesh drawn at a pixel size: vertices closer than ``cell`` (m, in the pose given) merged into their mean
    (vertex clustering), faces that collapse dropped. ``vertices(v)`` moves the merged vertices with a new pose
    ``v`` (n, 3) of the original ones; ``faces`` (m, 3) index them."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cell: float):
        keys = np.floor(np.asarray(vertices, float) / cell).astype(np.int64)
        _, self.labels = np.unique(keys, axis=0, return_inverse=True)
        self.labels = self.labels.ravel()
        self.count = np.bincount(self.labels).astype(float)
        f = self.labels[np.asarray(faces)]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        self.faces = np.unique(np.sort(f, axis=1), axis=0, return_index=True)[1]
        self.faces = f[np.sort(self.faces)]  # one of each, with its original winding (front faces stay front)

    def vertices(self, v: np.ndarray) -> np.ndarray:
        n = len(self.count)
        return np.stack([np.bincount(self.labels, v[:, i], n) for i in range(3)], 1) / self.count[:, None]
