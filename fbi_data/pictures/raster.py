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

    tri: (F, 3, 3) corners as (column px, row px, depth; larger is nearer). colors: (F, 3) in 0..1."""
    c0, r0, c1, r1 = box
    if len(tri) == 0:
        return
    lo = np.floor(tri[:, :, :2].min(1) - _COVER).astype(int)
    hi = np.ceil(tri[:, :, :2].max(1) + _COVER).astype(int)
    keep = (hi[:, 0] > c0) & (lo[:, 0] < c1) & (hi[:, 1] > r0) & (lo[:, 1] < r1)
    tri, colors, lo, hi = tri[keep], colors[keep], lo[keep], hi[keep]
    tri = tri.astype(np.float32)
    box_size = np.minimum(2 ** np.ceil(np.log2(np.maximum((hi - lo).max(1), 1))).astype(int), 256)  # px, power of 2
    pix_all, depth_all, face_all = [], [], []
    for s in np.unique(box_size):
        faces = np.flatnonzero(box_size == s)
        for chunk in np.array_split(faces, max(1, len(faces) * s * s // 2_000_000 + 1)):
            pix, depth, face = _cover(tri[chunk], lo[chunk], int(s))
            pix_all.append(pix)
            depth_all.append(depth)
            face_all.append(chunk[face])
    pix, depth, face = np.concatenate(pix_all), np.concatenate(depth_all), np.concatenate(face_all)
    inside = (pix[:, 0] >= c0) & (pix[:, 0] < c1) & (pix[:, 1] >= r0) & (pix[:, 1] < r1)
    pix, depth, face = pix[inside], depth[inside], face[inside]
    flat = pix[:, 1] * image.shape[1] + pix[:, 0]
    order = np.lexsort((depth, flat))  # per pixel, nearest last
    flat, face = flat[order], face[order]
    last = np.r_[flat[1:] != flat[:-1], True]
    image.reshape(-1, 3)[flat[last]] = np.round(255 * np.clip(colors[face[last]], 0, 1)).astype(np.uint8)


def _cover(tri: np.ndarray, lo: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels within ``_COVER`` of each triangle in its s x s box from ``lo``: (pixel (n, 2), depth (n,),
    triangle index (n,))."""
    g = np.arange(s)
    offs = np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)  # (s*s, 2) column, row
    pix = lo[:, None, :] + offs[None]  # (F, s*s, 2)
    p = (pix + 0.5).astype(np.float32)
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]

    def edge(u, v):  # signed distance (px) of the pixel centres to edge u -> v, positive on the inner side
        d = v - u
        n = np.linalg.norm(d, axis=1, keepdims=True)
        cross = d[:, None, 0] * (p[..., 1] - u[:, None, 1]) - d[:, None, 1] * (p[..., 0] - u[:, None, 0])
        return cross / np.maximum(n, 1e-9)

    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    sign = np.where(area >= 0, 1.0, -1.0)[:, None]
    e0, e1, e2 = sign * edge(b, c), sign * edge(c, a), sign * edge(a, b)
    inside = (e0 > -_COVER) & (e1 > -_COVER) & (e2 > -_COVER)
    face, k = np.nonzero(inside)
    return pix[face, k], tri[face, :, 2].mean(1), face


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
