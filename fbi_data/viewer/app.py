"""``fbi-data view STORE``: a browser viewer that plays stored episodes back (viser; runs offline on localhost).

Every browser tab gets its own view (``ClientView``: episode, frame, play state, layers, camera). The 3D
view shows the posed hand and object (the object translucent), the camera's point cloud (object orange,
hand blue-grey), its ground-truth flow to the next frame, the goal cloud (green) and the keypoints: those
in contact large and coloured by force (cyan to magenta: light to the episode's strongest), the others
small and grey. Beside it, tied to the frame: the episode's time series (per-link contact count and force,
joint positions, actions) with a cursor, the per-link tactile map of the frame and the cloud seen from the
replay's camera. Arrow keys step frames and never move the camera. The store is opened read-only; a
store still being written shows its committed episodes, and "reload store" picks up the ones committed
since.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fbi_data.dataset import open_dataset
from fbi_data.episode_scene import EpisodeScene, load_episode_scene
from fbi_data.page_server import NEXT_FRAME, PREVIOUS_FRAME, serve_until_interrupted, start_server
from fbi_data.pictures.tactile_map import FLOW, GOAL, HAND, HAND_POINTS, NO_CONTACT, OBJECT, force_colors
from fbi_data.serve_config import ServeConfig
from fbi_data.transforms import matrix_to_quat
from fbi_data.viewer.panels import CameraPanel, MapPanel, TimeSeries

LAYERS = ("hand mesh", "object mesh", "point cloud", "flow", "goal cloud", "contact keypoints", "other keypoints")

KEYPOINT_LIFT = 1.5e-3  # m along the surface normal: keypoints lie on the collision surface, inside the visual mesh
MESH_SHADE = 0.75  # the hand mesh a little darker than in the pictures: the browser's lights brighten it
OBJECT_OPACITY = 0.45  # the keypoints touching the object show through it
CONTACT_POINT_SIZE = 0.008  # m: keypoints in contact stand out among the others
OTHER_POINT_SIZE = 0.0015
PANEL_WIDTH = 480  # px of the panels beside the 3D view
CACHED_EPISODES = 4  # episodes kept in memory (scene and panels), shared by every tab


def _rgb255(color) -> tuple[int, int, int]:
    return tuple(round(255 * float(c)) for c in color)


@dataclass
class EpisodeView:
    """What every tab showing one episode shares: the scene and the panels drawn once."""

    scene: EpisodeScene
    vmax: float
    """N, the episode's strongest contact force (top of the colour map)."""
    series: TimeSeries
    tactile_map: MapPanel
    camera: CameraPanel | None
    camera_pose: tuple[np.ndarray, np.ndarray, float] | None
    """(position, look_at, vertical field of view in rad) of the replay's first camera."""


