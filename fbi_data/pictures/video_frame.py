"""The frames of ``inspect --video``: the panels of the frame picture, the static parts drawn once.

Matplotlib draws, once per episode, what every frame shares: the axes with their fixed limits, ticks and
titles, the tactile map's cells and labels, the colour bar and the legend. Each frame then starts from
those pixels and draws only what moves, with numpy (``fbi_data.pictures.raster``): the hand and object
triangles with a depth buffer, the keypoints in contact, the camera's points, the goal cloud, the flow
arrows, the tactile map's discs, and the two changing titles. Fonts are sized for 1280 x 720.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fbi_data.pictures.frame import VIEWS  # the views of ``inspect --png``
from fbi_data.pictures.raster import (
    Axes2Pixels,
    ClusteredMesh,
    disc_pixels,
    draw_discs,
    draw_triangles,
    figure_pixels,
    shaded_front_faces,
)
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

SIZE = (1280, 720)  # px
TITLE_PX = 20  # font sizes in px at 720p
LABEL_PX = 15
FLOW_GAIN = 5.0  # arrows: 5 x the motion to the next frame
MAX_ARROWS = 150


class VideoFrame:
    """Draws any frame of ``scene`` as a (720, 1280, 3) uint8 image: ``pixels(t)``."""

    def __init__(self, scene):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize
        from matplotlib.patches import Patch
        from matplotlib.ticker import FormatStrFormatter, MaxNLocator

        self.scene = s = scene
        a = s.arrays
        self.vmax = max(float(a["tactile_force"].max()), 1e-3)
        pts = np.concatenate([a["keypoints"].reshape(-1, 3), a["object_pose"][:, :3]])
        lo, hi = pts.min(0), pts.max(0)
        centre, half = (lo + hi) / 2, 0.55 * float((hi - lo).max()) + 0.02
        fig = plt.figure(figsize=(SIZE[0] / 80, SIZE[1] / 80), dpi=80)
        grid = fig.add_gridspec(2, 3, left=0.05, right=0.92, bottom=0.1, top=0.88, width_ratios=[1, 1, 1.25],
                                wspace=0.28, hspace=0.32)
        self.panels = []  # (view, Axes2Pixels of the scene panel, of the points panel)
        axes = []
        for col, (title, view) in enumerate(VIEWS.items()):
            pair = []
            for row, what in enumerate(("scene", "camera points and flow")):
                ax = fig.add_subplot(grid[row, col])
                c = view @ centre
                ax.set_xlim(c[0] - half, c[0] + half)
                ax.set_ylim(c[1] - half, c[1] + half)
                ax.set_aspect("equal")
                names = "xyz"
                ax.set_xlabel(f"{names[int(np.argmax(np.abs(view[0])))]} (m)", fontsize=11)
                ax.set_ylabel(f"{names[int(np.argmax(np.abs(view[1])))]} (m)", fontsize=11)
                for axis in (ax.xaxis, ax.yaxis):
                    axis.set_major_locator(MaxNLocator(3))
                    axis.set_major_formatter(FormatStrFormatter("%.2f"))
                ax.tick_params(labelsize=10)
                ax.set_title(f"{what}, {title.split(' ')[0]}", fontsize=12)
                pair.append(ax)
            axes.append((view, pair))
        self.tmap = store_map(s.attrs, a["tactile"].shape[1])
        self.map_ax = fig.add_subplot(grid[:, 2])
        draw_tactile_map(self.map_ax, self.tmap, np.tile(NO_CONTACT, (len(self.tmap.xy), 1)))
        cax = fig.add_axes([0.935, 0.3, 0.01, 0.45])
        fig.colorbar(ScalarMappable(Normalize(0, self.vmax), CONTACT_CMAP), cax=cax).set_label(
            "contact force (N)", fontsize=11)
        cax.tick_params(labelsize=10)
        legend = [Patch(color=NO_CONTACT, label="no contact"), Patch(color=OBJECT, label="object"),
                  Patch(color=HAND, label="hand"), Patch(color=HAND_POINTS, label="hand points"),
                  Patch(color=GOAL, label="goal cloud"), Patch(color=FLOW, label=f"flow x {FLOW_GAIN:g}")]
        fig.legend(handles=legend, loc="lower center", ncol=len(legend), fontsize=12, frameon=False)
        self.background = figure_pixels(fig)
        self.panels = [(view, Axes2Pixels.of(p[0]), Axes2Pixels.of(p[1])) for view, p in axes]
        m = Axes2Pixels.of(self.map_ax)
        self._map_box = m.box
        self._map_pix, self._map_kp = disc_pixels(m(self.tmap.xy), np.maximum(self.tmap.radius * m.scale - 1.0, 0.8))
        plt.close(fig)
        self._font = _font(TITLE_PX)
        self._small = _font(LABEL_PX)
        self._parts = self._clustered_parts(1.0 / self.panels[0][1].scale)  # cells of one pixel (m)

    def pixels(self, t: int) -> np.ndarray:
        """(720, 1280, 3) uint8: frame ``t``."""
        from PIL import Image, ImageDraw

        s, a = self.scene, self.scene.arrays
        img = self.background.copy()
        contact = a["tactile"][t].astype(bool)
        force = a["tactile_force"][t]
        kp_colors = force_colors(force, contact, self.vmax)
        parts = self._mesh_parts(t)
        arrows = []
        for view, scene_px, points_px in self.panels:
            self._draw_meshes(img, view, scene_px, parts, t)
            kp = a["keypoints"][t][contact] @ view.T
            order = np.argsort(kp[:, 2])
            draw_discs(img, scene_px.box, scene_px(kp[order, :2]), 4.0, kp_colors[contact][order], edge=(0, 0, 0))
            arrows += self._draw_points(img, view, points_px, t)
        m = self._map_pix
        img[m[:, 1], m[:, 0]] = np.round(255 * kp_colors[self._map_kp]).astype(np.uint8)
        picture = Image.fromarray(img)
        draw = ImageDraw.Draw(picture)
        for line in arrows:
            draw.line(line, fill=tuple(round(255 * c) for c in FLOW), width=1)
        note = "" if not s.notes else "  [" + "; ".join(s.notes) + "]"
        draw.text((SIZE[0] / 2, 8), f"{Path(s.store).name}   episode {s.episode} ({s.name})   frame {t} / "
                  f"{s.num_frames - 1}{note}", font=self._font, fill=(0, 0, 0), anchor="mt")
        c0, r0, c1, _ = self._map_box
        draw.text(((c0 + c1) / 2, r0 - 34), f"tactile map: {int(contact.sum())} of {len(contact)} in contact, "
                  f"max {float(force.max()):.2f} N", font=self._small, fill=(0, 0, 0), anchor="mb")
        return np.asarray(picture)

    def _clustered_parts(self, cell: float) -> list[tuple]:
        """The hand (without its forearm) and the object, clustered to ``cell`` (m): rigid parts in their own
        frame as ("link", link index, vertices, faces, colour) or ("object", None, ...), a skinned hand as
        ("skin", None, its ClusteredMesh, None, colour)."""
        s = self.scene
        parts = []
        if s.link_world is not None:
            for i, (name, mesh) in enumerate(s.link_meshes.items()):
                if "forearm" not in name:
                    c = ClusteredMesh(mesh.vertices, mesh.faces, cell)
                    parts.append(("link", i, c.vertices(np.asarray(mesh.vertices)), c.faces, HAND))
        elif s.skinned is not None:
            parts.append(("skin", None, ClusteredMesh(s.skinned[0][0], s.skinned[1], cell), None, HAND))
        if s.object_mesh is not None:
            c = ClusteredMesh(s.object_mesh.vertices, s.object_mesh.faces, cell)
            parts.append(("object", None, c.vertices(np.asarray(s.object_mesh.vertices)), c.faces, OBJECT))
        return parts

    def _mesh_parts(self, t: int) -> list[tuple[np.ndarray, np.ndarray, tuple]]:
        """[(vertices_world (n, 3) m, faces, colour)] of the clustered parts at frame ``t``."""
        from fbi_data.transforms import transform_points

        s, out = self.scene, []
        for kind, index, v, f, color in self._parts:
            if kind == "link":
                T = s.link_world[t, index]
                out.append((v @ T[:3, :3].T + T[:3, 3], f, color))
            elif kind == "skin":
                out.append((v.vertices(s.skinned[0][t]), v.faces, color))
            else:
                out.append((transform_points(s.arrays["object_pose"][t], v), f, color))
        return out

    def _draw_meshes(self, img, view, px: Axes2Pixels, parts, t: int) -> None:
        if not parts:  # nothing to pose: the keypoints stand for the hand
            kp = self.scene.arrays["keypoints"][t] @ view.T
            draw_discs(img, px.box, px(kp[:, :2]), 1.0, HAND_POINTS)
            return
        tris, colors = zip(*(shaded_front_faces(v, f, view, base) for v, f, base in parts))
        tri = np.concatenate(tris)
        tri_px = np.concatenate([px(tri[..., :2].reshape(-1, 2)).reshape(-1, 3, 2), tri[..., 2:]], axis=-1)
        draw_triangles(img, px.box, tri_px, np.concatenate(colors))

    def _draw_points(self, img, view, px: Axes2Pixels, t: int) -> list[list[tuple[float, float]]]:
        a = self.scene.arrays
        pts, seg = a["point_cloud"][t] @ view.T, a["point_segment"][t]
        colors = np.where(seg[:, None] == 0, OBJECT, np.where(seg[:, None] > 0, HAND_POINTS, NO_CONTACT))
        order = np.argsort(pts[:, 2])
        draw_discs(img, px.box, px(pts[order, :2]), 1.5, colors[order])
        goal = a["goal_point_cloud"][t]
        if np.any(goal):
            draw_discs(img, px.box, px((goal @ view.T)[:, :2]), 1.2, GOAL)
        flow = a["point_flow"][t] @ view.T
        moving = np.flatnonzero(np.linalg.norm(flow[:, :2], axis=1) > 1e-5)
        if not len(moving):
            return []
        pick = moving[np.linspace(0, len(moving) - 1, min(MAX_ARROWS, len(moving))).astype(int)]
        start = px(pts[pick, :2])
        end = px(pts[pick, :2] + FLOW_GAIN * flow[pick, :2])
        c0, r0, c1, r1 = px.box
        inside = ((start >= [c0, r0]) & (start < [c1, r1])).all(1)
        end = np.clip(end, [c0, r0], [c1 - 1, r1 - 1])
        return [[tuple(p), tuple(q)] for p, q in zip(start[inside], end[inside])]


def _font(size_px: int):
    from matplotlib import font_manager
    from PIL import ImageFont

    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size_px)
