"""The viewer's 2D panels of an episode, tied to its frame: drawn once per episode, updated per frame in numpy.

- ``TimeSeries``: per-link contact (keypoints in contact, summed force in N), joint positions (rad) and
  actions over the episode, with a cursor at the current frame.
- ``MapPanel``: the per-link tactile map of ``inspect --png`` (``fbi_data.pictures.tactile_map``) coloured by
  the current frame's contact force.
- ``CameraPanel``: the stored point cloud seen from the replay's first camera, coloured by depth (m).
"""

from __future__ import annotations

import numpy as np

from fbi_data.pictures.raster import Axes2Pixels, disc_pixels, draw_discs, figure_pixels
from fbi_data.pictures.tactile_map import NO_CONTACT, draw_tactile_map, short_link_name, store_map

CURSOR = (0.85, 0.1, 0.1)
_DPI = 100


def _figure(width_px: int, height_px: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.figure(figsize=(width_px / _DPI, height_px / _DPI), dpi=_DPI)


def link_groups(scene) -> list[tuple[str, np.ndarray]]:
    """[(link name, keypoint indices)] in link order: from the store's own record of each keypoint's link
    (attributes ``keypoint_link``, ``link_names``), else from its layout; one group of every keypoint when
    neither is there."""
    K = scene.arrays["tactile"].shape[1]
    names, kp_link = scene.attrs.get("link_names"), scene.attrs.get("keypoint_link")
    if (names is None or kp_link is None or len(kp_link) != K) and scene.layout is not None \
            and scene.layout.num_keypoints == K:
        names, kp_link = scene.layout.link_names, scene.layout.kp_link
    if names is None or kp_link is None or len(kp_link) != K:
        return [("all keypoints", np.arange(K))]
    kp_link = np.asarray(kp_link)
    return [(short_link_name(str(names[k])), np.flatnonzero(kp_link == k)) for k in np.unique(kp_link)]


class TimeSeries:
    """The episode's time series as one picture; ``pixels(t)`` adds the cursor at frame ``t``."""

    def __init__(self, scene, width_px: int = 560, height_px: int = 620):
        import matplotlib.pyplot as plt

        a = scene.arrays
        T = scene.num_frames
        frames = np.arange(T)
        contact, force = a["tactile"].astype(bool), a["tactile_force"]
        groups = link_groups(scene)
        count = np.stack([contact[:, idx].sum(1) for _, idx in groups], 1)  # (T, L)
        link_force = np.stack([np.where(contact[:, idx], force[:, idx], 0.0).sum(1) for _, idx in groups], 1)
        touching = np.flatnonzero(count.any(0))
        fig = _figure(width_px, height_px)
        rows = [("contact", "keypoints in contact"), ("force", "contact force (N)"), ("state", "joint position (rad)"),
                ("action", "action")]
        rows = [r for r in rows if r[0] in ("contact", "force") or r[0] in a]
        axes = fig.subplots(len(rows), 1, sharex=True, gridspec_kw=dict(left=0.13, right=0.74, top=0.96,
                                                                         bottom=0.07, hspace=0.18))
        colors = plt.get_cmap("tab20")
        for ax, (key, label) in zip(axes, rows):
            if key in ("contact", "force"):
                values = count if key == "contact" else link_force
                for n, i in enumerate(touching):
                    ax.plot(frames, values[:, i], color=colors(n % 20), lw=1.4, label=groups[i][0])
                if not len(touching):
                    ax.text(0.5, 0.5, "no contact in this episode", transform=ax.transAxes, ha="center", fontsize=9)
            else:
                ax.plot(frames, a[key], lw=0.7)
            ax.set_ylabel(label, fontsize=9)
            ax.tick_params(labelsize=8)
            ax.grid(alpha=0.3)
        if len(touching):
            axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False,
                           title="link", title_fontsize=8)
        axes[-1].set_xlabel("frame", fontsize=9)
        axes[-1].set_xlim(0, max(T - 1, 1))
        self.background = figure_pixels(fig)
        top, bottom = Axes2Pixels.of(axes[0]), Axes2Pixels.of(axes[-1])
        self._column = lambda t: int(round(top(np.array([[t, 0.0]]))[0, 0]))
        self._rows = (top.box[1], bottom.box[3])
        plt.close(fig)

    def pixels(self, t: int) -> np.ndarray:
        img = self.background.copy()
        c = self._column(t)
        img[self._rows[0]:self._rows[1], max(c - 1, 0):c + 1] = np.round(255 * np.asarray(CURSOR)).astype(np.uint8)
        return img


