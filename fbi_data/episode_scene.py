"""The scene of a stored episode: hand and object meshes posed frame by frame, from what the store records.

A store records the hand joint positions (``state``), the keypoints in the world frame, the object
pose, its hand and layout (``fbi_data.store_hand``) and the trajectory it was replayed from. The hand is posed with the
toolkit's own forward kinematics (``fbi_data.kinematics``) at the model's root placement, then moved
by the one rigid motion per frame that lays its keypoints on the stored ones (the hand root of the
trajectory is not stored; a rigid hand's keypoints fix it exactly). A hand whose keypoints miss the
stored ones by more than ``MAX_FIT_ERROR`` is not drawn, with the reason in ``notes``. The object mesh
comes from the source trajectory (its ``model_xml`` body ``object``, or the registry object the episode
names) when that file is still where the store says and its sha256 matches; otherwise only its points
are drawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh

from fbi_data.dataset import DatasetReader, open_dataset
from fbi_data.store_hand import store_hand

#: m, largest keypoint distance between the posed hand and the stored keypoints for the hand to be drawn
MAX_FIT_ERROR = 2e-3


@dataclass
class EpisodeScene:
    """Everything needed to draw one stored episode (T frames).

    arrays: the episode's ``data/`` arrays (numpy). link_meshes: name -> mesh in the link frame (rigid
    hands). link_world: (T, L, 4, 4) world transforms of ``link_meshes`` in that order, or None.
    skinned: (vertices (T, V, 3) m, faces (F, 3)) of a MANO hand's mesh, or None. object_mesh: the object
    surface in the object frame (m), or None. keypoint_normals: (T, K, 3) unit outward normals of the stored
    keypoints on the posed hand, or None. notes: why a part is missing.
    """

    store: Path
    episode: int
    name: str
    arrays: dict[str, np.ndarray]
    attrs: dict
    layout: object | None = None
    link_meshes: dict[str, trimesh.Trimesh] = field(default_factory=dict)
    link_world: np.ndarray | None = None
    skinned: tuple[np.ndarray, np.ndarray] | None = None
    object_mesh: trimesh.Trimesh | None = None
    keypoint_normals: np.ndarray | None = None
    hand_fit_error: float = float("nan")
    notes: list[str] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return len(self.arrays["keypoints"])

    def hand_meshes(self, t: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """[(name, vertices_world (n, 3) m, faces (m, 3))] of the hand at frame ``t``."""
        if self.skinned is not None:
            return [("hand", self.skinned[0][t], self.skinned[1])]
        if self.link_world is None:
            return []
        out = []
        for (name, mesh), T in zip(self.link_meshes.items(), self.link_world[t]):
            out.append((name, mesh.vertices @ T[:3, :3].T + T[:3, 3], np.asarray(mesh.faces)))
        return out

    def object_world(self, t: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices_world (n, 3) m, faces) of the object at frame ``t``, or None."""
        if self.object_mesh is None:
            return None
        from fbi_data.transforms import transform_points

        return transform_points(self.arrays["object_pose"][t], np.asarray(self.object_mesh.vertices)), np.asarray(
            self.object_mesh.faces)


def load_episode_scene(store: str | Path | DatasetReader, episode: int) -> EpisodeScene:
    """The scene of episode ``episode`` of ``store`` (committed episodes only)."""
    ds = store if isinstance(store, DatasetReader) else open_dataset(store)
    arrays = ds.episode(episode)
    index = episode % ds.num_episodes
    scene = EpisodeScene(store=ds.path, episode=index, name=ds.episode_names[index] if index < len(ds.episode_names)
                         else str(index), arrays=arrays, attrs=ds.attrs)
    source = _source_trajectory(ds.attrs, scene.notes)
    stored = store_hand(ds.attrs, source["path"].parent if source else None)
    scene.layout, hand = stored.layout, stored.hand
    scene.notes += stored.notes
    if hand is not None and scene.layout is not None:
        _pose_hand(scene, hand, source)
    scene.object_mesh = _object_mesh(ds.attrs, source, scene.name, scene.notes)
    return scene


