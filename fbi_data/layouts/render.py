"""Render a layout to PNG: the hand in an open, slightly curled pose, keypoints coloured by region.

Two orthographic views side by side: the palm side (looking onto the palm) and a side view
(looking across the fingers, showing the curl). Meshes are drawn with a painter's algorithm
(matplotlib Agg, no OpenGL); keypoints hidden behind other geometry are drawn faintly.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import trimesh
from matplotlib.collections import PolyCollection

from fbi_data.layouts.format import Layout
from fbi_data.layouts.posing import keypoints_world


def region_colors(region_ids: np.ndarray) -> dict[int, tuple]:
    """A distinct colour per region id (tab20, cycled)."""
    cmap = plt.get_cmap("tab20")
    uniq = sorted({int(r) for r in region_ids})
    return {r: cmap(i % 20) for i, r in enumerate(uniq)}


def _view_frame(layout: Layout, transforms: dict[str, np.ndarray]) -> np.ndarray:
    """(3, 3) rows: screen-right, screen-up, towards-viewer, for the palm-side view.

    Towards-viewer is the mean world keypoint normal of the largest region (the palm), up is
    the direction from that region to the fingertips.
    """
    pos, nrm = keypoints_world(layout, transforms)
    regs, counts = np.unique(layout.kp_region, return_counts=True)
    big = layout.kp_region == regs[np.argmax(counts)]
    z = nrm[big].mean(0)
    z /= np.linalg.norm(z)
    up = pos[~big].mean(0) - pos[big].mean(0) if np.any(~big) else np.array([0, 0, 1.0])
    y = up - np.dot(up, z) * z
    y = y / np.linalg.norm(y) if np.linalg.norm(y) > 1e-9 else np.cross(z, [1.0, 0, 0])
    x = np.cross(y, z)
    return np.stack([x, y, z])


def _posed_mesh(hand, transforms) -> trimesh.Trimesh:
    meshes = []
    for name, T in transforms.items():
        geom = hand.links.get(name)
        surf = geom.surface if geom is not None else None
        if surf is None or "forearm" in name:
            continue
        m = surf.copy()
        m.apply_transform(T)
        meshes.append(m)
    return trimesh.util.concatenate(meshes)


def _draw(ax, mesh: trimesh.Trimesh, view: np.ndarray, kp: np.ndarray, kp_n: np.ndarray, colors, title: str, lim):
    v = mesh.vertices @ view.T
    tri = v[mesh.faces]
    depth = tri[:, :, 2].mean(1)
    order = np.argsort(depth)
    fn = mesh.face_normals @ view.T
    shade = 0.45 + 0.5 * np.clip(np.abs(fn[:, 2]), 0, 1)
    fc = np.stack([shade * 0.93, shade * 0.86, shade * 0.80, np.ones_like(shade)], 1)
    ax.add_collection(PolyCollection(tri[order, :, :2], facecolors=fc[order], edgecolors="none", antialiased=False))
    # visibility: a keypoint is visible if a ray towards the viewer leaves the mesh unhit
    origins = kp + 1e-4 * view[2]
    hits = mesh.ray.intersects_any(origins, np.tile(view[2], (len(kp), 1)))
    visible = ~hits & ((kp_n @ view[2]) > -0.05)
    p = kp @ view.T
    ax.scatter(p[~visible, 0], p[~visible, 1], s=4, c=colors[~visible], alpha=0.25, linewidths=0, zorder=3)
    ax.scatter(p[visible, 0], p[visible, 1], s=9, c=colors[visible], edgecolors="k", linewidths=0.2, zorder=4)
    ax.set_xlim(*lim[0])
    ax.set_ylim(*lim[1])
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])


def render_layout(layout: Layout, out: str | Path, hand=None, q: np.ndarray | None = None, dpi: int = 140) -> Path:
    """Write a PNG of ``layout`` on its hand (palm view + side view); returns the path."""
    from fbi_data.hands import get_hand

    hand = hand if hand is not None else get_hand(layout.hand)
    q = hand.readable_pose() if q is None else q
    transforms = hand.link_transforms(q)
    if hand.skinned and np.all(layout.kp_face >= 0):  # MANO: the skinned mesh itself
        pose = np.asarray(q).reshape(1, 16, 3)
        mesh = trimesh.Trimesh(hand.vertices(pose)[0].numpy(), hand.faces, process=False)
        kp, kp_n = (a[0].numpy() for a in hand.keypoints(layout, pose))
    else:
        kp, kp_n = keypoints_world(layout, transforms)
        mesh = _posed_mesh(hand, transforms)
    palm_view = _view_frame(layout, transforms)
    side_view = np.stack([-palm_view[2], palm_view[1], palm_view[0]])  # look across the fingers
    cmap = region_colors(layout.kp_region)
    colors = np.array([cmap[int(r)] for r in layout.kp_region])

    fig, axes = plt.subplots(1, 2, figsize=(11, 6.2), gridspec_kw={"width_ratios": [1.35, 1]})
    for ax, view, title in ((axes[0], palm_view, "palm side"), (axes[1], side_view, "side view")):
        p = kp @ view.T
        pad = 0.015
        lim = [(p[:, 0].min() - pad, p[:, 0].max() + pad), (p[:, 1].min() - pad, p[:, 1].max() + pad)]
        _draw(ax, mesh, view, kp, kp_n, colors, title, lim)
    handles = [plt.Line2D([], [], marker="o", ls="", color=cmap[r], label=layout.region_name(r)) for r in sorted(cmap)]
    fig.legend(handles=handles, loc="lower center", ncol=min(8, len(handles)), fontsize=7, frameon=False)
    fig.suptitle(f"{layout.name}: {layout.num_keypoints} keypoints on {layout.hand} ({len(layout.link_names)} links, {len(cmap)} regions)", fontsize=11)
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    out = Path(out)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