class MapPanel:
    """The per-link tactile map; ``pixels(colors)`` paints the keypoints' discs ``colors`` (K, 3) in 0..1."""

    def __init__(self, scene, width_px: int = 560, height_px: int = 560):
        import matplotlib.pyplot as plt

        K = scene.arrays["tactile"].shape[1]
        tmap = store_map(scene.attrs, K)
        fig = _figure(width_px, height_px)
        ax = fig.add_axes([0.02, 0.02, 0.96, 0.96])
        draw_tactile_map(ax, tmap, np.tile(NO_CONTACT, (K, 1)))
        self.background = figure_pixels(fig)
        m = Axes2Pixels.of(ax)
        self._pix, self._kp = disc_pixels(m(tmap.xy), np.maximum(tmap.radius * m.scale - 1.0, 0.8))
        plt.close(fig)

    def pixels(self, colors: np.ndarray) -> np.ndarray:
        img = self.background.copy()
        img[self._pix[:, 1], self._pix[:, 0]] = np.round(255 * np.asarray(colors)[self._kp]).astype(np.uint8)
        return img


class CameraPanel:
    """The stored cloud from the replay's first camera: ``pixels(t)`` (H, W, 3), near points bright."""

    def __init__(self, scene, camera: dict, width_px: int = 360):
        from fbi_data.transforms import pose_to_matrix
        from fbi_data.vision.config import CameraConfig

        cam = CameraConfig.from_dict(camera, "the store's cameras attribute")
        self.size = (int(cam.width), int(cam.height))
        self.K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
        self.world_to_cam = np.linalg.inv(pose_to_matrix(cam.cam_to_world()))
        self.scene = scene
        uv, depth = self._project(scene.arrays["point_cloud"].reshape(-1, 3))
        W, H = self.size
        if len(depth):  # the part of the image the episode's points fall in, with a margin, 480 px wide
            lo, hi = np.percentile(uv, 0.5, axis=0), np.percentile(uv, 99.5, axis=0)
            pad = 0.1 * (hi - lo).max() + 4
            lo, hi = np.maximum(lo - pad, 0), np.minimum(hi + pad, [W, H])
            self.near, self.far = np.percentile(depth, [1, 99])
        else:
            lo, hi = np.zeros(2), np.array([W, H], float)
            self.near, self.far = cam.near, cam.far
        self.zoom = width_px / max(hi[0] - lo[0], 1.0)
        self.origin = lo
        self.out_size = (width_px, max(int(round((hi[1] - lo[1]) * self.zoom)), 1))
        self.radius = max(1.0, 0.9 * self.zoom)

    def _project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = pts @ self.world_to_cam[:3, :3].T + self.world_to_cam[:3, 3]
        p = p[p[:, 2] > 1e-6]
        uv = p @ self.K.T
        return uv[:, :2] / uv[:, 2:], p[:, 2]

    def pixels(self, t: int) -> np.ndarray:
        import matplotlib

        W, H = self.out_size
        img = np.full((H, W, 3), 20, np.uint8)
        uv, depth = self._project(self.scene.arrays["point_cloud"][t])
        uv = (uv - self.origin) * self.zoom
        order = np.argsort(-depth)  # far first, near on top
        x = np.clip((depth[order] - self.near) / max(self.far - self.near, 1e-6), 0, 1)
        colors = matplotlib.colormaps["turbo_r"](0.1 + 0.8 * x)[:, :3]
        draw_discs(img, (0, 0, W, H), uv[order], self.radius, colors)
        return img