def _source_trajectory(attrs: dict, notes: list[str]) -> dict | None:
    """Joint names, model_xml and per-episode objects of the store's source file, if it is still there."""
    from fbi_data.trajectory import TrajectoryReader
    from fbi_data.trajectory.io import file_sha256

    path = Path(str(attrs.get("source_file", "")))
    if not path.is_file():
        notes.append(f"source trajectory {path} not found: no object mesh (its points are drawn)")
        return None
    if file_sha256(path) != attrs.get("source_sha256"):
        notes.append(f"source trajectory {path} changed since the replay (sha256 differs): not used")
        return None
    with TrajectoryReader(path) as r:
        objects = {n: r.episode_object(n) for n in r.episode_names}
        return {"path": path, "joint_names": list(r.header.joint_names), "model_xml": r.header.model_xml,
                "objects": objects}


def _pose_hand(scene: EpisodeScene, hand, source: dict | None) -> None:
    state = scene.arrays["state"]
    joint_names = source["joint_names"] if source else list(hand.joint_names)
    if state.shape[1] != len(joint_names):
        scene.notes.append(f"state has {state.shape[1]} columns, hand {hand.name!r} {len(joint_names)} joints: no hand mesh")
        return
    layout = scene.layout
    with torch.no_grad():
        links = hand.link_names if hand.skinned else [n for n in hand.link_names if hand.links[n].surface is not None]
        kin = hand.kinematics(joint_names, links)
        link_world_t = kin.link_poses(state)
        kp, nrm = (x.numpy() for x in kin.keypoints(layout, state, None, link_world_t))
        link_world = link_world_t.numpy()
        if hand.skinned:
            verts = hand.vertices(state[:, [joint_names.index(j) for j in hand.joint_names]]).numpy()
    R, p = rigid_fit(kp, scene.arrays["keypoints"].astype(np.float64))  # (T, 3, 3), (T, 3)
    moved = np.einsum("tij,tkj->tki", R, kp) + p[:, None]
    scene.hand_fit_error = float(np.linalg.norm(moved - scene.arrays["keypoints"], axis=-1).max())
    if scene.hand_fit_error > MAX_FIT_ERROR:
        scene.notes.append(f"the hand's keypoints miss the stored ones by {scene.hand_fit_error * 1e3:.1f} mm: "
                           "no hand mesh")
        return
    scene.keypoint_normals = np.einsum("tij,tkj->tki", R, nrm)
    if hand.skinned:
        scene.skinned = (np.einsum("tij,tvj->tvi", R, verts) + p[:, None], np.asarray(hand.faces))
        return
    fix = np.tile(np.eye(4), (len(R), 1, 1))
    fix[:, :3, :3], fix[:, :3, 3] = R, p
    scene.link_world = fix[:, None] @ link_world
    scene.link_meshes = {n: hand.links[n].surface for n in links}


def rigid_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the rotation R (T, 3, 3) and translation p (T, 3) m minimising |R a + p - b| (Kabsch);
    a, b: (T, K, 3) m."""
    ca, cb = a.mean(1, keepdims=True), b.mean(1, keepdims=True)
    H = np.einsum("tki,tkj->tij", a - ca, b - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.transpose(0, 2, 1) @ U.transpose(0, 2, 1)))
    D = np.tile(np.eye(3), (len(a), 1, 1))
    D[:, 2, 2] = d
    R = Vt.transpose(0, 2, 1) @ D @ U.transpose(0, 2, 1)
    return R, cb[:, 0] - np.einsum("tij,tj->ti", R, ca[:, 0])


def _object_mesh(attrs: dict, source: dict | None, episode: str, notes: list[str]) -> trimesh.Trimesh | None:
    if source is None:
        return None
    if attrs.get("object_geometry") == "model_xml" and source["model_xml"]:
        from fbi_data.mjmodel.bodies import OBJECT_BODY, body_collision_meshes, body_visual_meshes
        from fbi_data.mjmodel.files import compile_model_xml

        model = compile_model_xml(source["model_xml"], where=f"{source['path']}: model_xml")
        meshes = body_visual_meshes(model, OBJECT_BODY) or body_collision_meshes(model, OBJECT_BODY)
        return trimesh.util.concatenate(meshes) if meshes else None
    from fbi_data.objects import get_object
    from fbi_data.objects.registry import ObjectError

    if episode not in source["objects"]:
        notes.append(f"episode {episode!r} is not in {source['path']}: no object mesh")
        return None
    name, scale = source["objects"][episode]
    try:
        return get_object(name, scale=scale, base_dir=source["path"].parent).mesh
    except ObjectError as exc:
        notes.append(f"object {name!r}: {exc}: no object mesh")
        return None
