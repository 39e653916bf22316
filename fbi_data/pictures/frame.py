"""The picture of one stored frame: the posed scene from two sides, the camera's points, and the tactile map.

Left, two orthographic views along world axes (top: looking down -z; side: looking along +y): the
hand and object meshes drawn with a painter's algorithm (matplotlib Agg, no OpenGL) and the keypoints
in contact on top, coloured by force; below them the same views of the stored point cloud (object
orange, hand blue-grey), its ground-truth flow to the next frame as arrows, and the goal cloud in green.
Right, the per-link tactile map (``fbi_data.pictures.tactile_map``) with the same force colours:
grey is no contact, cyan light contact, magenta the episode's strongest. ``inspect --png`` draws one
frame, ``inspect --video`` every frame of an episode with the same figure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fbi_data.episode_scene import EpisodeScene
from fbi_data.pictures.raster import shaded_front_faces
from fbi_data.pictures.tactile_map import (
    CONTACT_CMAP,
    FLOW,
    GOAL,
    HAND,
    HAND_POINTS,
    NO_CONTACT,
    OBJECT,
    draw_tactile_map,
    force_colors,
    store_map,
)

#: view rows: screen right, screen up, towards the viewer (world frame)
VIEWS = {
    "top (looking down -z)": np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
    "side (looking along +y)": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),
}
FIGSIZE = (16.0, 9.0)  # inches; 1600 x 900 at dpi 100, 1280 x 720 at dpi 80 (the video)


class FramePicture:
    """One figure drawing any frame of ``scene``; ``draw(t)`` redraws it, ``rgb()`` returns the pixels."""

    def __init__(self, scene: EpisodeScene, dpi: int = 100, max_arrows: int = 150):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.scene, self.dpi, self.max_arrows = scene, dpi, max_arrows
        a = scene.arrays
        self.vmax = max(float(a["tactile_force"].max()), 1e-3)
        self.tmap = store_map(scene.attrs, a["tactile"].shape[1])
        # limits: every frame's keypoints and object, so the views do not jump while the episode plays
        pts = np.concatenate([a["keypoints"].reshape(-1, 3), a["object_pose"][:, :3]])
        lo, hi = pts.min(0), pts.max(0)
        self.centre, self.half = (lo + hi) / 2, 0.55 * float((hi - lo).max()) + 0.02
        self.fig = plt.figure(figsize=FIGSIZE, dpi=dpi)

    def draw(self, t: int):
        """Draw frame ``t``; returns the figure."""
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize
        from matplotlib.patches import Patch

        fig, s, a = self.fig, self.scene, self.scene.arrays
        fig.clf()
        contact = a["tactile"][t].astype(bool)
        force = a["tactile_force"][t]
        kp_colors = force_colors(force, contact, self.vmax)
        grid = fig.add_gridspec(2, 3, left=0.04, right=0.93, bottom=0.07, top=0.9, width_ratios=[1, 1, 1.25],
                                wspace=0.22, hspace=0.25)
        for col, (title, view) in enumerate(VIEWS.items()):
            ax = fig.add_subplot(grid[0, col])
            self._draw_meshes(ax, view, t)
            kp = a["keypoints"][t][contact] @ view.T
            ax.scatter(kp[:, 0], kp[:, 1], s=22, c=kp_colors[contact], edgecolors="k", linewidths=0.4, zorder=5)
            self._axes(ax, view, f"scene, {title}")
            ax = fig.add_subplot(grid[1, col])
            self._draw_points(ax, view, t)
            self._axes(ax, view, f"camera points, flow and goal, {title}")
        ax = fig.add_subplot(grid[:, 2])
        draw_tactile_map(ax, self.tmap, kp_colors)
        ax.set_title(f"tactile map: {int(contact.sum())} of {len(contact)} keypoints in contact, "
                     f"max {float(force.max()):.2f} N", fontsize=10)
        cax = fig.add_axes([0.945, 0.3, 0.008, 0.4])
        fig.colorbar(ScalarMappable(Normalize(0, self.vmax), CONTACT_CMAP), cax=cax, label="contact force (N)")
        legend = [Patch(color=NO_CONTACT, label="no contact"), Patch(color=OBJECT, label="object"),
                  Patch(color=HAND, label="hand"), Patch(color=HAND_POINTS, label="hand points"),
                  Patch(color=GOAL, label="goal cloud"), Patch(color=FLOW, label="point flow")]
        fig.legend(handles=legend, loc="lower center", ncol=len(legend), fontsize=9, frameon=False)
        note = "" if not s.notes else "  [" + "; ".join(s.notes) + "]"
        fig.suptitle(f"{Path(s.store).name}  episode {s.episode} ({s.name})  frame {t}/{s.num_frames - 1}{note}",
                     fontsize=11)
        return fig

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 pixels of the last drawn frame."""
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        import matplotlib.pyplot as plt

        plt.close(self.fig)

    def _axes(self, ax, view: np.ndarray, title: str) -> None:
        from matplotlib.ticker import FormatStrFormatter, MaxNLocator

        c = view @ self.centre
        ax.set_xlim(c[0] - self.half, c[0] + self.half)
        ax.set_ylim(c[1] - self.half, c[1] + self.half)
        ax.set_aspect("equal")
        names = "xyz"
        ax.set_xlabel(f"{names[int(np.argmax(np.abs(view[0])))]} (m)", fontsize=8)
        ax.set_ylabel(f"{names[int(np.argmax(np.abs(view[1])))]} (m)", fontsize=8)
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(MaxNLocator(4))
            axis.set_major_formatter(FormatStrFormatter("%.2f"))
        ax.tick_params(labelsize=7)
        ax.set_title(title, fontsize=9)

    def _draw_meshes(self, ax, view: np.ndarray, t: int) -> None:
        from matplotlib.collections import PolyCollection

        s = self.scene
        tris, colors = [], []
        parts = [(v, f, HAND) for name, v, f in s.hand_meshes(t) if "forearm" not in name]
        obj = s.object_world(t)
        if obj is not None:
            parts.append((*obj, OBJECT))
        if not parts:  # nothing to pose: the keypoints stand for the hand
            kp = s.arrays["keypoints"][t] @ view.T
            ax.scatter(kp[:, 0], kp[:, 1], s=3, c=[HAND_POINTS], alpha=0.5)
            return
        for v, f, base in parts:
            tri, col = shaded_front_faces(v, f, view, base)  # (F, 3, 3) screen x, y, depth
            tris.append(tri)
            colors.append(col)
        tri, col = np.concatenate(tris), np.concatenate(colors)
        order = np.argsort(tri[:, :, 2].mean(1))  # far to near
        ax.add_collection(PolyCollection(tri[order, :, :2], closed=False, facecolors=col[order], edgecolors="none",
                                         antialiased=False))

    def _draw_points(self, ax, view: np.ndarray, t: int) -> None:
        a = self.scene.arrays
        pts, seg = a["point_cloud"][t] @ view.T, a["point_segment"][t]
        colors = np.where(seg[:, None] == 0, OBJECT, np.where(seg[:, None] > 0, HAND_POINTS, NO_CONTACT))
        order = np.argsort(pts[:, 2])
        ax.scatter(pts[order, 0], pts[order, 1], s=3, c=colors[order], linewidths=0)
        goal = a["goal_point_cloud"][t]
        if np.any(goal):
            g = goal @ view.T
            ax.scatter(g[:, 0], g[:, 1], s=3, c=[GOAL], linewidths=0, alpha=0.7)
        flow = a["point_flow"][t] @ view.T
        moving = np.flatnonzero(np.linalg.norm(flow[:, :2], axis=1) > 1e-5)
        if len(moving):
            pick = moving[np.linspace(0, len(moving) - 1, min(self.max_arrows, len(moving))).astype(int)]
            ax.quiver(pts[pick, 0], pts[pick, 1], flow[pick, 0], flow[pick, 1], color=FLOW, angles="xy",
                      scale_units="xy", scale=0.2, width=0.003)  # arrows 5x the motion to the next frame
            ax.text(0.02, 0.02, "flow arrows: 5 x the motion to the next frame", transform=ax.transAxes, fontsize=7)


