"""The collision surface a MuJoCo model simulates for one body, as triangle meshes.

Replay measures contact on the surface the physics touched. When a trajectory carries its
``model_xml``, that surface is the object body's collision geoms there, whatever the registry
holds under the episode's object name (a file simulated with other collision geometry, e.g.
gymnasium-robotics' ``HandManipulateBlock`` box, gets its own box).
"""

from __future__ import annotations

import mujoco
import numpy as np
import trimesh

#: icosphere subdivisions for spheres and ellipsoids: 4 gives 2,562 vertices and faces at most
#: 0.12 % of the radius inside the sphere (0.04 mm on a 3 cm sphere), far under the barrier's d_hat
SPHERE_SUBDIVISIONS = 4
#: segments around cylinders and capsules (error 1 - cos(pi / 64) = 0.12 % of the radius)
ROUND_SECTIONS = 64

_T = mujoco.mjtGeom


def _primitive(model: mujoco.MjModel, g: int) -> trimesh.Trimesh:
    """Geom ``g`` as a mesh in its own frame (MuJoCo's sizes: half-extents, radius, half-length)."""
    kind, size = int(model.geom_type[g]), model.geom_size[g]
    if kind == _T.mjGEOM_BOX:
        return trimesh.creation.box(extents=2 * size)
    if kind == _T.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=size[0])
    if kind == _T.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=1.0)
        m.apply_scale(size[:3])
        return m
    if kind == _T.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[ROUND_SECTIONS, ROUND_SECTIONS])
    if kind == _T.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=ROUND_SECTIONS)
    if kind == _T.mjGEOM_MESH:
        # MuJoCo collides a mesh geom as its convex hull; its vertices are in the geom frame
        mid = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        return trimesh.Trimesh(np.asarray(model.mesh_vert[v0 : v0 + nv], dtype=np.float64)).convex_hull
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
    raise ValueError(f"geom {name!r}: type {_T(kind).name} has no closed surface to measure contact on")


def body_collision_meshes(model: mujoco.MjModel, body: str) -> list[trimesh.Trimesh] | None:
    """Closed meshes of the collision geoms (contype or conaffinity set) of ``body`` and of the
    bodies welded to it (children without joints), each in ``body``'s frame (m): the surface MuJoCo
    simulates for it. ``None`` when the model has no such body or it has no collision geom."""
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0:
        return None
    subtree = np.zeros(model.nbody, bool)  # bid and its descendants (parents come before children)
    subtree[bid] = True
    for b in range(bid + 1, model.nbody):
        subtree[b] = subtree[model.body_parentid[b]]
    same_weld = model.body_weldid == model.body_weldid[bid]
    welded = (subtree & same_weld)[model.geom_bodyid]
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    geoms = np.flatnonzero(welded & collides)
    if len(geoms) == 0:
        return None
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # geom poses relative to the body: the same at any qpos
    body_rot, body_pos = data.xmat[bid].reshape(3, 3), data.xpos[bid]
    meshes = []
    for g in geoms:
        m = _primitive(model, int(g))
        world = m.vertices @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        m.vertices = (world - body_pos) @ body_rot
        meshes.append(m)
    return meshes
