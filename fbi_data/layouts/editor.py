"""Browser editor for keypoint layouts (viser; runs offline on localhost).

``fbi-data layout edit NAME`` opens a page with the hand mesh in an adjustable pose (curl and
per-joint sliders), keypoints coloured by region, and a panel to pick a region (or click a link
in "select" mode), change its grid (rows, cols, margins), add a point where you click ("add"
mode) or remove the keypoint nearest the click ("remove" mode). Validation runs after every
edit; "Save" regenerates the layout from the edited spec and writes the layout file.

Edits live in the layout's embedded spec (``grids[].rows/cols/margin/remove/add_uv``), so a
saved file can always be regenerated and reviewed.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import trimesh

from fbi_data.hands import get_hand
from fbi_data.hands.base import READABLE_CURL
from fbi_data.layouts.format import Layout
from fbi_data.layouts.generate import generate_layout
from fbi_data.layouts.posing import joint_table, keypoints_world
from fbi_data.layouts.render import region_colors
from fbi_data.layouts.spec import GridSpec, spec_from_json
from fbi_data.layouts.validate import validate_layout
from fbi_data.page_server import serve_until_interrupted, start_server
from fbi_data.serve_config import ServeConfig
from fbi_data.transforms import matrix_to_quat

#: discs and clicks in units of the layout's keypoint spacing (a small hand's 2 mm grid gets small discs)
DISC, SELECTED_DISC, LIFT, CLICK = 0.6, 1.0, 0.4, 1.5


def keypoint_spacing(layout: Layout) -> float:
    """m, the median distance from a keypoint to its nearest neighbour on its link (the grid's pitch)."""
    from scipy.spatial import cKDTree

    d = []
    for li in np.unique(layout.kp_link):
        pts = layout.kp_pos_link[layout.kp_link == li]
        if len(pts) > 1:
            d.append(cKDTree(pts).query(pts, k=2)[0][:, 1])
    return float(np.median(np.concatenate(d))) if d else 0.004


class LayoutEditor:
    """A viser server editing one layout; ``save()`` writes ``save_path`` (default: the layout's file)."""

    def __init__(self, layout: Layout, host: str = ServeConfig.host, port: int = ServeConfig.port,
                 save_path: Path | None = None, hand=None):
        if not layout.spec:
            raise ValueError(f"layout {layout.name!r} has no embedded spec; regenerate it with `fbi-data layout generate`")
        self.hand = hand if hand is not None else get_hand(layout.hand)
        self.spec = spec_from_json(layout.spec, source=f"{layout.name}: spec")
        self.layout = layout
        self._stored = layout  # the file as loaded: regenerations that reproduce it keep its hash
        self.save_path = Path(save_path) if save_path else layout.path
        self._lock = threading.RLock()
        self.spacing = keypoint_spacing(layout)
        self.names, self.limits = joint_table(self.hand)
        self.q = self.hand.readable_pose()
        self.server = start_server(host, port)  # refuses pages of other origins
        self.port = self.server.get_port()
        self.status = ""
        self._build_gui()
        self._add_meshes()
        self._regenerate(initial=True)
        self._frame_camera()
        self.server.scene.on_click()(self._on_click)

    # --- GUI -----------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.add_markdown(f"**{self.layout.name}** on `{self.layout.hand}`")
        regions = [g.region for g in self.spec.grids]
        self.g_region = gui.add_dropdown("region", options=regions, initial_value=regions[0])
        g = self.spec.grid(regions[0])
        self.g_rows = gui.add_number("rows", initial_value=g.rows, min=0, max=60, step=1)
        self.g_cols = gui.add_number("cols", initial_value=g.cols, min=0, max=60, step=1)
        self.g_mu = gui.add_number("margin u (mm)", initial_value=g.margin[0] * 1e3, min=0.0, max=20.0, step=0.1)
        self.g_mv = gui.add_number("margin v (mm)", initial_value=g.margin[1] * 1e3, min=0.0, max=20.0, step=0.1)
        self.g_mode = gui.add_dropdown("click mode", options=["select link", "add point", "remove point"], initial_value="select link")
        self.g_save = gui.add_button("Save")
        self.g_status = gui.add_markdown("")
        self.g_valid = gui.add_markdown("")
        with gui.add_folder("pose"):
            self.g_curl = gui.add_slider("curl", min=0.0, max=1.0, step=0.01, initial_value=READABLE_CURL)
            self.g_joints = []
            if len(self.names) <= 30:  # MuJoCo hands; MANO's 48 axis-angle columns are driven by curl only
                for name, (lo, hi), v in zip(self.names, self.limits, self.q):
                    lo, hi = (lo, hi) if np.isfinite(lo) and np.isfinite(hi) else (-np.pi, np.pi)
                    s = gui.add_slider(name, min=float(lo), max=float(hi), step=0.01, initial_value=float(np.clip(v, lo, hi)))
                    s.on_update(self._on_joint)
                    self.g_joints.append(s)
        self.g_region.on_update(self._on_region)
        for h in (self.g_rows, self.g_cols, self.g_mu, self.g_mv):
            h.on_update(self._on_grid)
        self.g_curl.on_update(self._on_curl)
        self.g_save.on_click(lambda _: self.save())
        self._syncing = False

    def _on_region(self, _=None) -> None:
        with self._lock:
            g = self.spec.grid(self.g_region.value)
            self._syncing = True
            self.g_rows.value, self.g_cols.value = g.rows, g.cols
            self.g_mu.value, self.g_mv.value = g.margin[0] * 1e3, g.margin[1] * 1e3
            self._syncing = False
            self._update_points()

    def _on_grid(self, _=None) -> None:
        if self._syncing:
            return
        with self._lock:
            g = self.spec.grid(self.g_region.value)
            rows, cols = int(self.g_rows.value), int(self.g_cols.value)
            try:
                new = GridSpec(g.region, rows, cols, [self.g_mu.value * 1e-3, self.g_mv.value * 1e-3],
                               remove=[rc for rc in g.remove if rc[0] < rows and rc[1] < cols], add_uv=g.add_uv)
            except ValueError as exc:
                self._set_status(f"not applied: {exc}")
                return
            self._replace_grid(new)

    def _replace_grid(self, new: GridSpec) -> None:
        old = self.spec.grid(new.region)
        i = self.spec.grids.index(old)
        self.spec.grids[i] = new
        if not self._regenerate():
            self.spec.grids[i] = old
            self._regenerate()

    def _on_curl(self, _=None) -> None:
        with self._lock:
            self.q = self.hand.readable_pose(float(self.g_curl.value))
            self._syncing = True
            for s, v in zip(self.g_joints, self.q):
                s.value = float(np.clip(v, s.min, s.max))
            self._syncing = False
            self._update_pose()

    def _on_joint(self, _=None) -> None:
        if self._syncing:
            return
        with self._lock:
            self.q = np.array([s.value for s in self.g_joints])
            self._update_pose()

    # --- scene ---------------------------------------------------------------------
    def _add_meshes(self) -> None:
        self._mesh_handles = {}
        for i, (name, geom) in enumerate(self.hand.links.items()):
            surf = geom.surface
            if surf is None or "forearm" in name:
                continue
            self._mesh_handles[name] = self.server.scene.add_mesh_simple(
                f"/hand/link{i}", np.asarray(surf.vertices, np.float32), np.asarray(surf.faces, np.int32),
                color=(200, 185, 170), flat_shading=False, side="double",
                cast_shadow=False, receive_shadow=False)  # shadows make software WebGL crawl
        self._update_pose(points=False)

    def _update_pose(self, points: bool = True) -> None:
        self.T = self.hand.link_transforms(self.q)
        for name, h in self._mesh_handles.items():
            T = self.T[name]
            h.position = T[:3, 3]
            h.wxyz = matrix_to_quat(T[:3, :3])
        if points:
            self._update_points()

    def _update_points(self) -> None:
        L = self.layout
        kp, nrm = keypoints_world(L, self.T)
        kp = kp + LIFT * self.spacing * nrm  # drawn just above the surface so the mesh does not hide them
        cmap = region_colors(L.kp_region)
        colors = np.array([cmap[int(r)][:3] for r in L.kp_region]) * 255
        sel_id = self.spec.region(self.g_region.value).id
        sel = L.kp_region == sel_id
        self.server.scene.add_point_cloud("/keypoints", kp[~sel].astype(np.float32), colors[~sel].astype(np.uint8), point_size=DISC * self.spacing, point_shape="circle", point_shading="flat")
        self.server.scene.add_point_cloud("/selected", kp[sel].astype(np.float32) if sel.any() else np.zeros((0, 3), np.float32),
                                          colors[sel].astype(np.uint8) if sel.any() else np.zeros((0, 3), np.uint8), point_size=SELECTED_DISC * self.spacing, point_shape="circle", point_shading="flat")

    def _frame_camera(self) -> None:
        kp, nrm = keypoints_world(self.layout, self.T)
        centre = kp.mean(0)
        regs, counts = np.unique(self.layout.kp_region, return_counts=True)
        n = nrm[self.layout.kp_region == regs[np.argmax(counts)]].mean(0)
        n /= np.linalg.norm(n)
        up = kp[self.layout.kp_region != regs[np.argmax(counts)]].mean(0) - kp.mean(0)
        up = up - (up @ n) * n
        up /= np.linalg.norm(up)
        self.server.scene.set_up_direction(tuple(up))  # fingers point up on screen
        extent = float(np.ptp(kp, axis=0).max())
        self.camera_position = centre + n * 1.1 * extent - up * 0.15 * extent
        self.camera_look_at = centre
        self.server.initial_camera.position = tuple(self.camera_position)
        self.server.initial_camera.look_at = tuple(centre)
        self.server.initial_camera.near = 0.005

        @self.server.on_client_connect
        def _(client):
            client.camera.position = tuple(self.camera_position)
            client.camera.look_at = tuple(self.camera_look_at)

    # --- editing -------------------------------------------------------------------
    def _regenerate(self, initial: bool = False) -> bool:
        """Rebuild the layout from the spec; False (and status) when the spec cannot be built."""
        try:
            new = generate_layout(self.spec, self.hand, reference=self._stored)
        except ValueError as exc:
            self._set_status(f"not applied: {exc}")
            return False
        new.name, new.path = self.layout.name, self.layout.path
        if initial and new.hash != self.layout.hash:
            self._set_status("note: the file differs from its embedded spec (edited by hand); saving writes the spec's layout")
        self.layout = new
        if not hasattr(self, "T"):
            self.T = self.hand.link_transforms(self.q)
        self._update_points()
        self._validate()
        return True

    def _validate(self) -> None:
        rep = validate_layout(self.layout, self.hand, max_errors=5)
        nn = rep.nn_spacing[np.isfinite(rep.nn_spacing)]
        head = f"{self.layout.num_keypoints} keypoints; max surface error {rep.max_surface_error * 1e3:.3f} mm; min spacing {nn.min() * 1e3:.2f} mm" if len(nn) else ""
        self.g_valid.content = ("**valid** — " if rep.ok else "**INVALID** — ") + head + "".join(f"\n- {e}" for e in rep.errors[:5])
        self.valid = rep.ok

    def _set_status(self, text: str) -> None:
        self.status = text
        self.g_status.content = text

    def _posed_mesh(self) -> tuple[trimesh.Trimesh, np.ndarray]:
        meshes, owner = [], []
        for name in self._mesh_handles:
            geom = self.hand.links[name]  # pick on the surface keypoints lie on (collision where present)
            m = geom.contact_surface.copy()
            m.apply_transform(self.T[name])
            meshes.append(m)
            owner += [name] * len(m.faces)
        return trimesh.util.concatenate(meshes), np.asarray(owner)

    def _on_click(self, event) -> None:
        with self._lock:
            o, d = np.asarray(event.ray_origin, float), np.asarray(event.ray_direction, float)
            mode = self.g_mode.value
            if mode == "remove point":
                self._remove_near_ray(o, d)
                return
            mesh, owner = self._posed_mesh()
            locs, _, tri = mesh.ray.intersects_location([o], [d], multiple_hits=False)
            if len(locs) == 0:
                return
            link = str(owner[tri[0]])
            if mode == "select link":
                regs = [g.region for g in self.spec.grids if self.spec.region(g.region).link == link]
                if regs:
                    self.g_region.value = regs[0]
                self._set_status(f"selected {link}" + ("" if regs else " (no region on this link)"))
            else:
                self._add_point(link, locs[0])

    def _add_point(self, link: str, p_world: np.ndarray) -> None:
        reg = next((self.spec.region(g.region) for g in self.spec.grids
                    if self.spec.region(g.region).link == link and g.region == self.g_region.value), None)
        if reg is None:
            self._set_status(f"clicked {link}: select a region on that link first")
            return
        T = self.T[link]
        p_link = T[:3, :3].T @ (p_world - T[:3, 3])
        resolved = next(r for r in self.layout.regions if r["name"] == reg.name)
        uv = (reg.frame[:2] @ p_link - np.array([resolved["u_range"][0], resolved["v_range"][0]])).round(6).tolist()
        g = self.spec.grid(reg.name)
        self._replace_grid(GridSpec(g.region, g.rows, g.cols, g.margin, g.remove, g.add_uv + [uv]))
        self._set_status(f"added a point to {reg.name} at uv={uv}")

    def _remove_near_ray(self, o: np.ndarray, d: np.ndarray) -> None:
        kp, _ = keypoints_world(self.layout, self.T)
        d = d / np.linalg.norm(d)
        rel = kp - o
        dist = np.linalg.norm(rel - (rel @ d)[:, None] * d, axis=1)
        k = int(np.argmin(dist))
        if dist[k] > CLICK * self.spacing:
            return
        self.remove_keypoint(k)

    def remove_keypoint(self, k: int) -> None:
        """Remove keypoint index ``k`` of the current layout (a grid point or an added point)."""
        with self._lock:
            L = self.layout
            region = next(r for r in self.spec.regions if r.id == int(L.kp_region[k]))
            g = self.spec.grid(region.name)
            local = int(np.sum(L.kp_region[:k] == region.id))  # index within this grid's points
            removed = {tuple(rc) for rc in g.remove}
            kept = [(r, c) for r in range(g.rows) for c in range(g.cols) if (r, c) not in removed]
            if local < len(kept):
                new = GridSpec(g.region, g.rows, g.cols, g.margin, g.remove + [list(kept[local])], g.add_uv)
            else:
                add = list(g.add_uv)
                add.pop(local - len(kept))
                new = GridSpec(g.region, g.rows, g.cols, g.margin, g.remove, add)
            self._replace_grid(new)
            self._set_status(f"removed keypoint {k} from {region.name}")

    def save(self) -> Path:
        """Write the current layout to ``save_path``."""
        with self._lock:
            if self.save_path is None:
                raise ValueError("no file to save to (pass save_path)")
            self.layout.save(self.save_path)
            self._set_status(f"saved {self.save_path} ({self.layout.num_keypoints} keypoints, hash {self.layout.hash[:12]})")
            return self.save_path

    def serve_forever(self) -> None:
        serve_until_interrupted(self.stop)

    def stop(self) -> None:
        self.server.stop()