def draw_frame(store: str | Path, episode: int, frame: int | None, png: str | Path,
               overwrite: bool = False) -> tuple[Path, int]:
    """Write the picture of one frame (default: the episode's frame with most contacts) to ``png``
    (``.png`` added when it has no suffix). An existing file is refused unless ``overwrite``; the
    file appears only once written. Returns the PNG path and the frame drawn."""
    from fbi_data.dataset import open_dataset
    from fbi_data.dataset.format import DatasetError
    from fbi_data.episode_scene import load_episode_scene
    from fbi_data.output import atomic_output

    png = Path(png)
    if not png.suffix:
        png = png.with_name(png.name + ".png")
    ds = open_dataset(store)
    if not 0 <= episode < ds.num_episodes:
        raise DatasetError(f"{store}: episode {episode} out of range (0..{ds.num_episodes - 1})")
    try:
        scene = load_episode_scene(ds, episode)
    except Exception as exc:  # noqa: BLE001 - a damaged chunk raises whatever its codec raises
        raise DatasetError(f"{store}: episode {episode} cannot be read ({type(exc).__name__}: {exc}); "
                           f"run fbi-data verify {store}") from None
    T = scene.num_frames
    if frame is None:
        frame = int(np.argmax(scene.arrays["tactile"].sum(axis=1)))
    if not 0 <= frame < T:
        raise DatasetError(f"{store}: frame {frame} out of range for episode {episode} (0..{T - 1})")
    picture = FramePicture(scene)
    try:
        picture.draw(frame)
        with atomic_output(png, overwrite) as tmp:
            picture.fig.savefig(tmp, dpi=picture.dpi, format=png.suffix[1:])
    finally:
        picture.close()
    return png, frame
