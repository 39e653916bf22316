"""Link-level contact from the links' own collision geometry (the sparse link-wise reading).

Dense keypoints cover only the palm side of a few links; "does this link touch the object"
is a question about the whole collision shape of the link, as MuJoCo's contact list answers
it. Every collision geom of a link is represented by spheres in the link frame:

* capsule: spheres of its radius along its axis, ``sphere_spacing`` apart;
* sphere: itself; cylinder: like a capsule (its flat ends are rounded);
* box: points (spheres of radius 0) on a grid over its six faces, edges included;
* mesh: its vertices as spheres of radius 0.

A link's distance to the objects is the smallest over its spheres of
``|centre - closest object point| * sign - radius`` (negative when penetrating, inside/outside
by the winding number), and the link touches when that distance is at most ``tolerance``.
Queries are culled by the object BVH at ``radius + tolerance``, so far links cost little.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import warp as wp

from fbi_data.contact.meshes import ContactMeshes
from fbi_data.transforms import matrix_to_pose, pose_to_xyzw, quat_to_matrix


@dataclass(frozen=True)
class LinkContactConfig:
    """tolerance: a link touches when its collision shape is within this of an object (m).
    sphere_spacing: spacing of the spheres along capsule and cylinder axes (m).
    box_spacing: spacing of the points on box faces (m)."""

    tolerance: float = 7.0e-5
    sphere_spacing: float = 1.0e-3
    box_spacing: float = 1.0e-3

    def __post_init__(self):
        if not self.tolerance >= 0:
            raise ValueError(f"LinkContactConfig.tolerance must be >= 0 m, got {self.tolerance}")
        for name in ("sphere_spacing", "box_spacing"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LinkContactConfig.{name} must be > 0 m, got {getattr(self, name)}")


@dataclass
class LinkSpheres:
    """Spheres covering the collision geometry of L links, in their link frames.

    centre: (S, 3) m link frame; radius: (S,) m; link: (S,) int index into ``link_names``.
    """

    link_names: list[str]
    centre: np.ndarray
    radius: np.ndarray
    link: np.ndarray


def _axis_samples(half_length: float, spacing: float) -> np.ndarray:
    n = max(2, int(np.ceil(2 * half_length / spacing)) + 1)
    return np.linspace(-half_length, half_length, n)


def _box_surface_grid(half: np.ndarray, spacing: float) -> np.ndarray:
    """Points on the six faces of a box of half-sizes ``half``, ``spacing`` apart (edges included)."""
    pts = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        U, V = np.meshgrid(_axis_samples(half[a], spacing), _axis_samples(half[b], spacing), indexing="ij")
        for sign in (-1.0, 1.0):
            face = np.zeros((U.size, 3))
            face[:, a], face[:, b], face[:, axis] = U.ravel(), V.ravel(), sign * half[axis]
            pts.append(face)
    return np.unique(np.concatenate(pts).round(9), axis=0)


def link_spheres(model: mujoco.MjModel, link_names: list[str], cfg: LinkContactConfig | None = None) -> LinkSpheres:
    """Spheres of the collision geoms (contype or conaffinity set) of ``link_names`` in ``model``."""
    cfg = cfg or LinkContactConfig()
    spacing = cfg.sphere_spacing

    centres, radii, links = [], [], []
    for li, name in enumerate(link_names):
        b = model.body(name).id
        for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b]):
            if not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue
            # int(): mujoco's enum members do not compare equal to numpy ints inside ``in``
            t, size = int(model.geom_type[g]), model.geom_size[g]
            if t in (int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER)):
                z = _axis_samples(size[1], spacing)
                local, r = np.stack([np.zeros_like(z), np.zeros_like(z), z], 1), np.full(len(z), size[0])
            elif t == int(mujoco.mjtGeom.mjGEOM_SPHERE):
                local, r = np.zeros((1, 3)), np.array([size[0]])
            elif t == int(mujoco.mjtGeom.mjGEOM_BOX):
                local = _box_surface_grid(size[:3], cfg.box_spacing)
                r = np.zeros(len(local))
            elif t == int(mujoco.mjtGeom.mjGEOM_MESH):
                mid = model.geom_dataid[g]
                local = model.mesh_vert[model.mesh_vertadr[mid] : model.mesh_vertadr[mid] + model.mesh_vertnum[mid]]
                r = np.zeros(len(local))
            else:
                continue
            rot = quat_to_matrix(model.geom_quat[g])
            centres.append(local @ rot.T + model.geom_pos[g])
            radii.append(r)
            links.append(np.full(len(local), li))
    if not centres:
        raise ValueError("link_spheres: the links have no collision geoms")
    return LinkSpheres(list(link_names), np.concatenate(centres), np.concatenate(radii), np.concatenate(links))


@wp.kernel
def _sphere_distance_kernel(
    mesh_ids: wp.array(dtype=wp.uint64),
    obj_pose: wp.array2d(dtype=wp.transform),
    link_pose: wp.array2d(dtype=wp.transform),
    centre_link: wp.array(dtype=wp.vec3),
    sphere_link: wp.array(dtype=wp.int32),
    radius: wp.array(dtype=float),
    pair_frame: wp.array(dtype=wp.int32),
    pair_sphere: wp.array(dtype=wp.int32),
    tolerance: float,
    link_distance_out: wp.array2d(dtype=float),
):
    i = wp.tid()
    t = pair_frame[i]
    s = pair_sphere[i]
    l = sphere_link[s]
    centre = wp.transform_point(link_pose[t, l], centre_link[s])
    for m in range(mesh_ids.shape[0]):
        p = wp.transform_point(wp.transform_inverse(obj_pose[t, m]), centre)
        q = wp.mesh_query_point_sign_winding_number(mesh_ids[m], p, radius[s] + tolerance)
        if q.result:
            c = wp.mesh_eval_position(mesh_ids[m], q.face, q.u, q.v)
            wp.atomic_min(link_distance_out, t, l, wp.length(p - c) * q.sign - radius[s])


def _bounding_spheres(points: np.ndarray, radius: np.ndarray, group: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Centre (n, 3) and radius (n,) of a sphere holding every ball of each group."""
    centre = np.zeros((n, 3))
    rad = np.zeros(n)
    for g in range(n):
        sel = group == g
        if sel.any():
            centre[g] = points[sel].mean(axis=0)
            rad[g] = np.max(np.linalg.norm(points[sel] - centre[g], axis=1) + radius[sel])
    return centre, rad


