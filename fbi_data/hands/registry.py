"""Registry of hand models backed by MJCF.

A :class:`HandModel` holds the MJCF of the hand alone (a ``<mujoco>`` document whose
worldbody contains the hand, mesh paths absolute) plus the facts the rest of the
toolkit needs: root body, joints with limits, actuators and per-link geometry in
the link (body) frame.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import mujoco
import numpy as np
import trimesh


@dataclass
class LinkGeometry:
    """Geometry of one link (MuJoCo body), all in the link frame, metres.

    visual: the link's visual meshes merged (None when the link has none).
    collision: the link's collision geoms meshed (capsules/boxes tessellated).
    """

    name: str
    visual: trimesh.Trimesh | None
    collision: trimesh.Trimesh | None

    @property
    def surface(self) -> trimesh.Trimesh | None:
        """The mesh cameras see: visual if any, else collision."""
        return self.visual if self.visual is not None else self.collision

    @property
    def contact_surface(self) -> trimesh.Trimesh | None:
        """The surface that touches in simulation, where keypoints belong: collision if any, else visual.

        Replayed states come from MuJoCo's collision geometry; keypoints on a visual mesh that
        lies millimetres inside or outside it would miss or invent contacts."""
        return self.collision if self.collision is not None else self.visual


@dataclass
class HandModel:
    """A hand as the toolkit sees it.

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


def _is_descendant(m: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = m.body_parentid[body]
    return ancestor == 0


#: geom types :func:`geom_trimesh` meshes (the others, planes and height fields, have no closed surface)
MESHABLE_GEOM_TYPES = frozenset(int(t) for t in (mujoco.mjtGeom.mjGEOM_MESH, mujoco.mjtGeom.mjGEOM_CAPSULE,
                                                  mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE,
                                                  mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_ELLIPSOID))


def geom_trimesh(m: mujoco.MjModel, g: int, sphere_subdivisions: int = 3, sections: int = 24,
                 capsule_count: tuple[int, int] = (48, 24)) -> trimesh.Trimesh | None:
    """Mesh of geom ``g`` in its body's frame, or None for planes (and other open geoms).

    Primitives are tessellated: spheres and ellipsoids as icospheres of ``sphere_subdivisions``,
    cylinders with ``sections`` segments around, capsules with trimesh's ``count=capsule_count``
    (the default's inner error is below 0.03 mm; trimesh's capsule is not closed for every count,
    e.g. (128, 64)).
    """
    gtype = m.geom_type[g]
    if int(gtype) not in MESHABLE_GEOM_TYPES:
        return None
    size = m.geom_size[g]
    if gtype == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[g]
        va, vn = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        fa, fn = m.mesh_faceadr[mid], m.mesh_facenum[mid]
        mesh = trimesh.Trimesh(m.mesh_vert[va : va + vn].copy(), m.mesh_face[fa : fa + fn].copy(), process=False)
    elif gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=list(capsule_count))
    elif gtype == mujoco.mjtGeom.mjGEOM_BOX:
        mesh = trimesh.creation.box(extents=2 * size[:3])
    elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=sphere_subdivisions, radius=size[0])
    elif gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=sections)
    else:  # ellipsoid
        mesh = trimesh.creation.icosphere(subdivisions=sphere_subdivisions, radius=1.0)
        mesh.apply_scale(size[:3])
    from fbi_data.transforms import pose_to_matrix

    mesh.apply_transform(pose_to_matrix(np.concatenate([m.geom_pos[g], m.geom_quat[g]])))
    return mesh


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


# --- registry -----------------------------------------------------------------

_REGISTRY: dict[str, Callable[[], HandModel]] = {}
_CACHE: dict[str, HandModel] = {}


def register_hand(name: str, factory: Callable[[], HandModel]) -> None:
    """Register a hand under ``name``; ``factory`` builds it on first use."""
    _REGISTRY[name] = factory


def list_hands() -> list[str]:
    _load_builtin_hands()
    return sorted(_REGISTRY)


def get_hand(name_or_path: str) -> HandModel:
    """A registered hand by name, or a hand loaded from an MJCF file path.

    For a path, the root body is the first child of the worldbody.
    """
    _load_builtin_hands()
    if name_or_path in _CACHE:
        return _CACHE[name_or_path]
    if name_or_path in _REGISTRY:
        hand = _REGISTRY[name_or_path]()
    elif os.path.sep in name_or_path or name_or_path.endswith((".xml", ".mjcf", ".urdf")):
        hand = hand_from_file(Path(name_or_path))
    else:
        raise KeyError(f"unknown hand {name_or_path!r}; registered hands: {', '.join(sorted(_REGISTRY))}")
    _CACHE[name_or_path] = hand
    return hand


def hand_from_file(path: Path, root_body: str | None = None) -> HandModel:
    """A hand from a user MJCF (or URDF, which MuJoCo also reads); meshes resolve relative to the file."""
    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"{path}: hand model file not found")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        model = spec.compile()
    except Exception as exc:  # mujoco raises ValueError with the parser message
        raise ValueError(f"{path}: MuJoCo cannot load this hand model: {exc}") from None
    if root_body is None:
        roots = [model.body(b).name for b in range(1, model.nbody) if model.body_parentid[b] == 0]
        if not roots:
            raise ValueError(f"{path}: the model has no body under the worldbody")
        root_body = roots[0]
    # Re-serialise with absolute mesh paths so the text compiles from anywhere.
    spec.meshdir = str(Path(path.parent, spec.meshdir or "").resolve())
    return HandModel(name=str(path), mjcf=spec.to_xml(), root_body=root_body, description=f"user model {path}")


_BUILTINS_LOADED = False


def _load_builtin_hands() -> None:
    global _BUILTINS_LOADED
    if _BUILTINS_LOADED:
        return
    _BUILTINS_LOADED = True
    from fbi_data.hands import shadow  # noqa: F401  (registers itself)

    for mod in ("allegro", "mano"):
        try:
            __import__(f"fbi_data.hands.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name != f"fbi_data.hands.{mod}":
                raise
