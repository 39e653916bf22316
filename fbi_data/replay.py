"""``replay``: an ``fbi-rl`` trajectory file -> a DP3-compatible Zarr dataset.

It reads as the sequence of stages, each in its own module:

1. read and validate the trajectory  (``fbi_data.trajectory``)
2. forward kinematics of links and keypoints  (``fbi_data.kinematics``)
3. dense contact + sparse link-wise + sensor-model readings  (``fbi_data.contact``)
4. partial point clouds seen by the camera(s)  (``fbi_data.vision``)
5. ground-truth point flow  (``fbi_data.vision``, from the same ray hits)
6. the goal point cloud  (``fbi_data.vision``)
7. robot state and actions  (from the file)

and finished episodes are written to the store in groups (``fbi_data.dataset``).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import trimesh

from fbi_data.contact import ContactConfig, ContactMeshes, box_mesh, compute
from fbi_data.contact.link_contact import (
    LinkContactConfig,
    ObjectSamples,
    link_contact,
    link_spheres,
)
from fbi_data.contact.sensor_model import SensorModelConfig, apply_sensor_model
from fbi_data.dataset import DatasetWriter
from fbi_data.dataset.format import DatasetError
from fbi_data.hands import Hand, get_hand
from fbi_data.layouts.format import Layout, load_layout
from fbi_data.layouts.sparse import SparseLayout, sparse_from_dense
from fbi_data.objects import get_object
from fbi_data.objects.registry import ObjectError
from fbi_data.replay_executors import EXECUTORS, ExecutorUnavailable, WorkerLost, import_ray, make_executor
from fbi_data.sim.body_geometry import body_collision_meshes, body_visual_meshes
from fbi_data.sim.scene import (
    OBJECT_BODY,
    TABLE_GEOM,
    compile_model_xml,
)
from fbi_data.trajectory import Episode, TrajectoryReader, validate_file
from fbi_data.trajectory.io import file_sha256
from fbi_data.transforms import matrix_to_pose
from fbi_data.vision import CameraConfig, SceneMeshes, VisionConfig, render_point_clouds
from fbi_data.vision.scene import SEGMENT_OBJECT, SEGMENT_STATIC

#: default dense and sensor layouts per registry hand
#: half thickness of the box standing in for the table plane in contact queries (m)
TABLE_HALF_THICKNESS = 0.05


class ReplayError(ValueError):
    """Bad input found before any work; the message names file, episode and field."""


@dataclass
class ReplayConfig:
    """Settings of one replay (defaults in one place; the CLI mirrors them).

    traj: the ``fbi-rl`` file. out: the Zarr store to write.
    hand: registry name or MJCF path overriding the file's ``hand``.
    layout / sensor_layout: layout names or files (None: the hand's defaults; ``sensor_layout=""`` disables it).
    cameras: depth cameras (default: one Azure-Kinect-like camera looking at the palm).
    device: Warp/torch device for FK, contact and ray casts (``cpu`` or ``cuda``).
    workers: episodes replayed in parallel processes of this host (the store is the same as with one).
    executor: where episodes run: ``process`` (this host: this process, or ``workers`` processes) or
        ``ray`` (Ray tasks on the cluster at ``ray_address``; None: a new local Ray, or the one this
        process joined). The driver writes the store either way: the same store, the same ``resume``.
    contact_geometry: the object surface contact is measured against. ``"collision"`` (default): its
        convex collision parts, the surface MuJoCo simulated (envpool's shipped parts enclose their
        visual meshes by a median 0.4 to 3 mm, so on the visual mesh the hand would hover out of
        reach of the barrier while the physics has it pressing). ``"visual"``: the visual mesh (the
        camera always sees the visual mesh). With ``model_xml`` both come from that model's body
        ``object`` (its collision geoms, its drawn geoms) and the episodes' object names are labels.
    """

    traj: Path
    out: Path
    hand: str | None = None
    layout: str | None = None
    sensor_layout: str | None = None
    cameras: list[CameraConfig] = field(default_factory=lambda: [CameraConfig()])
    vision: VisionConfig = field(default_factory=VisionConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    link_contact: LinkContactConfig = field(default_factory=LinkContactConfig)
    sensor: SensorModelConfig = field(default_factory=SensorModelConfig)
    device: str = "cpu"
    workers: int = 1
    executor: str = "process"
    ray_address: str | None = None
    resume: bool = False
    overwrite: bool = False
    zarr_format: int = 2
    progress: bool = True
    contact_geometry: str = "collision"
    write_frames: int = 1000
    """Finished episodes are written to the store in groups of at least this many frames (one write
    per array for the group: a chunk two episodes share is compressed once). A run killed between
    writes loses at most that much work, never the store's consistency; 1 writes every episode."""

    def __post_init__(self):
        self.traj, self.out = Path(self.traj), Path(self.out)
        if self.contact_geometry not in ("collision", "visual"):
            raise ValueError(f"ReplayConfig.contact_geometry must be 'collision' or 'visual', got {self.contact_geometry!r}")
        if self.workers < 1:
            raise ValueError(f"ReplayConfig.workers must be >= 1, got {self.workers}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"ReplayConfig.executor must be one of {list(EXECUTORS)}, got {self.executor!r}")
        if self.executor == "ray" and self.workers != 1:
            raise ValueError("ReplayConfig.workers is for the process executor: Ray runs as many episodes at once "
                             "as the cluster has CPUs (GPUs with device cuda)")
        if self.ray_address is not None and self.executor != "ray":
            raise ValueError("ReplayConfig.ray_address needs executor 'ray'")
        if self.write_frames < 1:
            raise ValueError(f"ReplayConfig.write_frames must be >= 1, got {self.write_frames}")
        if self.zarr_format not in (2, 3):
            raise ValueError(f"ReplayConfig.zarr_format must be 2 or 3, got {self.zarr_format}")
        if self.resume and self.overwrite:
            raise ValueError("ReplayConfig: resume and overwrite exclude each other")


@dataclass
class ReplayPlan:
    """Everything checked before work starts (one per run, rebuilt in each worker)."""

    cfg: ReplayConfig
    hand: Hand
    hand_name: str
    layout: Layout
    sensor_layout: Layout | None
    sparse: SparseLayout
    episode_names: list[str]
    control_hz: float
    joint_names: list[str]
    model_xml: str | None
    table_height: float | None
    link_names: list[str]  # hand links seen by the camera: segment 1 + i
    # surfaces of the object body in model_xml, body frame: [(V (n, 3) m, F (m, 3))], None without
    # model_xml or when the body has no such geom (see fbi_data.sim.body_geometry)
    model_object_parts: list[tuple[np.ndarray, np.ndarray]] | None = None  # collision geoms
    model_object_visual: list[tuple[np.ndarray, np.ndarray]] | None = None  # drawn geoms

    @property
    def contact_parts(self) -> str:
        """Where the object's contact surface comes from: ``model_xml``, ``registry`` or ``visual``."""
        if self.cfg.contact_geometry == "visual":
            return "visual"
        return "model_xml" if self.model_object_parts is not None else "registry"

    @property
    def object_geometry(self) -> str:
        """Where the surface the cameras see (and the goal cloud) comes from: ``model_xml`` (its
        drawn geoms, else its collision geoms) or ``registry`` (the episode's object name)."""
        return "model_xml" if (self.model_object_visual or self.model_object_parts) is not None else "registry"

    @property
    def needs_registry_object(self) -> bool:
        """Whether the episodes' ``object`` names must resolve in the registry; when the model
        defines every surface replay uses, the names are labels."""
        return self.object_geometry == "registry" or self.contact_parts == "registry"

    def attrs(self) -> dict:
        """Root attributes of the store (provenance; see docs/dataset-format.md)."""
        c = self.cfg
        return {
            "hand": self.hand_name,
            "layout_name": self.layout.name,
            "layout_hash": self.layout.hash,
            "sensor_layout_name": self.sensor_layout.name if self.sensor_layout else None,
            "sensor_layout_hash": self.sensor_layout.hash if self.sensor_layout else None,
            "link_names": list(self.sparse.link_names),
            "keypoint_link": [int(i) for i in self.sparse.kp_to_link],
            "segment_names": ["object"] + list(self.link_names),
            "contact": asdict(c.contact),
            "contact_geometry": c.contact_geometry,
            "contact_parts": self.contact_parts,
            "object_geometry": self.object_geometry,
            "link_contact": asdict(c.link_contact),
            "sensor_model": asdict(c.sensor),
            "cameras": [cam.to_dict() for cam in c.cameras],
            "vision": asdict(c.vision),
            "num_points": c.vision.num_points,
            "control_hz": self.control_hz,
            "source_file": str(c.traj.resolve()),
            "source_sha256": file_sha256(c.traj),
        }


def plan(cfg: ReplayConfig) -> ReplayPlan:
    """Validate the whole input before any work; raises :class:`ReplayError` naming file, episode and field."""
    if cfg.executor != "ray":  # Ray's workers hold the GPUs: the executor checks the cluster when it joins
        check_device(cfg.device)
    report = validate_file(cfg.traj)
    if not report.ok:
        raise ReplayError(report.format())
    with TrajectoryReader(cfg.traj) as r:
        header = r.header
        names = list(r.episode_names)
        objects = {(str(r.raw_group(n).attrs["object"]), float(r.raw_group(n).attrs.get("object_scale", 1.0)), n) for n in names}
    hand_name = cfg.hand or header.hand
    known = _registry_names()
    if hand_name not in known and not _relative(cfg.traj, hand_name).exists() \
            and Path(hand_name).suffix.lower() not in (".xml", ".urdf", ".mjcf"):
        where = "--hand" if cfg.hand else f"{cfg.traj}: field 'hand'"
        raise ReplayError(f"{where}: unknown hand {hand_name!r}; known hands: {', '.join(known)} "
                          "(or an MJCF/URDF file with --hand-model)")
    try:
        hand = get_hand(hand_name if hand_name in _registry_names() else str(_relative(cfg.traj, hand_name)))
    except (KeyError, FileNotFoundError, ValueError) as exc:
        raise ReplayError(f"{cfg.traj}: field 'hand': {exc.args[0] if exc.args else exc}") from None
    unknown = [j for j in header.joint_names if j not in hand.joint_names]
    if unknown:
        raise ReplayError(f"{cfg.traj}: field 'joint_names': not joints of hand {hand_name!r}: {', '.join(unknown)}")
    try:
        p = make_plan(cfg, hand, hand_name, list(header.joint_names), header.control_hz, header.model_xml, names)
    except ReplayError as exc:
        raise ReplayError(f"{cfg.traj}: {exc}") from None
    if p.needs_registry_object:
        for obj, scale, ep in sorted(objects):
            try:
                get_object(obj, scale=scale, base_dir=cfg.traj.parent)
            except ObjectError as exc:
                raise ReplayError(f"{cfg.traj}: episode '{ep}', field 'object': {exc}") from None
    return p


def check_device(device: str) -> None:
    """Refuse a device this machine lacks, before anything is created."""
    if device == "cpu":
        return
    from fbi_data.warp_setup import init_warp

    init_warp()
    import warp as wp

    if not device.startswith("cuda") or not wp.is_cuda_available():
        raise ReplayError(f"--device {device}: Warp finds no such device on this machine "
                          f"(CUDA available: {wp.is_cuda_available()}); use --device cpu")
    try:
        wp.get_device(device)
    except (RuntimeError, ValueError) as exc:
        raise ReplayError(f"--device {device}: {exc}") from None


def make_plan(cfg: ReplayConfig, hand, hand_name: str, joint_names: list[str], control_hz: float,
              model_xml: str | None, episode_names: list[str]) -> ReplayPlan:
    """The plan for a hand and scene known without a file (also used by closed-loop evaluation,
    which observes a live environment exactly as replay observes a trajectory)."""
    layout = _load_layout(cfg.layout or hand.default_layout, hand, "layout")
    sensor_name = cfg.sensor_layout if cfg.sensor_layout is not None else hand.default_sensor_layout
    sensor_layout = _load_layout(sensor_name, hand, "sensor_layout") if sensor_name else None
    table, parts, visual = None, None, None
    if model_xml is not None:
        import mujoco

        m = compile_model_xml(model_xml, where="field 'model_xml'")
        missing = [n for n in [hand.root_body, *hand.link_names] if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) < 0]
        if missing:
            raise ReplayError(f"field 'model_xml': hand bodies missing from the model: {', '.join(missing[:5])}")
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM)
        if gid >= 0:
            table = float(m.geom_pos[gid][2])
        try:
            parts = _vf(body_collision_meshes(m, OBJECT_BODY))
            visual = _vf(body_visual_meshes(m, OBJECT_BODY))
        except ValueError as exc:
            raise ReplayError(f"field 'model_xml': body {OBJECT_BODY!r}: {exc}") from None
    return ReplayPlan(
        cfg=cfg,
        hand=hand,
        hand_name=hand_name,
        layout=layout,
        sensor_layout=sensor_layout,
        sparse=sparse_from_dense(layout, hand),
        episode_names=list(episode_names),
        control_hz=control_hz,
        joint_names=list(joint_names),
        model_xml=model_xml,
        table_height=table,
        link_names=[n for n in hand.link_names if hand.links[n].surface is not None],
        model_object_parts=parts,
        model_object_visual=visual,
    )


