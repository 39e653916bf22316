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

from fbi_data.hands.registry import geom_trimesh

#: icosphere subdivisions for spheres and ellipsoids: 4 gives 2,562 vertices and faces at most
#: 0.12 % of the radius inside the sphere (0.04 mm on a 3 cm sphere), far under the barrier's d_hat
#: (the hand links' meshes use geom_trimesh's coarser defaults)
SPHERE_SUBDIVISIONS = 4
#: segments around cylinders (error 1 - cos(pi / 64) = 0.12 % of the radius)
ROUND_SECTIONS = 64
#: trimesh's capsule tessellation: 0.15 % of the radius at most, and closed
CAPSULE_COUNT = (64, 64)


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
    mujoco.mj_kinematics(model, data)  # welded bodies' poses relative to ``body``: the same at any qpos
    body_rot, body_pos = data.xmat[bid].reshape(3, 3), data.xpos[bid]
    meshes = []
    for g in geoms:
        m = geom_trimesh(model, int(g), SPHERE_SUBDIVISIONS, ROUND_SECTIONS, CAPSULE_COUNT)  # in the geom's body frame
        if m is None:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
            raise ValueError(f"geom {name!r}: type {mujoco.mjtGeom(int(model.geom_type[g])).name} has no closed "
                             "surface to measure contact on")
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            m = m.convex_hull  # MuJoCo collides a mesh geom as its convex hull
        b = model.geom_bodyid[g]
        world = m.vertices @ data.xmat[b].reshape(3, 3).T + data.xpos[b]
        m.vertices = (world - body_pos) @ body_rot
        meshes.append(m)
    return meshes
