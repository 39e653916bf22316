"""Hands that are a rigid body tree in MuJoCo: MJCF or URDF files (Shadow, Allegro, a user's own hand).

A :class:`MjcfHand` holds the MJCF of the hand alone (a ``<mujoco>`` document whose worldbody
contains the hand, mesh paths absolute) and implements the :class:`~fbi_data.hands.base.Hand`
protocol from it: joints with limits, per-link geometry in the link (body) frame, finger groups
from the tree, MuJoCo poses and pytorch-kinematics FK.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import mujoco
import numpy as np
import trimesh

from fbi_data.hands.base import PALM_GROUP, READABLE_CURL, LinkGeometry, group_by_prefix
from fbi_data.mjmodel.geoms import geom_trimesh
from fbi_data.transforms import pose_to_matrix


@dataclass
class MjcfHand:
    """A hand as a MuJoCo body tree (see module docstring).

    mjcf: MJCF text of the hand alone; ``root_body`` is the body whose world pose
    ``hand_root`` in the ``fbi-rl`` format gives.
    """

    name: str
    mjcf: str
    root_body: str
    description: str = ""
    #: extra MuJoCo assets (file name -> bytes) needed to compile ``mjcf``
    assets: dict[str, bytes] = field(default_factory=dict)
    #: (3,) m world position where an object starts above the palm, when the hand's own world
    #: defines one (the Shadow's gymnasium-robotics scene); None: found from the palm's geometry
    object_rest: tuple[float, float, float] | None = None
    default_layout: str | None = None
    default_sensor_layout: str | None = None
    #: finger-group labels by name prefix (Shadow: ``th`` -> ``thumb``); see ``base.group_by_prefix``
    group_labels: dict[str, str] = field(default_factory=dict)
    #: sha256 (hex) of the model file the hand was read from; None for a built-in hand
    file_sha256: str | None = None
    #: (camera position, look-at point) m world of the hand's own scene, which replay's cameras keep when
    #: given no pose (the Shadow's gymnasium-robotics view); None: replay aims them (``fbi_data.replay.aim``)
    camera_view: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    skinned = False

    @property
    def identity(self) -> str:
        """``sha256:<hex>`` of the model file, or the registry name (see ``Hand``)."""
        return f"sha256:{self.file_sha256}" if self.file_sha256 else self.name

    def spec(self) -> mujoco.MjSpec:
        """A fresh MjSpec of the hand (callers may edit it)."""
        return mujoco.MjSpec.from_string(self.mjcf, assets=self.assets or None)

    @cached_property
    def model(self) -> mujoco.MjModel:
        """The compiled hand on its own (fixed root)."""
        return self.spec().compile()

    @cached_property
    def joint_names(self) -> list[str]:
        """Hinge/slide joint names in qpos order (the hand has no free joint)."""
        m = self.model
        return [m.joint(i).name for i in range(m.njnt) if m.jnt_type[i] != mujoco.mjtJoint.mjJNT_FREE]

    @cached_property
    def joint_limits(self) -> np.ndarray:
        """(J, 2) lower/upper joint limits, rad or m; unlimited joints get +-inf."""
        m = self.model
        out = []
        for name in self.joint_names:
            j = m.joint(name)
            out.append(j.range if m.jnt_limited[j.id] else [-np.inf, np.inf])
        return np.asarray(out, dtype=np.float64)

    @cached_property
    def actuator_names(self) -> list[str]:
        m = self.model
        return [m.actuator(i).name for i in range(m.nu)]

    @cached_property
    def link_names(self) -> list[str]:
        """Bodies below the root that carry at least one geom, in body order."""
        m = self.model
        root = m.body(self.root_body).id
        names = []
        for b in range(1, m.nbody):
            if _is_descendant(m, b, root) and m.body_geomnum[b] > 0:
                names.append(m.body(b).name)
        return names

    @cached_property
    def links(self) -> dict[str, LinkGeometry]:
        """Per-link visual and collision meshes in the link frame."""
        return {name: _link_geometry(self.model, name) for name in self.link_names}

    @cached_property
    def contact_links(self) -> list[str]:
        """Links moved by a joint that carry geometry (the sparse link-wise reading's columns): a body
        with a joint of its own or below one (a fingertip body welded to its distal link)."""
        m = self.model

        def moved(b: int) -> bool:
            while b > 0:
                if m.body_jntnum[b] > 0:
                    return True
                b = int(m.body_parentid[b])
            return False

        return [n for n in self.link_names if moved(m.body(n).id)]

    @cached_property
    def link_parents(self) -> dict[str, str | None]:
        m = self.model
        return {m.body(i).name: (m.body(int(m.body_parentid[i])).name if m.body_parentid[i] > 0 else None)
                for i in range(1, m.nbody)}

    @cached_property
    def link_groups(self) -> dict[str, str]:
        """``palm`` for the palm and the links above it; each chain below the palm a finger."""
        from fbi_data.hands.geometry import palm_link

        m = self.model
        palm = m.body(palm_link(self)).id
        chains: dict[int, list[str]] = {}
        groups = {}
        for n in self.link_names:
            b = m.body(n).id
            if b == palm or not _is_descendant(m, b, palm):
                groups[n] = PALM_GROUP
                continue
            while int(m.body_parentid[b]) != palm:  # the palm's child this link hangs from
                b = int(m.body_parentid[b])
            chains.setdefault(b, []).append(n)
        return groups | group_by_prefix(list(chains.values()), self.group_labels)

    def readable_pose(self, curl: float = READABLE_CURL) -> np.ndarray:
        """A joint vector with every flexion joint a fraction ``curl`` into its range (open, slightly curled).

        Joints whose range straddles zero about evenly (abduction, wrist) stay at zero.
        """
        q = np.zeros(len(self.joint_limits))
        for i, (lo, hi) in enumerate(self.joint_limits):
            if not (np.isfinite(lo) and np.isfinite(hi)) or max(abs(lo), abs(hi)) < 1.2 * min(abs(lo), abs(hi)):
                continue  # symmetric range: abduction / rotation, keep neutral
            q[i] = np.clip(curl * (hi if abs(hi) > abs(lo) else lo), lo, hi)
        return q

    def link_transforms(self, q: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """(4, 4) world transform of every link for joint vector ``q`` (MuJoCo ``mj_kinematics``)."""
        m = self.model
        d = mujoco.MjData(m)
        if q is not None:
            for name, val in zip(self.joint_names, q):
                d.qpos[m.jnt_qposadr[m.joint(name).id]] = val
        mujoco.mj_kinematics(m, d)
        return {name: pose_to_matrix(np.concatenate([d.xpos[m.body(name).id], d.xquat[m.body(name).id]]))
                for name in self.link_names}

    def kinematics(self, joint_names: list[str], link_names: list[str] | None = None, model_xml: str | None = None,
                   device: str = "cpu"):
        """pytorch-kinematics FK; ``model_xml`` (a trajectory's scene) places the root where it was simulated."""
        from fbi_data.kinematics.fk import HandKinematics

        if model_xml is not None:
            from fbi_data.mjmodel.files import resolve_model_xml

            xml, assets = resolve_model_xml(model_xml)
        else:
            xml, assets = self.mjcf, self.assets
        return HandKinematics(xml, self.root_body, link_names or self.link_names, joint_names, assets, device=device)


def _is_descendant(m: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = m.body_parentid[body]
    return ancestor == 0


def _is_collision_geom(m: mujoco.MjModel, g: int) -> bool:
    return bool(m.geom_contype[g] or m.geom_conaffinity[g])


def _link_geometry(m: mujoco.MjModel, body_name: str) -> LinkGeometry:
    b = m.body(body_name).id
    visual, collision = [], []
    for g in range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b]):
        mesh = geom_trimesh(m, g)
        if mesh is None:
            continue
        (collision if _is_collision_geom(m, g) else visual).append(mesh)
    merge = lambda ms: trimesh.util.concatenate(ms) if ms else None  # noqa: E731
    return LinkGeometry(body_name, merge(visual), merge(collision))


def hand_from_file(path: Path, root_body: str | None = None) -> MjcfHand:
    """A hand from a user MJCF (or URDF, which MuJoCo also reads); meshes and textures resolve as MuJoCo
    resolves them (relative to the file, its ``meshdir`` and ``texturedir``). The root is the first body
    under the worldbody whose subtree has a hinge or slide joint (a scene's floor, free objects and mocap
    targets are skipped), unless ``root_body`` names it."""
    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"{path}: hand model file not found")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        model = spec.compile()
    except Exception as exc:  # mujoco raises ValueError with the parser message
        raise ValueError(f"{path}: MuJoCo cannot load this hand model: {exc}") from None
    if root_body is None:
        root_body = _root_body(model, path)
    elif mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root_body) < 0:
        raise ValueError(f"{path}: no body {root_body!r}")
    # Re-serialise with absolute asset folders so the text compiles from anywhere (MuJoCo resolves a
    # file against meshdir / texturedir, which are relative to the model file).
    spec.meshdir = str(Path(path.parent, spec.meshdir or "").resolve())
    spec.texturedir = str(Path(path.parent, spec.texturedir or "").resolve())
    return MjcfHand(name=str(path), mjcf=spec.to_xml(), root_body=root_body, description=f"user model {path}",
                    file_sha256=hashlib.sha256(path.read_bytes()).hexdigest())


def _root_body(model: mujoco.MjModel, path: Path) -> str:
    """The first worldbody child with a hinge or slide joint below it (see :func:`hand_from_file`)."""
    moving = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    roots = [b for b in range(1, model.nbody) if model.body_parentid[b] == 0]
    if not roots:
        raise ValueError(f"{path}: the model has no body under the worldbody")
    for r in roots:
        if any(int(model.jnt_type[j]) in moving and _is_descendant(model, int(model.jnt_bodyid[j]), r)
               for j in range(model.njnt)):
            return model.body(r).name
    names = ", ".join(model.body(r).name or f"body {r}" for r in roots)
    raise ValueError(f"{path}: no body under the worldbody has a hinge or slide joint (a hand moves its fingers); "
                     f"bodies: {names}")
