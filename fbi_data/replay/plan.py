"""Replay's plan: the whole input validated before any work (hand, joints, layouts, device, the
scene's model and objects), and where each surface replay uses comes from (:attr:`ReplayPlan.contact_parts`,
:attr:`ReplayPlan.object_geometry`)."""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fbi_data.hands import Hand, get_hand
from fbi_data.layouts.format import Layout, load_layout
from fbi_data.layouts.sparse import SparseLayout, sparse_from_dense
from fbi_data.layouts.validate import validate_layout
from fbi_data.mjmodel.bodies import OBJECT_BODY, TABLE_GEOM, body_collision_meshes, body_visual_meshes
from fbi_data.mjmodel.files import compile_model_xml
from fbi_data.objects import get_object
from fbi_data.objects.registry import ObjectError
from fbi_data.replay.config import ReplayConfig, ReplayError
from fbi_data.store_hand import hand_attrs
from fbi_data.trajectory import TrajectoryReader, validate_file
from fbi_data.trajectory.io import file_sha256
from fbi_data.vision.config import CameraConfig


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
    # model_xml or when the body has no such geom (see fbi_data.mjmodel.bodies)
    model_object_parts: list[tuple[np.ndarray, np.ndarray]] | None = None  # collision geoms
    model_object_visual: list[tuple[np.ndarray, np.ndarray]] | None = None  # drawn geoms
    episode_frames: list[int] | None = None  # frames of each episode (None without a file: closed loop)
    cameras: list[CameraConfig] | None = None  # cfg.cameras, aimed (replay.aim); None: cfg.cameras as given
    # write data/goal_pose: every episode of the file has a goal (a store resumed without one stays without)
    goal_pose: bool = False

    @property
    def aimed_cameras(self) -> list[CameraConfig]:
        """The cameras the point clouds are rendered with (and the store records)."""
        return self.cameras if self.cameras is not None else list(self.cfg.cameras)

    def batches(self, todo: list[tuple[int, str]]) -> list[list[tuple[int, str]]]:
        """The ``(index, name)`` episodes ``todo`` (in order) in consecutive batches of at most
        ``cfg.frames_per_batch`` frames (an episode longer than that is a batch alone)."""
        limit, out, frames = self.cfg.frames_per_batch, [], 0
        for item in todo:
            n = self.episode_frames[item[0]]
            if not out or frames + n > limit:
                out.append([])
                frames = 0
            out[-1].append(item)
            frames += n
        return out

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
            **hand_attrs(self.hand, self.layout),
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
            "cameras": [cam.to_dict() for cam in self.aimed_cameras],
            "vision": asdict(c.vision),
            "num_points": c.vision.num_points,
            "control_hz": self.control_hz,
            "source_file": str(c.traj.resolve()),
            "source_sha256": file_sha256(c.traj),
        }