class StoreViewer:
    """A viser server showing one store, one ``ClientView`` per browser tab (``views``)."""

    def __init__(self, store: str | Path, episode: int = 0, host: str = ServeConfig.host, port: int = ServeConfig.port):
        self.store = Path(store)
        ServeConfig(host=host, port=port)  # a bad port is refused before the store is read
        self.ds = open_dataset(self.store)  # raises DatasetError naming the store
        if self.ds.num_episodes == 0:
            raise ValueError(f"{self.store}: no committed episode to show yet")
        if not 0 <= episode < self.ds.num_episodes:
            raise IndexError(f"{self.store}: episode {episode} out of range (0..{self.ds.num_episodes - 1})")
        self.first_episode = episode
        self._lock = threading.RLock()
        self._episodes: OrderedDict[int, EpisodeView] = OrderedDict()
        first = self.episode_view(episode)
        self.server = start_server(host, port, frame_keys=True)
        self.port = self.server.get_port()
        self.views: dict[object, ClientView] = {}
        self._frame_camera(first)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(lambda client: self.views.pop(client.client_id, None))
        self._stop = threading.Event()
        self._player = threading.Thread(target=self._play_loop, name="fbi-viewer-play", daemon=True)
        self._player.start()

    def episode_view(self, episode: int) -> EpisodeView:
        """The shared scene and panels of ``episode`` (read once, kept for the last few episodes)."""
        with self._lock:
            if episode in self._episodes:
                self._episodes.move_to_end(episode)
                return self._episodes[episode]
            scene = load_episode_scene(self.ds, episode)
            cams = self.ds.attrs.get("cameras") or []
            camera, pose = (CameraPanel(scene, cams[0]), _camera_pose(cams[0])) if cams else (None, None)
            view = EpisodeView(scene=scene, vmax=max(float(scene.arrays["tactile_force"].max()), 1e-3),
                               series=TimeSeries(scene), tactile_map=MapPanel(scene), camera=camera, camera_pose=pose)
            self._episodes[episode] = view
            while len(self._episodes) > CACHED_EPISODES:
                self._episodes.popitem(last=False)
            return view

    def open_view(self, target, key: object = "server") -> ClientView:
        """A view drawn into ``target`` (a viser client handle, or the server itself: every tab)."""
        view = ClientView(self, target, self.first_episode)
        self.views[key] = view
        return view

    def _connect(self, client) -> None:
        self.open_view(client, client.client_id)

    def episode_options(self) -> list[str]:
        return [f"{i}: {n}" for i, n in enumerate(self.ds.episode_names)]

    def title(self) -> str:
        state = "complete" if self.ds.complete else "being written or interrupted: committed episodes only"
        return f"**{self.store.name}**: {self.ds.num_episodes} episodes ({state})"

    def reload(self) -> int:
        """Re-open the store (read-only) and list the episodes committed since in every tab; returns their count."""
        with self._lock:
            self.ds = open_dataset(self.store)
        for view in list(self.views.values()):
            view.show_episode_list()
        return self.ds.num_episodes

    def _frame_camera(self, first: EpisodeView) -> None:
        """The first view: onto the hand from where the replay's first camera saw it (nearer), else from the side."""
        look_at = first.scene.arrays["keypoints"].reshape(-1, 3).mean(0)  # the hand, not the forearm
        if first.camera_pose is not None:
            direction = first.camera_pose[0] - look_at
        else:
            direction = np.array([1.0, -1.0, 1.0])
        position = look_at + 0.3 * direction / np.linalg.norm(direction)
        self.camera_position, self.camera_look_at = position, look_at
        self.server.scene.set_up_direction("+z")
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look_at)
        self.server.initial_camera.near = 0.005

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            for view in list(self.views.values()):
                view.play_step(now)
            time.sleep(0.01)

    def serve_forever(self) -> None:
        serve_until_interrupted(self.stop)

    def stop(self) -> None:
        self._stop.set()
        self._player.join(timeout=5.0)  # no frame is sent after the server stops
        self.server.stop()


def _camera_pose(camera: dict) -> tuple[np.ndarray, np.ndarray, float]:
    from fbi_data.transforms import pose_to_matrix
    from fbi_data.vision.config import CameraConfig

    cam = CameraConfig.from_dict(camera, "the store's cameras attribute")
    m = pose_to_matrix(cam.cam_to_world())
    position = m[:3, 3]
    return position, position + 0.3 * m[:3, 2], float(2 * np.arctan(0.5 * cam.height / cam.fy))