def _vf(meshes) -> list[tuple[np.ndarray, np.ndarray]] | None:
    return None if meshes is None else [(np.asarray(x.vertices), np.asarray(x.faces)) for x in meshes]


def _registry_names() -> list[str]:
    from fbi_data.hands import list_hands

    return list_hands()


def _relative(traj: Path, path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() else traj.parent / p


def _load_layout(name: str | None, hand: Hand, fld: str) -> Layout:
    if not name:
        raise ReplayError(f"no default {fld} for hand {hand.name!r}; pass --{fld.replace('_', '-')}")
    try:
        layout = load_layout(name)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        raise ReplayError(f"{fld} {name!r}: {exc.args[0] if exc.args else exc}") from None
    if layout.hand != hand.name:
        raise ReplayError(f"{fld} {layout.name!r} is for hand {layout.hand!r}, the trajectory is replayed on {hand.name!r}")
    missing = [n for n in layout.link_names if n not in hand.link_names]
    if missing:
        raise ReplayError(f"{fld} {layout.name!r}: links not in hand {hand.name!r}: {', '.join(missing)}")
    return layout


@dataclass
class _SceneStructures:
    """Per-object Warp structures of a replayer: contact meshes (object, table), the link-contact
    vertex test's samples of them, the camera scene (object, hand links, table), and the contact
    parameters for this object (the winding-number sign when its mesh is not closed)."""

    contact_meshes: ContactMeshes
    samples: ObjectSamples | None  # None when the hand has no collision geometry (MANO)
    scene: SceneMeshes
    contact: ContactConfig
    object_surfaces: int  # contact meshes of the object (its convex parts, or 1), before the table


class EpisodeReplayer:
    """The per-process state of a replay: kinematics and layouts, built once."""

    def __init__(self, p: ReplayPlan):
        self.p = p
        self.kin = p.hand.kinematics(p.joint_names, p.link_names, p.model_xml, device=p.cfg.device)
        self._links = [(p.hand.links[n].surface.vertices, p.hand.links[n].surface.faces) for n in p.link_names]
        # link-level reading from each sparse link's own collision geometry
        # (MANO has no collision geometry: its link reading is the OR of each link's keypoints)
        model = compile_model_xml(p.model_xml) if p.model_xml is not None else None if p.hand.mjcf is None else p.hand.model
        self.spheres = None if model is None else link_spheres(model, p.sparse.link_names, p.cfg.link_contact)
        self._sparse_cols = np.array([p.link_names.index(n) for n in p.sparse.link_names])
        self._objects: dict[tuple[str, float], object] = {}
        self._structures: dict[tuple[str, float], _SceneStructures] = {}
        self._table = box_mesh([2.0, 2.0, TABLE_HALF_THICKNESS])  # stands in for the table plane

    def _object(self, ep: Episode):
        key = (ep.object, ep.object_scale)
        if key not in self._objects:
            self._objects[key] = get_object(ep.object, scale=ep.object_scale, base_dir=self.p.cfg.traj.parent)
        return self._objects[key]

    def object_contact_surfaces(self, ep: Episode) -> list[tuple[np.ndarray, np.ndarray]]:
        """The object surfaces contact is measured on, object frame: [(V (n, 3) m, F (m, 3))]; see
        :attr:`ReplayPlan.contact_parts`."""
        if self.p.contact_parts == "model_xml":  # the surface the file's physics simulated
            return list(self.p.model_object_parts)
        if self.p.contact_parts == "visual" and self.p.object_geometry == "model_xml":
            return self._model_visual_parts()
        obj = self._object(ep)
        surfaces = obj.convex_parts if self.p.contact_parts == "registry" else [obj.mesh]
        return [(s.vertices, s.faces) for s in surfaces]

    def object_visual_surface(self, ep: Episode) -> tuple[np.ndarray, np.ndarray, bool]:
        """The object surface the cameras see, object frame: (V (n, 3) m, F (m, 3), closed); see
        :attr:`ReplayPlan.object_geometry`."""
        if self.p.object_geometry == "registry":
            obj = self._object(ep)
            return obj.mesh.vertices, obj.mesh.faces, bool(obj.closed)
        parts = self._model_visual_parts()
        mesh = trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False) for v, f in parts])
        closed = all(trimesh.Trimesh(v, f, process=True).is_watertight for v, f in parts)
        return np.asarray(mesh.vertices), np.asarray(mesh.faces), closed

    def _model_visual_parts(self) -> list[tuple[np.ndarray, np.ndarray]]:
        # a body with only undrawn collision geoms is still seen by a real depth camera
        return list(self.p.model_object_visual or self.p.model_object_parts)

    def _scene_structures(self, ep: Episode) -> _SceneStructures:
        """The Warp structures of this episode's scene, built once per object: the hand, table and
        cameras do not change between episodes."""
        key = (ep.object, ep.object_scale)
        if key not in self._structures:
            p, device = self.p, self.p.cfg.device
            vis_v, vis_f, vis_closed = self.object_visual_surface(ep)
            contact_objects = self.object_contact_surfaces(ep)
            num_surfaces = len(contact_objects)
            bodies = [(vis_v, vis_f), *self._links]
            segments = [SEGMENT_OBJECT, *range(1, len(self._links) + 1)]
            if p.table_height is not None:
                contact_objects.append(self._table)
                bodies.append(self._table)
                segments.append(SEGMENT_STATIC)
            meshes = ContactMeshes.build(contact_objects, device=device)
            samples = None if self.spheres is None else ObjectSamples.build(meshes, p.cfg.link_contact.edge_spacing)
            # the pseudonormal inside test needs a closed surface (convex parts are); the winding number
            # tolerates the small holes of a nearly closed visual mesh
            closed = p.cfg.contact_geometry == "collision" or vis_closed
            contact = p.cfg.contact if closed else replace(p.cfg.contact, sign_method="winding")
            self._structures[key] = _SceneStructures(meshes, samples, SceneMeshes.build(bodies, segments, device=device),
                                                     contact, num_surfaces)
        return self._structures[key]

    def _keypoints(self, link_world, layout: Layout, ep: Episode) -> tuple[np.ndarray, np.ndarray]:
        """kp_world (T, K, 3) m and outward normals of a layout, world frame."""
        out = self.kin.keypoints(layout, ep.hand_qpos, ep.hand_root, link_world)
        return tuple(x.cpu().numpy() for x in out)

    def replay(self, ep: Episode, index: int) -> dict[str, np.ndarray]:
        """All dataset arrays of one episode (see docs/dataset-format.md)."""
        p, cfg = self.p, self.p.cfg
        T = ep.num_frames
        # 2. kinematics
        link_world = self.kin.link_poses(ep.hand_qpos, ep.hand_root)  # (T, L, 4, 4)
        kp_world, kp_normal = self._keypoints(link_world, p.layout, ep)
        link_pose = matrix_to_pose(link_world.cpu().numpy())  # (T, L, 7)

        # 3. contact on the object (and the table when the scene has one)
        structures = self._scene_structures(ep)
        meshes = structures.contact_meshes
        poses = [np.repeat(ep.object_pose[:, None], structures.object_surfaces, axis=1)]  # (T, n, 7)
        if p.table_height is not None:
            table_pose = np.array([0.0, 0.0, p.table_height - TABLE_HALF_THICKNESS, 1.0, 0.0, 0.0, 0.0])
            poses.append(np.broadcast_to(table_pose, (T, 1, 7)))
        obj_poses = np.concatenate(poses, axis=1)
        dt = 1.0 / p.control_hz
        layout = p.layout
        res = compute(kp_world, kp_normal, obj_poses, meshes, structures.contact, kp_link=layout.kp_link,
                      num_links=len(layout.link_names), kp_area=layout.kp_area, dt=dt, device=cfg.device)
        if res.overflow:
            raise RuntimeError(f"episode '{ep.name}': contact buffer overflow ({res.contacts_dropped} contacts dropped)")
        out = {
            "tactile": res.binary.astype(np.uint8),
            "tactile_force": res.force.astype(np.float32),
            "tactile_link": (
                p.sparse.reduce(res.binary).astype(np.uint8)
                if self.spheres is None
                else link_contact(link_world.cpu().numpy()[:, self._sparse_cols], self.spheres, obj_poses, meshes,
                                  cfg.link_contact, structures.samples)[1]
            ),
            "keypoints": kp_world.astype(np.float32),
        }
        if p.sensor_layout is not None:
            s_world, s_normal = self._keypoints(link_world, p.sensor_layout, ep)
            s = p.sensor_layout
            sres = compute(s_world, s_normal, obj_poses, meshes, structures.contact, kp_link=s.kp_link,
                           num_links=len(s.link_names), kp_area=s.kp_area, dt=dt, device=cfg.device)
            out["sensor"] = _sensor_per_frame(sres.force, p.control_hz, replace(cfg.sensor, seed=cfg.sensor.seed + index))

        # 4-6. point clouds, flow and goal cloud from Warp ray casts
        body_poses = [ep.object_pose[:, None], link_pose]
        if p.table_height is not None:
            body_poses.append(poses[1])
        scene = structures.scene
        vision = VisionConfig(**{**asdict(cfg.vision), "seed": cfg.vision.seed + index})
        pc = render_point_clouds(np.concatenate(body_poses, axis=1), scene, cfg.cameras, vision,
                                 goal_pose=ep.goal_pose, crop_points=kp_world, device=cfg.device)
        out.update(point_cloud=pc.points, point_segment=pc.segment, point_flow=pc.flow, goal_point_cloud=pc.goal_points)

        # 7. state and actions
        out["state"] = ep.hand_qpos.astype(np.float32)
        out["action"] = _actions(ep).astype(np.float32)
        out["object_pose"] = ep.object_pose.astype(np.float32)
        return out


