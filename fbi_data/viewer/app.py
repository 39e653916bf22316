"""``fbi-data view STORE``: a browser viewer that plays stored episodes back (viser; runs offline on localhost).

The page shows the posed hand and object meshes (``fbi_data.viewer.scene``), the camera's point cloud
(object orange, hand blue-grey), its ground-truth flow to the next frame as line segments, the goal
cloud (green) and the keypoints coloured by contact force (grey: no contact; cyan to magenta: light to
the episode's strongest), with a frame slider, play/pause, an episode picker, a toggle per layer and a
"reload" button. The store is opened read-only; a store still being written shows its committed
episodes, and "reload" picks up the ones committed since.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from fbi_data.dataset import open_dataset
from fbi_data.pictures.tactile_map import (
    FLOW,
    GOAL,
    HAND,
    HAND_POINTS,
    NO_CONTACT,
    OBJECT,
    force_colors,
)
from fbi_data.serve_config import ServeConfig
from fbi_data.transforms import matrix_to_quat
from fbi_data.viewer.scene import EpisodeScene, load_episode_scene

LAYERS = ("hand mesh", "object mesh", "point cloud", "flow", "goal cloud", "tactile")


KEYPOINT_LIFT = 1.5e-3  # m along the surface normal: keypoints lie on the collision surface, inside the visual mesh
MESH_SHADE = 0.75  # the hand mesh a little darker than in the pictures: the browser's lights brighten it


def _rgb255(color) -> tuple[int, int, int]:
    return tuple(round(255 * float(c)) for c in color)


class StoreViewer:
    """A viser server showing one store; ``set_episode`` / ``set_frame`` drive it as the GUI does."""

    def __init__(self, store: str | Path, episode: int = 0, host: str = ServeConfig.host, port: int = ServeConfig.port):
        import viser

        self.store = Path(store)
        self.ds = open_dataset(self.store)  # raises DatasetError naming the store
        if self.ds.num_episodes == 0:
            raise ValueError(f"{self.store}: no committed episode to show yet")
        if not 0 <= episode < self.ds.num_episodes:
            raise IndexError(f"{self.store}: episode {episode} out of range (0..{self.ds.num_episodes - 1})")
        self._lock = threading.RLock()
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        self.scene: EpisodeScene | None = None
        self.frame = 0
        self._mesh_handles: dict[str, object] = {}
        self._build_gui()
        self.set_episode(episode)
        self._frame_camera()
        self._stop = threading.Event()
        self._player = threading.Thread(target=self._play_loop, name="fbi-viewer-play", daemon=True)
        self._player.start()

    # --- GUI -----------------------------------------------------------------------
    def _episode_options(self) -> list[str]:
        return [f"{i}: {n}" for i, n in enumerate(self.ds.episode_names)]

    def _build_gui(self) -> None:
        gui = self.server.gui
        self.g_title = gui.add_markdown("")
        self.g_episode = gui.add_dropdown("episode", options=self._episode_options(),
                                          initial_value=self._episode_options()[0])
        self.g_frame = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
        self.g_play = gui.add_checkbox("play", initial_value=False)
        self.g_fps = gui.add_number("frames/s", initial_value=float(self.ds.attrs.get("control_hz") or 10.0),
                                    min=0.5, max=60.0, step=0.5)
        with gui.add_folder("layers"):
            self.g_layers = {name: gui.add_checkbox(name, initial_value=True) for name in LAYERS}
        self.g_reload = gui.add_button("reload store")
        self.g_info = gui.add_markdown("")
        self.g_notes = gui.add_markdown("")
        self.g_episode.on_update(lambda _: self.set_episode(int(self.g_episode.value.split(":")[0])))
        self.g_frame.on_update(lambda _: self._on_slider())
        for box in self.g_layers.values():
            box.on_update(lambda _: self.set_frame(self.frame))
        self.g_reload.on_click(lambda _: self.reload())

    def _set_title(self) -> None:
        state = "complete" if self.ds.complete else "being written or interrupted: committed episodes only"
        self.g_title.content = f"**{self.store.name}**: {self.ds.num_episodes} episodes ({state})"

    def _on_slider(self) -> None:
        if int(self.g_frame.value) != self.frame:  # not the echo of set_frame moving the slider
            self.set_frame(int(self.g_frame.value))

    # --- driving -------------------------------------------------------------------
    def reload(self) -> int:
        """Re-open the store (read-only) and list the episodes committed since; returns their count."""
        with self._lock:
            self.ds = open_dataset(self.store)
            self.g_episode.options = self._episode_options()
            self._set_title()
            return self.ds.num_episodes

    def set_episode(self, episode: int) -> None:
        """Show episode ``episode`` from its first frame."""
        with self._lock:
            if self.scene is not None and self.scene.episode == episode:
                return
            self.scene = load_episode_scene(self.ds, episode)
            self._vmax = max(float(self.scene.arrays["tactile_force"].max()), 1e-3)
            option = self._episode_options()[episode]
            if self.g_episode.value != option:
                self.g_episode.value = option
            self.g_frame.max = self.scene.num_frames - 1
            self._add_meshes()
            self._set_title()
            self.g_notes.content = "".join(f"- {n}\n" for n in self.scene.notes)
            self.frame = -1
            self.set_frame(0)

    def set_frame(self, t: int) -> None:
        """Show frame ``t`` of the current episode."""
        with self._lock:
            s = self.scene
            t = int(np.clip(t, 0, s.num_frames - 1))
            self.frame = t
            if int(self.g_frame.value) != t:
                self.g_frame.value = t
            on = {name: bool(box.value) for name, box in self.g_layers.items()}
            self._pose_meshes(t, on)
            a = s.arrays
            scene = self.server.scene
            pts, seg = a["point_cloud"][t], a["point_segment"][t]
            colors = np.where(seg[:, None] == 0, OBJECT, np.where(seg[:, None] > 0, HAND_POINTS, NO_CONTACT))
            scene.add_point_cloud("/points", pts, (colors * 255).astype(np.uint8), point_size=0.0015,
                                  point_shape="circle", precision="float32", visible=on["point cloud"])
            moving = np.linalg.norm(a["point_flow"][t], axis=1) > 1e-6
            segs = np.stack([pts[moving], pts[moving] + a["point_flow"][t][moving]], axis=1)
            scene.add_line_segments("/flow", segs if len(segs) else np.zeros((1, 2, 3)), _rgb255(FLOW),
                                    thickness=0.0006, visible=on["flow"] and bool(len(segs)))
            goal = a["goal_point_cloud"][t]
            scene.add_point_cloud("/goal", goal, _rgb255(GOAL), point_size=0.002, point_shape="circle",
                                  precision="float32", visible=on["goal cloud"] and bool(np.any(goal)))
            contact = a["tactile"][t].astype(bool)
            kp_colors = (force_colors(a["tactile_force"][t], contact, self._vmax) * 255).astype(np.uint8)
            kp = a["keypoints"][t]
            if s.keypoint_normals is not None:  # just above the surface, so the hand mesh does not hide them
                kp = kp + KEYPOINT_LIFT * s.keypoint_normals[t]
            scene.add_point_cloud("/tactile/none", kp[~contact], kp_colors[~contact], point_size=0.0018,
                                  point_shape="circle", precision="float32", visible=on["tactile"])
            scene.add_point_cloud("/tactile/contact", kp[contact] if contact.any() else np.zeros((0, 3)),
                                  kp_colors[contact] if contact.any() else np.zeros((0, 3), np.uint8),
                                  point_size=0.0045, point_shape="circle", precision="float32",
                                  visible=on["tactile"])
            self.g_info.content = (f"frame {t} / {s.num_frames - 1}: {int(contact.sum())} of {len(contact)} keypoints "
                                   f"in contact, max {float(a['tactile_force'][t].max()):.2f} N")

    def _add_meshes(self) -> None:
        for h in self._mesh_handles.values():
            h.remove()
        self._mesh_handles = {}
        s, scene = self.scene, self.server.scene
        for i, (name, mesh) in enumerate(s.link_meshes.items()):
            self._mesh_handles[name] = scene.add_mesh_simple(
                f"/hand/link{i}", np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32),
                color=_rgb255(np.multiply(HAND, MESH_SHADE)), side="double", cast_shadow=False,
                receive_shadow=False)  # shadows: slow software WebGL
        if s.object_mesh is not None:
            self._mesh_handles["__object__"] = scene.add_mesh_simple(
                "/object", np.asarray(s.object_mesh.vertices, np.float32), np.asarray(s.object_mesh.faces, np.int32),
                color=_rgb255(OBJECT), opacity=0.8, cast_shadow=False, receive_shadow=False)

    def _pose_meshes(self, t: int, on: dict[str, bool]) -> None:
        s = self.scene
        if s.link_world is not None:
            for (name, T) in zip(s.link_meshes, s.link_world[t]):
                h = self._mesh_handles[name]
                h.position, h.wxyz, h.visible = T[:3, 3], matrix_to_quat(T[:3, :3]), on["hand mesh"]
        elif s.skinned is not None:  # MANO: the skinned mesh of this frame
            verts, faces = s.skinned
            self._mesh_handles["hand"] = self.server.scene.add_mesh_simple(
                "/hand/skin", verts[t].astype(np.float32), faces.astype(np.int32), color=_rgb255(np.multiply(HAND, MESH_SHADE)),
                side="double", cast_shadow=False, receive_shadow=False, visible=on["hand mesh"])
        if "__object__" in self._mesh_handles:
            h = self._mesh_handles["__object__"]
            pose = s.arrays["object_pose"][t]
            h.position, h.wxyz, h.visible = pose[:3], pose[3:], on["object mesh"]

    def _frame_camera(self) -> None:
        """The first camera of the replay (where the points were seen from), else a view onto the hand."""
        kp = self.scene.arrays["keypoints"]
        centre = kp.reshape(-1, 3).mean(0)
        cams = self.ds.attrs.get("cameras") or []
        cam = cams[0] if cams else {}
        if cam.get("pose") is None and cam.get("position") is not None:
            position, look_at = np.asarray(cam["position"], float), np.asarray(cam.get("look_at", centre), float)
            position = look_at + 0.25 * (position - look_at) / np.linalg.norm(position - look_at)  # nearer
        else:
            position, look_at = centre + np.array([0.25, -0.25, 0.25]), centre
        self.camera_position, self.camera_look_at = position, look_at
        self.server.scene.set_up_direction("+z")
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look_at)
        self.server.initial_camera.near = 0.005

    # --- playing -------------------------------------------------------------------
    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if self.g_play.value and self.scene is not None:
                self.set_frame((self.frame + 1) % self.scene.num_frames)
            time.sleep(1.0 / max(float(self.g_fps.value), 0.5))

    def serve_forever(self) -> None:
        try:
            while True:
                time.sleep(1.0)
        finally:
            self.stop()

    def stop(self) -> None:
        self._stop.set()
        self._player.join(timeout=5.0)  # no frame is sent after the server stops
        self.server.stop()