class ClientView:
    """One tab's view of the store; ``set_episode`` / ``set_frame`` / ``step`` do what its widgets do."""

    def __init__(self, viewer: StoreViewer, target, episode: int):
        self.viewer, self.target = viewer, target
        self.gui, self.scene_api = target.gui, target.scene
        self._lock = threading.RLock()
        self.data: EpisodeView | None = None
        self.episode, self.frame = -1, -1
        self._next_play = 0.0
        self._meshes: dict[str, object] = {}
        self._build_gui()
        self._build_layers()
        self.set_episode(episode)

    # --- widgets -------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.gui
        self.g_title = gui.add_markdown(self.viewer.title())
        options = self.viewer.episode_options()
        self.g_episode = gui.add_dropdown("episode", options=options, initial_value=options[0])
        self.g_frame = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
        self.g_step = gui.add_button_group("step (or \u2190 \u2192)", options=[PREVIOUS_FRAME, NEXT_FRAME])
        self.g_play = gui.add_checkbox("play", initial_value=False)
        self.g_fps = gui.add_number("frames/s", initial_value=float(self.viewer.ds.attrs.get("control_hz") or 10.0),
                                    min=0.5, max=60.0, step=0.5)
        self.g_info = gui.add_markdown("")
        with gui.add_folder("layers"):
            self.g_layers = {name: gui.add_checkbox(name, initial_value=True) for name in LAYERS}
        self.g_look = gui.add_button("look from the replay camera")
        self.g_reload = gui.add_button("reload store")
        self.g_notes = gui.add_markdown("")
        self.g_episode.on_update(lambda _: self.set_episode(int(self.g_episode.value.split(":")[0])))
        self.g_frame.on_update(lambda _: self._on_slider())
        self.g_step.on_click(lambda event: self.step(1 if event.target.value == NEXT_FRAME else -1))
        for box in self.g_layers.values():
            box.on_update(lambda _: self.set_frame(self.frame))
        self.g_look.on_click(lambda _: self.look_from_camera())
        self.g_reload.on_click(lambda _: self.viewer.reload())
        side = gui.add_panel()
        with side.add_tab("over the episode"):
            self.g_series = gui.add_image(np.zeros((8, 8, 3), np.uint8), format="jpeg", jpeg_quality=90)
        maps = gui.add_panel()
        with maps.add_tab("tactile map"):
            self.g_map = gui.add_image(np.zeros((8, 8, 3), np.uint8), format="jpeg", jpeg_quality=90)
        with maps.add_tab("camera view"):
            self.g_camera = gui.add_image(np.zeros((8, 8, 3), np.uint8), format="jpeg", jpeg_quality=90)
            gui.add_markdown("the stored cloud seen from the replay's first camera; near points red, far blue")
        gui.main_panel.dock_left()
        side.dock_right()
        side.set_width(PANEL_WIDTH)
        maps.dock_below(side)

    def _build_layers(self) -> None:
        scene = self.scene_api
        empty, black = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        self.h_points = scene.add_point_cloud("/points", empty, black, point_size=0.0015, point_shape="circle",
                                              precision="float32")
        self.h_flow = scene.add_line_segments("/flow", np.zeros((1, 2, 3), np.float32), _rgb255(FLOW), thickness=0.0006)
        self.h_goal = scene.add_point_cloud("/goal", empty, _rgb255(GOAL), point_size=0.002, point_shape="circle",
                                            precision="float32")
        self.h_other = scene.add_point_cloud("/keypoints/other", empty, black, point_size=OTHER_POINT_SIZE,
                                             point_shape="circle", precision="float32")
        self.h_contact = scene.add_point_cloud("/keypoints/contact", empty, black, point_size=CONTACT_POINT_SIZE,
                                               point_shape="circle", precision="float32")

    def show_episode_list(self) -> None:
        """The episode picker and title after the store was re-read."""
        self.g_episode.options = self.viewer.episode_options()
        self.g_title.content = self.viewer.title()

    def _on_slider(self) -> None:
        if int(self.g_frame.value) != self.frame:  # not the echo of set_frame moving the slider
            self.set_frame(int(self.g_frame.value))

    # --- driving -------------------------------------------------------------------
    def set_episode(self, episode: int) -> None:
        """Show episode ``episode`` from its first frame."""
        with self._lock:
            if episode == self.episode:
                return
            self.data = self.viewer.episode_view(episode)
            self.episode = episode
            option = self.viewer.episode_options()[episode]
            if self.g_episode.value != option:
                self.g_episode.value = option
            self.g_frame.max = self.data.scene.num_frames - 1
            self._add_meshes()
            self.g_notes.content = "".join(f"- {n}\n" for n in self.data.scene.notes)
            self.g_look.disabled = self.data.camera_pose is None or not hasattr(self.target, "camera")
            self.frame = -1
            self.set_frame(0)

    def step(self, by: int) -> None:
        """Move ``by`` frames (clamped to the episode)."""
        with self._lock:
            self.set_frame(self.frame + by)

    def play_step(self, now: float) -> None:
        """Advance one frame if playing and the frame is due (the viewer's player calls this)."""
        if not self.g_play.value or self.data is None or now < self._next_play:
            return
        self._next_play = now + 1.0 / max(float(self.g_fps.value), 0.5)
        with self._lock:
            self.set_frame((self.frame + 1) % self.data.scene.num_frames)

    def set_frame(self, t: int) -> None:
        """Show frame ``t`` of the current episode."""
        with self._lock:
            d = self.data
            s, a = d.scene, d.scene.arrays
            t = int(np.clip(t, 0, s.num_frames - 1))
            self.frame = t
            if int(self.g_frame.value) != t:
                self.g_frame.value = t
            on = {name: bool(box.value) for name, box in self.g_layers.items()}
            self._pose_meshes(t, on)
            pts, seg = a["point_cloud"][t], a["point_segment"][t]
            colors = np.where(seg[:, None] == 0, OBJECT, np.where(seg[:, None] > 0, HAND_POINTS, NO_CONTACT))
            self._update(self.h_points, on["point cloud"], points=pts, colors=(colors * 255).astype(np.uint8))
            moving = np.linalg.norm(a["point_flow"][t], axis=1) > 1e-6
            segs = np.stack([pts[moving], pts[moving] + a["point_flow"][t][moving]], axis=1)
            self._update(self.h_flow, on["flow"] and bool(len(segs)), points=segs if len(segs) else np.zeros((1, 2, 3)))
            goal = a["goal_point_cloud"][t]
            self._update(self.h_goal, on["goal cloud"] and bool(np.any(goal)), points=goal)
            contact = a["tactile"][t].astype(bool)
            kp_rgb = force_colors(a["tactile_force"][t], contact, d.vmax)
            kp = a["keypoints"][t]
            if s.keypoint_normals is not None:  # just above the surface, so the hand mesh does not hide them
                kp = kp + KEYPOINT_LIFT * s.keypoint_normals[t]
            kp_255 = (kp_rgb * 255).astype(np.uint8)
            self._update(self.h_other, on["other keypoints"], points=kp[~contact], colors=kp_255[~contact])
            self._update(self.h_contact, on["contact keypoints"], points=kp[contact], colors=kp_255[contact])
            self.g_series.image = d.series.pixels(t)
            self.g_map.image = d.tactile_map.pixels(kp_rgb)
            if d.camera is not None:
                self.g_camera.image = d.camera.pixels(t)
            self.g_info.content = (f"**frame {t}** / {s.num_frames - 1}: {int(contact.sum())} of {len(contact)} "
                                   f"keypoints in contact, max {float(a['tactile_force'][t].max()):.2f} N")

    def look_from_camera(self) -> None:
        """Move this tab's 3D view to the replay's first camera."""
        if self.data is None or self.data.camera_pose is None or not hasattr(self.target, "camera"):
            return
        position, look_at, fov = self.data.camera_pose
        cam = self.target.camera
        cam.position, cam.look_at, cam.fov = tuple(position), tuple(look_at), fov

    @staticmethod
    def _update(handle, visible: bool, **props) -> None:
        for name, value in props.items():
            setattr(handle, name, np.asarray(value, np.float32 if name == "points" else np.uint8))
        handle.visible = visible

    def _add_meshes(self) -> None:
        for h in self._meshes.values():
            h.remove()
        self._meshes = {}
        s, scene = self.data.scene, self.scene_api
        for i, (name, mesh) in enumerate(s.link_meshes.items()):
            if "forearm" in name:  # as in the pictures and the editor: it hides the hand and costs the most pixels
                continue
            self._meshes[name] = scene.add_mesh_simple(
                f"/hand/link{i}", np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32),
                color=_rgb255(np.multiply(HAND, MESH_SHADE)), side="front", cast_shadow=False,
                receive_shadow=False)  # back faces and shadows: slow in software WebGL
        if s.object_mesh is not None:
            self._meshes["__object__"] = scene.add_mesh_simple(
                "/object", np.asarray(s.object_mesh.vertices, np.float32), np.asarray(s.object_mesh.faces, np.int32),
                color=_rgb255(OBJECT), opacity=OBJECT_OPACITY, cast_shadow=False, receive_shadow=False)

    def _pose_meshes(self, t: int, on: dict[str, bool]) -> None:
        s = self.data.scene
        if s.link_world is not None:
            for (name, T) in zip(s.link_meshes, s.link_world[t]):
                if name not in self._meshes:
                    continue
                h = self._meshes[name]
                h.position, h.wxyz, h.visible = T[:3, 3], matrix_to_quat(T[:3, :3]), on["hand mesh"]
        elif s.skinned is not None:  # MANO: the skinned mesh of this frame
            verts, faces = s.skinned
            self._meshes["hand"] = self.scene_api.add_mesh_simple(
                "/hand/skin", verts[t].astype(np.float32), faces.astype(np.int32),
                color=_rgb255(np.multiply(HAND, MESH_SHADE)), side="double", cast_shadow=False, receive_shadow=False,
                visible=on["hand mesh"])
        if "__object__" in self._meshes:
            h = self._meshes["__object__"]
            pose = s.arrays["object_pose"][t]
            h.position, h.wxyz, h.visible = pose[:3], pose[3:], on["object mesh"]
