"""The per-episode pipeline: :class:`EpisodeReplayer` turns one episode into the dataset's arrays.

Its stages, each in its own module:

2. forward kinematics of links and keypoints  (``fbi_data.kinematics``)
3. dense contact + sparse link-wise + sensor-model readings  (``fbi_data.contact``)
4. partial point clouds seen by the camera(s)  (``fbi_data.vision``)
5. ground-truth point flow  (``fbi_data.vision``, from the same ray hits)
6. the goal point cloud  (``fbi_data.vision``)
7. robot state and actions  (from the file)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import trimesh

from fbi_data.contact import ContactConfig, ContactEngine, ContactMeshes, box_mesh
from fbi_data.contact.link_contact import LinkContactEngine, ObjectEdges, link_spheres
from fbi_data.contact.sensor_model import SensorModelConfig, apply_sensor_model
from fbi_data.kinematics import matrix_to_pose_torch
from fbi_data.layouts.footprint import footprints
from fbi_data.layouts.format import Layout
from fbi_data.mjmodel.files import compile_model_xml
from fbi_data.objects import get_object
from fbi_data.replay.plan import ReplayPlan
from fbi_data.trajectory import Episode, TrajectoryReader
from fbi_data.transforms import matrix_to_pose
from fbi_data.vision import FarthestPointSampler, PointCloudRenderer, RayCaster, SceneMeshes, VisionConfig
from fbi_data.vision.scene import SEGMENT_OBJECT, SEGMENT_STATIC

#: half thickness of the box standing in for the table plane in contact queries (m)
TABLE_HALF_THICKNESS = 0.05


@dataclass
class _SceneStructures:
    """Per-object Warp structures of a replayer, built once and reused by every batch of the object:
    contact meshes (object, table), the link-contact edge test's edges of the object, the camera scene
    (object, hand links, table), the contact parameters for this object (the winding-number sign when
    its mesh is not closed), and the stage engines that own the device buffers of a batch (see
    docs/replay.md, "Stage engines")."""

    contact_meshes: ContactMeshes
    edges: ObjectEdges | None  # None when the hand has no collision geometry (MANO)
    scene: SceneMeshes
    contact: ContactConfig
    object_surfaces: int  # contact meshes of the object (its convex parts, or 1), before the table
    dense: ContactEngine  # the layout's keypoints
    sensor: ContactEngine | None  # the sensor layout's taxels (None without one)
    links: LinkContactEngine | None  # the sparse links' collision geometry (None for MANO)
    renderer: PointCloudRenderer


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
        self._footprint: dict[str, object] = {}  # layout hash -> its contact.engine.Footprint
        self._table = box_mesh([2.0, 2.0, TABLE_HALF_THICKNESS])  # stands in for the table plane
        # the point-cloud stage's largest buffers (the rays of a cast, FPS scratch), shared by the objects' renderers
        self._sampler = FarthestPointSampler(p.cfg.device)
        self._ray_outputs = RayCaster.output_buffers(p.cfg.device)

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
            # a link touches the object, not the table (a hand mounted low rests on it in every frame)
            object_meshes = meshes if p.table_height is None else ContactMeshes.build(contact_objects[:num_surfaces],
                                                                                        device=device)
            edges = None if self.spheres is None else ObjectEdges.build(object_meshes)
            # the pseudonormal inside test needs a closed surface (convex parts are); the winding number
            # tolerates the small holes of a nearly closed visual mesh
            closed = p.cfg.contact_geometry == "collision" or vis_closed
            contact = p.cfg.contact if closed else replace(p.cfg.contact, sign_method="winding")
            scene = SceneMeshes.build(bodies, segments, device=device)
            capacity = min(contact.batch_frames, p.cfg.frames_per_batch)  # grown by a longer episode alone

            def engine(layout: Layout) -> ContactEngine:
                return ContactEngine(meshes, contact, layout.num_keypoints, layout.kp_link, len(layout.link_names),
                                     layout.kp_area, capacity, device, kp_footprint=self._footprints(layout))

            self._structures[key] = _SceneStructures(
                meshes, edges, scene, contact, num_surfaces, dense=engine(p.layout),
                sensor=None if p.sensor_layout is None else engine(p.sensor_layout),
                links=None if self.spheres is None else LinkContactEngine(self.spheres, object_meshes, p.cfg.link_contact,
                                                                          edges),
                renderer=PointCloudRenderer(scene, p.aimed_cameras, self._sampler, self._ray_outputs))
        return self._structures[key]

    def _footprints(self, layout: Layout):
        """Each keypoint's footprint on its link (``fbi_data.layouts.footprint``), once per layout; None when
        the footprint is off."""
        if not self.p.cfg.contact.taxel_footprint:
            return None
        if layout.hash not in self._footprint:
            self._footprint[layout.hash] = footprints(layout, self.p.hand)
        return self._footprint[layout.hash]

    def _keypoints(self, link_world, layout: Layout, hand_qpos, hand_root) -> tuple:
        """kp_world (T, K, 3) m and outward normals of a layout, world frame, float64: numpy arrays on the
        CPU, torch tensors on a CUDA device (contact and the crop boxes read them there)."""
        out = self.kin.keypoints(layout, hand_qpos, hand_root, link_world)
        return out if link_world.is_cuda else tuple(x.cpu().numpy() for x in out)

    def replay(self, ep: Episode, index: int) -> dict[str, np.ndarray]:
        """All dataset arrays of one episode (see docs/dataset-format.md); ``index``: its place in the
        file, which seeds its depth noise, point sampling and sensor noise."""
        return self._replay_together([(index, ep)])[0]

    def replay_batch(self, episodes: list[tuple[int, Episode]]) -> list[dict[str, np.ndarray]]:
        """The arrays of each ``(index, episode)``, in order, each exactly what :meth:`replay` gives it:
        the episodes of one object (the key of the per-object structures) go through every stage
        together, their frames laid end to end (slip and flow stop at each episode's ends, each keeps
        its own seeds), then the results are split per episode."""
        if len(episodes) == 1 or self.p.cfg.vision.max_candidates is not None:
            # one episode; or candidate subsets, drawn from one generator per episode's render call
            return [self.replay(ep, index) for index, ep in episodes]
        groups: dict[tuple, list[int]] = {}
        for i, (_, ep) in enumerate(episodes):
            groups.setdefault((ep.object, ep.object_scale, ep.hand_root is None), []).append(i)
        out: list[dict | None] = [None] * len(episodes)
        for members in groups.values():
            for i, arrays in zip(members, self._replay_together([episodes[i] for i in members]), strict=True):
                out[i] = arrays
        return out

    def _replay_together(self, episodes: list[tuple[int, Episode]]) -> list[dict[str, np.ndarray]]:
        """Every stage once over the episodes' frames laid end to end (all of one object, all with or
        all without ``hand_root``); the arrays split per episode."""
        p, cfg = self.p, self.p.cfg
        indices = [index for index, _ in episodes]
        eps = [ep for _, ep in episodes]
        lengths = [ep.num_frames for ep in eps]
        T = sum(lengths)
        hand_qpos = np.concatenate([ep.hand_qpos for ep in eps])
        hand_root = None if eps[0].hand_root is None else np.concatenate([ep.hand_root for ep in eps])
        object_pose = np.concatenate([ep.object_pose for ep in eps])
        # 2. kinematics
        link_world = self.kin.link_poses(hand_qpos, hand_root)  # (T, L, 4, 4)
        kp_world, kp_normal = self._keypoints(link_world, p.layout, hand_qpos, hand_root)
        link_world_host = link_world.cpu().numpy()  # one device-to-host copy, for link contact's culls
        # (T, L, 7); on CUDA made on the device, where the host formula was a tenth of a batch's main thread
        link_pose = (matrix_to_pose(link_world_host) if link_world.device.type == "cpu"
                     else matrix_to_pose_torch(link_world).cpu().numpy())

        # 3. contact on the object (and the table when the scene has one)
        structures = self._scene_structures(eps[0])
        poses = [np.repeat(object_pose[:, None], structures.object_surfaces, axis=1)]  # (T, n, 7)
        if p.table_height is not None:
            table_pose = np.array([0.0, 0.0, p.table_height - TABLE_HALF_THICKNESS, 1.0, 0.0, 0.0, 0.0])
            poses.append(np.broadcast_to(table_pose, (T, 1, 7)))
        obj_poses = np.concatenate(poses, axis=1)
        dt = 1.0 / p.control_hz
        res = structures.dense.compute(kp_world, kp_normal, obj_poses, dt, lengths, fields=("binary", "force"))
        if res.overflow:
            names = ", ".join(f"'{ep.name}'" for ep in eps)
            raise RuntimeError(f"episode {names}: contact buffer overflow ({res.contacts_dropped} contacts dropped)")
        out = {
            "tactile": res.binary.astype(np.uint8),
            "tactile_force": res.force.astype(np.float32),
            "tactile_link": (
                p.sparse.reduce(res.binary).astype(np.uint8)
                if structures.links is None
                else structures.links.compute(link_world_host[:, self._sparse_cols],
                                              obj_poses[:, : structures.object_surfaces],
                                              link_pose=link_pose[:, self._sparse_cols])[1]
            ),
            "keypoints": _float32_host(kp_world),
        }
        sensor_force = None
        if p.sensor_layout is not None:
            s_world, s_normal = self._keypoints(link_world, p.sensor_layout, hand_qpos, hand_root)
            sensor_force = structures.sensor.compute(s_world, s_normal, obj_poses, dt, lengths, fields=("force",)).force

        # 4-6. point clouds, flow and goal cloud from Warp ray casts
        body_poses = [object_pose[:, None], link_pose]
        if p.table_height is not None:
            body_poses.append(poses[1])
        seeds = [cfg.vision.seed + index for index in indices]
        vision = VisionConfig(**{**asdict(cfg.vision), "seed": seeds[0]})
        one = len(eps) == 1
        pc = structures.renderer.render(np.concatenate(body_poses, axis=1), vision,
                                        goal_pose=eps[0].goal_pose if one else [ep.goal_pose for ep in eps],
                                        crop_points=kp_world, episode_lengths=lengths, episode_seeds=seeds)
        out.update(point_cloud=pc.points, point_segment=pc.segment, point_flow=pc.flow, goal_point_cloud=pc.goal_points)

        # split per episode; 7. state and actions, the sensor model (its filter and noise run per episode)
        bounds = np.cumsum(lengths)[:-1]
        split = {name: np.split(value, bounds) if not one else [value] for name, value in out.items()}
        sensor_split = None if sensor_force is None else (np.split(sensor_force, bounds) if not one else [sensor_force])
        results = []
        for e, (index, ep) in enumerate(episodes):
            arrays = {name: parts[e] for name, parts in split.items()}
            if sensor_split is not None:
                arrays["sensor"] = _sensor_per_frame(sensor_split[e], p.control_hz,
                                                     replace(cfg.sensor, seed=cfg.sensor.seed + index))
            arrays["state"] = ep.hand_qpos.astype(np.float32)
            arrays["action"] = _actions(ep).astype(np.float32)
            arrays["object_pose"] = ep.object_pose.astype(np.float32)
            if p.goal_pose:
                arrays["goal_pose"] = ep.goal_pose_per_frame().astype(np.float32)
            results.append(arrays)
        return results


def _float32_host(x) -> np.ndarray:
    """``x`` as a float32 host array; a device tensor is rounded there (half the copy, the same values)."""
    if isinstance(x, np.ndarray):
        return x.astype(np.float32)
    return x.to(torch.float32).cpu().numpy()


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


# --- the task each worker runs (fbi_data.replay.executors) ---------------------------


def replay_items(replayer: EpisodeReplayer, items: list[tuple[int, str]] | list[tuple[int, Episode]]
                 ) -> list[tuple[int, str, dict]]:
    """Replay the episodes ``items`` of the plan's file as one batch: [(index, name, arrays)]. ``items``:
    ``[(index, name)]``, read here, or ``[(index, episode)]`` read ahead (``fbi_data.replay.reading``)."""
    episodes = items
    if items and isinstance(items[0][1], str):
        with TrajectoryReader(replayer.p.cfg.traj) as r:
            episodes = [(index, r.load_episode(name)) for index, name in items]
    arrays = replayer.replay_batch(episodes)
    return [(index, ep.name, a) for (index, ep), a in zip(episodes, arrays, strict=True)]