def link_contact(
    link_world: np.ndarray,
    spheres: LinkSpheres,
    obj_poses: np.ndarray,
    meshes: ContactMeshes,
    cfg: LinkContactConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-link distance to the objects and binary contact.

    link_world: (T, L, 4, 4) world transforms of ``spheres.link_names``; obj_poses: (T, M, 7).
    Returns ``distance (T, L) m`` (+inf beyond ``radius + tolerance``) and ``touch (T, L) uint8``.
    """
    cfg = cfg or LinkContactConfig()
    device = meshes.device
    link_world = np.asarray(link_world, dtype=np.float64)
    poses = np.asarray(obj_poses, dtype=np.float64)
    T, L = link_world.shape[0], len(spheres.link_names)
    # Cull (frame, link) pairs whose bounding spheres cannot touch any object's: most links are
    # far from the object most of the time, and only the near ones reach the kernel.
    lc, lr = _bounding_spheres(spheres.centre, spheres.radius, spheres.link, L)
    lc_world = np.einsum("tlij,lj->tli", link_world[..., :3, :3], lc) + link_world[..., :3, 3]  # (T, L, 3)
    near = np.zeros((T, L), dtype=bool)
    for m, v in enumerate(meshes.vertices):
        oc = 0.5 * (v.min(axis=0) + v.max(axis=0))
        orad = float(np.max(np.linalg.norm(v - oc, axis=1)))
        oc_world = np.einsum("tij,j->ti", quat_to_matrix(poses[:, m, 3:7]), oc) + poses[:, m, :3]  # (T, 3)
        near |= np.linalg.norm(lc_world - oc_world[:, None], axis=-1) <= lr + orad + cfg.tolerance
    pair_frame, pair_sphere = np.nonzero(near[:, spheres.link])  # active (frame, sphere) pairs
    out = wp.full((T, L), 1.0e30, dtype=float, device=device)
    if len(pair_frame):
        wp.launch(
            _sphere_distance_kernel,
            dim=len(pair_frame),
            inputs=[
                meshes.mesh_ids,
                wp.array(pose_to_xyzw(poses), dtype=wp.transform, device=device),
                wp.array(pose_to_xyzw(matrix_to_pose(link_world)), dtype=wp.transform, device=device),
                wp.array(spheres.centre.astype(np.float32), dtype=wp.vec3, device=device),
                wp.array(spheres.link.astype(np.int32), dtype=wp.int32, device=device),
                wp.array(spheres.radius.astype(np.float32), dtype=float, device=device),
                wp.array(pair_frame.astype(np.int32), dtype=wp.int32, device=device),
                wp.array(pair_sphere.astype(np.int32), dtype=wp.int32, device=device),
                float(cfg.tolerance),
            ],
            outputs=[out],
            device=device,
        )
    dist = out.numpy()
    dist[dist > 1e29] = np.inf
    return dist, (dist <= cfg.tolerance).astype(np.uint8)
