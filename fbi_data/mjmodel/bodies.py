"""The surfaces a MuJoCo model gives one body, as triangle meshes in that body's frame.

Replay measures contact on the surface the physics touched and renders the surface a camera
sees. When a trajectory carries its ``model_xml``, both come from the object body there,
whatever the registry holds under the episode's object name: a file simulated with other
geometry (gymnasium-robotics' ``HandManipulateBlock`` box, a mesh of one's own) gets its own.

* collision surface: the geoms with contype or conaffinity set; a mesh geom is its convex hull,
  which is what MuJoCo collides.
* visual surface: the geoms a renderer draws, i.e. in the default visible groups 0 to 2 and not
  fully transparent; a mesh geom is the mesh itself. A geom wholly inside another convex one
  (gymnasium-robotics' ``object_hidden`` box in its block) can never be seen and is left out.

Both take the geoms of ``body`` and of the bodies welded to it (children without joints).
"""

from __future__ import annotations

import mujoco
import numpy as np
import trimesh

from fbi_data.mjmodel.geoms import MESHABLE_GEOM_TYPES, geom_trimesh

#: the body of the manipulated object and the table geom in the toolkit's scenes (``fbi_data.sim.scene``)
OBJECT_BODY = "object"
TABLE_GEOM = "table"
#: icosphere subdivisions for spheres and ellipsoids: 4 gives 2,562 vertices and faces at most
#: 0.12 % of the radius inside the sphere (0.04 mm on a 3 cm sphere), far under the barrier's d_hat
#: (the hand links' meshes use geom_trimesh's coarser defaults)
SPHERE_SUBDIVISIONS = 4
#: segments around cylinders (error 1 - cos(pi / 64) = 0.12 % of the radius)
ROUND_SECTIONS = 64
#: trimesh's capsule tessellation: 0.15 % of the radius at most, and closed
CAPSULE_COUNT = (64, 64)
#: geom groups MuJoCo's renderer draws by default (mjvOption.geomgroup)
VISIBLE_GROUPS = (0, 1, 2)
#: MuJoCo's default geom rgba: a geom with this colour and a material is drawn in the material's
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)


def body_collision_geoms(model: mujoco.MjModel, body: str) -> np.ndarray | None:
    """Ids of the collision geoms (contype or conaffinity set) of ``body`` and the bodies welded to
    it, without building any mesh; ``None`` when the model has no such body or it has none. Raises
    ValueError naming a geom that has no closed surface (a plane)."""
    found = _welded_geoms(model, body)
    if found is None:
        return None
    _, geoms = found
    geoms = geoms[(model.geom_contype[geoms] != 0) | (model.geom_conaffinity[geoms] != 0)]
    return _closed(model, geoms) if len(geoms) else None


def body_collision_meshes(model: mujoco.MjModel, body: str) -> list[trimesh.Trimesh] | None:
    """Closed meshes of :func:`body_collision_geoms`, each in ``body``'s frame (m): the surface
    MuJoCo simulates for it. ``None`` when there is no such geom."""
    geoms = body_collision_geoms(model, body)
    return None if geoms is None else _meshes(model, model.body(body).id, geoms, hull=True)


def body_visual_meshes(model: mujoco.MjModel, body: str) -> list[trimesh.Trimesh] | None:
    """Meshes of the geoms of ``body`` (and the bodies welded to it) that a camera sees, each in
    ``body``'s frame (m). ``None`` when the model has no such body or nothing of it is drawn."""
    found = _welded_geoms(model, body)
    if found is None:
        return None
    bid, geoms = found
    drawn = _closed(model, np.array([g for g in geoms if model.geom_group[g] in VISIBLE_GROUPS
                                     and _alpha(model, g) > 0], dtype=int))
    meshes = _meshes(model, bid, drawn, hull=False)
    convex = [m.is_convex for m in meshes]
    inside = {(i, j) for i, a in enumerate(meshes) for j, b in enumerate(meshes)
              if i != j and convex[j] and _inside_convex(a, b)}
    # a geom inside another is hidden; of two coinciding ones (each inside the other) the first stays
    seen = [m for i, m in enumerate(meshes) if not any((i, j) in inside and ((j, i) not in inside or j < i)
                                                       for j in range(len(meshes)))]
    return seen or None


def _welded_geoms(model: mujoco.MjModel, body: str) -> tuple[int, np.ndarray] | None:
    """``body``'s id and the geom ids of it and of its descendants welded to it, or None without the body."""
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0:
        return None
    subtree = np.zeros(model.nbody, bool)  # bid and its descendants (parents come before children)
    subtree[bid] = True
    for b in range(bid + 1, model.nbody):
        subtree[b] = subtree[model.body_parentid[b]]
    same_weld = model.body_weldid == model.body_weldid[bid]
    return bid, np.flatnonzero((subtree & same_weld)[model.geom_bodyid])


def _closed(model: mujoco.MjModel, geoms: np.ndarray) -> np.ndarray:
    """``geoms``, or ValueError naming the first that :func:`geom_trimesh` cannot close (a plane)."""
    for g in geoms:
        if int(model.geom_type[g]) not in MESHABLE_GEOM_TYPES:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
            raise ValueError(f"geom {name!r}: type {mujoco.mjtGeom(int(model.geom_type[g])).name} has no closed "
                             "surface to measure contact on or render")
    return geoms


def _alpha(model: mujoco.MjModel, g: int) -> float:
    """The opacity MuJoCo draws geom ``g`` with (its material's unless the geom sets its own rgba)."""
    mat = model.geom_matid[g]
    if mat >= 0 and np.array_equal(model.geom_rgba[g], _DEFAULT_RGBA):
        return float(model.mat_rgba[mat][3])
    return float(model.geom_rgba[g][3])


def _meshes(model: mujoco.MjModel, bid: int, geoms: np.ndarray, hull: bool) -> list[trimesh.Trimesh]:
    """Meshes of ``geoms`` in body ``bid``'s frame; mesh geoms as their convex hull when ``hull``."""
    if len(geoms) == 0:
        return []
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # welded bodies' poses relative to ``bid``: the same at any qpos
    body_rot, body_pos = data.xmat[bid].reshape(3, 3), data.xpos[bid]
    meshes = []
    for g in geoms:
        m = geom_trimesh(model, int(g), SPHERE_SUBDIVISIONS, ROUND_SECTIONS, CAPSULE_COUNT)  # in the geom's body frame
        if hull and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            m = m.convex_hull  # MuJoCo collides a mesh geom as its convex hull
        b = model.geom_bodyid[g]
        world = m.vertices @ data.xmat[b].reshape(3, 3).T + data.xpos[b]
        m.vertices = (world - body_pos) @ body_rot
        meshes.append(m)
    return meshes


def _inside_convex(mesh: trimesh.Trimesh, hull: trimesh.Trimesh, tol: float = 1e-9) -> bool:
    """Whether every vertex of ``mesh`` lies inside (or on) the closed convex mesh ``hull``."""
    if np.any(mesh.bounds[0] < hull.bounds[0] - tol) or np.any(mesh.bounds[1] > hull.bounds[1] + tol):
        return False
    normals = hull.face_normals  # (F, 3) outward
    offsets = np.einsum("fk,fk->f", normals, hull.triangles[:, 0])
    for chunk in np.array_split(mesh.vertices, max(1, len(mesh.vertices) // 256)):
        if np.any(chunk @ normals.T - offsets > tol):
            return False
    return True