def plan(cfg: ReplayConfig, pool: Executor | None = None) -> ReplayPlan:
    """Validate the whole input before any work (its episodes checked by ``pool``'s processes when given);
    raises :class:`ReplayError` naming file, episode and field."""
    if cfg.executor != "ray":  # Ray's workers hold the GPUs: the executor checks the cluster when it joins
        check_device(cfg.device)
    report = validate_file(cfg.traj, pool=pool)
    if not report.ok:
        raise ReplayError(report.format())
    with TrajectoryReader(cfg.traj) as r:
        header = r.header
    episodes = report.episodes  # what the validation read of each episode, in the reader's (sorted) order
    names = list(episodes)
    objects = {(e.object, e.object_scale, n) for n, e in episodes.items()}
    frames = [e.frames for e in episodes.values()]
    goals = bool(names) and all(e.goal_pose for e in episodes.values())
    hand_name = cfg.hand or header.hand
    known = _registry_names()
    hand_file = None if hand_name in known else _hand_file(cfg.traj, hand_name, given=cfg.hand is not None)
    if hand_name not in known and hand_file is None:
        where = "--hand" if cfg.hand else f"{cfg.traj}: field 'hand'"
        if Path(hand_name).suffix.lower() in (".xml", ".urdf", ".mjcf"):
            raise ReplayError(f"{where}: hand model file {hand_name!r} not found (looked here and beside {cfg.traj}); "
                              "pass --hand-model FILE")
        raise ReplayError(f"{where}: unknown hand {hand_name!r}; known hands: {', '.join(known)} "
                          "(or an MJCF/URDF file with --hand-model)")
    try:
        hand = get_hand(hand_name if hand_file is None else str(hand_file))
    except (KeyError, FileNotFoundError, ValueError) as exc:
        raise ReplayError(f"{cfg.traj}: field 'hand': {exc.args[0] if exc.args else exc}") from None
    unknown = [j for j in header.joint_names if j not in hand.joint_names]
    if unknown:
        raise ReplayError(f"{cfg.traj}: field 'joint_names': not joints of hand {hand_name!r}: {', '.join(unknown)}")
    try:
        p = make_plan(cfg, hand, hand_name, list(header.joint_names), header.control_hz, header.model_xml, names)
    except ReplayError as exc:
        raise ReplayError(f"{cfg.traj}: {exc}") from None
    p.episode_frames, p.goal_pose = frames, goals
    if p.needs_registry_object:
        for obj, scale, ep in sorted(objects):
            try:
                get_object(obj, scale=scale, base_dir=cfg.traj.parent)
            except ObjectError as exc:
                raise ReplayError(f"{cfg.traj}: episode '{ep}', field 'object': {exc}") from None
    if names and not all(c.aimed for c in cfg.cameras):
        p.cameras = _aim(p, names[0])
    return p


def _aim(p: ReplayPlan, first: str) -> list[CameraConfig]:
    """The cameras aimed at the first episode's first frame (``fbi_data.replay.aim``)."""
    from fbi_data.replay.aim import aim_cameras

    with TrajectoryReader(p.cfg.traj) as r:
        ep = r.load_episode(first)
    parts = p.model_object_visual or p.model_object_parts
    if parts is not None:
        vertices = np.concatenate([v for v, _ in parts])
    else:
        vertices = get_object(ep.object, scale=ep.object_scale, base_dir=p.cfg.traj.parent).mesh.vertices
    radius = float(np.max(np.linalg.norm(vertices, axis=1)))
    links = [n for n in p.layout.link_names if n in p.link_names]
    return aim_cameras(p.cfg.cameras, p.hand, p.joint_names, p.model_xml, links, ep.hand_qpos[0],
                       None if ep.hand_root is None else ep.hand_root[0], ep.object_pose[:, :3], radius)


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


def _hand_file(traj: Path, path: str, given: bool) -> Path | None:
    """A hand model file named ``path``: one given on the command line is looked for here first, one the
    trajectory names (relative to its own folder, as ``rollout`` writes it) beside the file first, then
    by its name alone beside the file; None when none exists."""
    p = Path(path)
    here, beside = (p, traj.parent / p) if given else (traj.parent / p, p)
    for candidate in (here, beside, traj.parent / p.name):
        if candidate.is_file():
            return candidate
    return None


def _load_layout(name: str | None, hand: Hand, fld: str) -> Layout:
    if not name:
        raise ReplayError(f"no default {fld} for hand {hand.name!r}; pass --{fld.replace('_', '-')}")
    try:
        layout = load_layout(name)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        raise ReplayError(f"{fld} {name!r}: {exc.args[0] if exc.args else exc}") from None
    if not layout.is_for(hand):
        raise ReplayError(f"{fld} {layout.name!r} is for hand {layout.hand!r} ({layout.hand_identity}), the trajectory "
                          f"is replayed on {hand.name!r} ({hand.identity}): make the layout on this hand file "
                          "(fbi-data layout auto)")
    missing = [n for n in layout.link_names if n not in hand.link_names]
    if missing:
        raise ReplayError(f"{fld} {layout.name!r}: links not in hand {hand.name!r}: {', '.join(missing)}")
    report = validate_layout(layout, hand)  # what `fbi-data layout validate` refuses, replay refuses
    if not report.ok:
        raise ReplayError(f"{fld} {name!r}: {report.errors[0]} ({len(report.errors)} problem(s): fbi-data layout "
                          f"validate {layout.path or name} lists them)")
    return layout