def _sensor_per_frame(force: np.ndarray, control_hz: float, cfg: SensorModelConfig) -> np.ndarray:
    """Real-sensor readings (T, S) N as the controller sees them: at each frame, the latest
    sample of the (slower) sensor, taken at or before the frame's time."""
    readings = apply_sensor_model(force, control_hz, cfg)
    t = np.arange(len(force)) / control_hz
    sample = np.minimum(np.floor(t * cfg.rate_hz + 1e-9).astype(np.int64), len(readings.force) - 1)
    return readings.force[sample].astype(np.float32)


def _actions(ep: Episode) -> np.ndarray:
    """The file's actions, or the next frame's joint positions (absolute targets) when it has none."""
    if ep.actions is not None:
        return ep.actions
    return np.concatenate([ep.hand_qpos[1:], ep.hand_qpos[-1:]], axis=0)


# --- the task each worker runs (fbi_data.replay_executors) ---------------------------


def replay_item(replayer: EpisodeReplayer, item: tuple[int, str]) -> tuple[int, str, dict]:
    """Replay the episode ``item = (index, name)`` of the plan's file: (index, name, arrays)."""
    index, name = item
    with TrajectoryReader(replayer.p.cfg.traj) as r:
        ep = r.load_episode(name)
    return index, name, replayer.replay(ep, index)


