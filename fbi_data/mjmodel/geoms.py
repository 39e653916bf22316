"""Triangle meshes of MuJoCo geoms, in their body's frame (hand links, scene bodies)."""

from __future__ import annotations

import mujoco
import numpy as np
import trimesh

from fbi_data.transforms import pose_to_matrix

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
    mesh.apply_transform(pose_to_matrix(np.concatenate([m.geom_pos[g], m.geom_quat[g]])))
    return mesh
