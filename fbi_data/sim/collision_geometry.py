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

from fbi_data.transforms import quat_to_matrix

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
    """Closed meshes of the collision geoms of ``body`` (contype or conaffinity set), each in the
    body frame (m): the surface MuJoCo simulates for it. ``None`` when the model has no such body
    or the body has no collision geom."""
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0:
        return None
    geoms = [g for g in np.flatnonzero(model.geom_bodyid == bid)
             if model.geom_contype[g] != 0 or model.geom_conaffinity[g] != 0]
    meshes = []
    for g in geoms:
        m = _primitive(model, int(g))
        rot = quat_to_matrix(np.asarray(model.geom_quat[g], dtype=np.float64))
        m.vertices = m.vertices @ rot.T + model.geom_pos[g]
        meshes.append(m)
    return meshes or None