@dataclass
class ReplaySummary:
    out: Path
    episodes: int
    skipped: int
    frames: int
    seconds: float
    contact_rate: dict[str, float]
    peak_rss_mb: float

    def format(self) -> str:
        fps = self.frames / self.seconds if self.seconds > 0 else float("nan")
        lines = [
            f"wrote {self.out}: {self.episodes} episodes, {self.frames} frames in {self.seconds:.1f} s "
            f"({fps:.1f} frames/s, peak memory {self.peak_rss_mb:.0f} MB)"
            + (f"; {self.skipped} episodes already complete (resumed)" if self.skipped else ""),
            "  contact rate per link group (fraction of frames with any keypoint in contact):",
        ]
        lines += [f"    {k:<10} {100 * v:5.1f} %" for k, v in self.contact_rate.items()]
        return "\n".join(lines)


def replay(cfg: ReplayConfig) -> ReplaySummary:
    """Replay ``cfg.traj`` into ``cfg.out``; see the module docstring for the stages."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    p = plan(cfg)
    if cfg.executor == "ray":  # before the store is made
        try:
            import_ray()
        except ModuleNotFoundError as exc:
            raise ReplayError(str(exc)) from None
    try:
        writer = DatasetWriter(cfg.out, p.attrs(), resume=cfg.resume, overwrite=cfg.overwrite, zarr_format=cfg.zarr_format)
    except DatasetError as exc:
        raise ReplayError(str(exc)) from None
    done = writer.num_episodes
    if done and list(writer.episode_names) != p.episode_names[:done]:
        raise ReplayError(f"{cfg.out}: its episodes do not match the first {done} of {cfg.traj}; use --overwrite")
    todo = list(enumerate(p.episode_names))[done:]
    groups = [p.hand.link_groups[n] for n in p.layout.link_names]
    group_names = list(dict.fromkeys(groups))
    contact_frames = {g: 0 for g in group_names}
    frames = 0
    pending: list[tuple[str, dict]] = []  # finished episodes not yet written
    bar = tqdm(total=len(todo), desc="replay", unit="ep", disable=not cfg.progress)

    def flush() -> None:
        group = list(pending)
        pending.clear()  # before the write: a failed write is not retried on the way out
        if group:
            writer.write_episodes(group)

    def consume(name: str, arrays: dict) -> None:
        nonlocal frames
        pending.append((name, arrays))
        T = len(arrays["state"])
        frames += T
        tact = arrays["tactile"]
        for g in group_names:
            cols = [i for i, gg in enumerate(groups) if gg == g]
            kp_cols = np.isin(p.layout.kp_link, cols)
            contact_frames[g] += int(np.sum(tact[:, kp_cols].any(axis=1)))
        if sum(len(a["state"]) for _, a in pending) >= cfg.write_frames:
            flush()
        bar.update(1)
        bar.set_postfix(frames=frames, fps=f"{frames / (time.perf_counter() - t0):.1f}")

    try:
        try:
            executor = make_executor(cfg.executor, EpisodeReplayer, replay_item, p, workers=cfg.workers,
                                     items=len(todo), ray_address=cfg.ray_address, device=cfg.device)
        except ExecutorUnavailable as exc:  # Ray not reached, or without the resources a task asks for
            raise ReplayError(f"{cfg.out}: {exc}") from None
        try:
            for _, name, arrays in executor.map(todo):
                consume(name, arrays)
        except WorkerLost as exc:
            raise ReplayError(
                f"{cfg.out}: {exc} after {frames} frames; the complete episodes are kept: rerun with --resume"
                + (" (or fewer --workers)" if cfg.executor == "process" else "")) from None
        finally:
            executor.close()
        flush()
        writer.finalize()
    except BaseException:
        # the episodes finished before the failure are complete: keep them for --resume; the
        # failure itself is what the caller needs to see, not a second one from this write
        with contextlib.suppress(Exception):
            flush()
        raise
    finally:
        writer.close()
        bar.close()
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if cfg.workers > 1:  # the pool's workers (Ray's run outside this process tree)
        peak += resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    return ReplaySummary(
        out=cfg.out,
        episodes=len(todo),
        skipped=done,
        frames=frames,
        seconds=time.perf_counter() - t0,
        contact_rate={g: (contact_frames[g] / frames if frames else 0.0) for g in group_names},
        peak_rss_mb=peak,
    )
