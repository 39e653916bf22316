"""Link-level contact from the links' own collision geometry (the sparse link-wise reading).

Dense keypoints cover only the palm side of a few links; "does this link touch the object"
is a question about the whole collision shape of the link, as MuJoCo's contact list answers
it. Every collision geom of a link is represented by spheres in the link frame:

* capsule: spheres of its radius along its axis, ``sphere_spacing`` apart;
* sphere: itself; cylinder: like a capsule (its flat ends are rounded);
* box: points (spheres of radius 0) on a grid over its six faces, edges included;
* mesh: its vertices as spheres of radius 0 (and, for the edge test, the planes of its convex hull).

A link's distance to the objects is the smaller of two one-sided measures:

* over its spheres, ``|centre - closest object point| * sign - radius`` (negative when
  penetrating, inside/outside by the winding number), queried by the object BVH within
  ``radius + max(tolerance, max_depth)`` (a centre inside the object lies up to ``max_depth``
  from its surface) after a cull by the object's box, so far spheres cost little; exact for a
  face or edge of the object touching the link, up to the sampling of the link;
* over the object's mesh edges, the least analytic signed distance of each primitive geom of the
  link (sphere, capsule, cylinder, box, a mesh's convex hull) along the edge (a golden-section search: a convex shape's
  signed distance is convex along a line): exact for a corner of the object pressing into a link
  face between the sampled points (a cube's corner in the palm), an edge of the object across a
  link face, and an edge of the object across an edge of a box link (which no sampling catches at
  the 10 um penetrations of MuJoCo's soft contacts).

The link touches when that distance is at most ``tolerance``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import warp as wp

from fbi_data.contact.config import LinkContactConfig
from fbi_data.contact.meshes import ContactMeshes
from fbi_data.transforms import matrix_to_pose, pose_to_xyzw, quat_to_matrix
from fbi_data.warp_buffers import Buffer

wp.set_module_options({"enable_backward": False})  # no gradient flows through these kernels: forward code only

#: m, the gap of a link no active sphere chunk reaches (the kernel lowers it with atomic_min)
FAR_GAP = 1.0e30


#: analytic primitives of the edge test (``_primitive_sdf``'s ``kind``)
PRIMITIVE_KIND = {
    int(mujoco.mjtGeom.mjGEOM_SPHERE): 0,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): 1,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): 2,
    int(mujoco.mjtGeom.mjGEOM_BOX): 3,
    int(mujoco.mjtGeom.mjGEOM_MESH): 4,  # its convex hull, which MuJoCo collides: the planes of its faces
}


@dataclass
class LinkSpheres:
    """Spheres covering the collision geometry of L links, and the links' primitive geoms.

    centre: (S, 3) m link frame; radius: (S,) m; link: (S,) int index into ``link_names``, grouped
    (non-decreasing: the spheres of each link are contiguous).
    prim_kind: (G,) int (``PRIMITIVE_KIND``); prim_size: (G, 3) m as MuJoCo's ``geom_size``;
    prim_pose: (G, 7) geom pose in its link frame (position m, quaternion w-x-y-z); prim_link: (G,) int.
    prim_planes: (G, 2) int, first and number of rows of ``planes`` of a mesh geom (0, 0 for the others);
    planes: (P, 4) outward unit normal and offset of each hull face, geom frame (``n . p + offset <= 0`` inside).
    A mesh geom's ``prim_size`` is the half extent of its vertices about the geom origin, m.
    """

    link_names: list[str]
    centre: np.ndarray
    radius: np.ndarray
    link: np.ndarray
    prim_kind: np.ndarray
    prim_size: np.ndarray
    prim_pose: np.ndarray
    prim_link: np.ndarray
    prim_planes: np.ndarray
    planes: np.ndarray


def hull_planes(vertices: np.ndarray) -> np.ndarray:
    """(P, 4) the face planes of the convex hull of ``vertices (V, 3)``: outward unit normal, offset (m)."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(vertices).equations
    return np.unique(eq.round(9), axis=0)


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

    centres, radii, links, prims, planes = [], [], [], [], []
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
                size = np.abs(local).max(axis=0)  # the hull's box about the geom origin (the edge test's cull)
            else:
                continue
            if t in PRIMITIVE_KIND:
                start = sum(len(x) for x in planes)
                if t == int(mujoco.mjtGeom.mjGEOM_MESH):
                    planes.append(hull_planes(local))
                span = (start, sum(len(x) for x in planes) - start)
                prims.append((PRIMITIVE_KIND[t], size[:3], np.r_[model.geom_pos[g], model.geom_quat[g]], li, span))
            rot = quat_to_matrix(model.geom_quat[g])
            centres.append(local @ rot.T + model.geom_pos[g])
            radii.append(r)
            links.append(np.full(len(local), li))
    if not centres:
        raise ValueError("link_spheres: the links have no collision geoms")
    kind, size, pose, plink, span = zip(*prims) if prims else ((), np.zeros((0, 3)), np.zeros((0, 7)), (), np.zeros((0, 2)))
    return LinkSpheres(list(link_names), np.concatenate(centres), np.concatenate(radii), np.concatenate(links),
                       np.array(kind, np.int32), np.reshape(size, (-1, 3)), np.reshape(pose, (-1, 7)), np.array(plink, np.int32),
                       np.reshape(np.array(span, np.int32), (-1, 2)),
                       np.concatenate(planes) if planes else np.zeros((1, 4)))


@wp.kernel
def _sphere_distance_kernel(
    mesh_ids: wp.array(dtype=wp.uint64),
    mesh_lower: wp.array(dtype=wp.vec3),
    mesh_upper: wp.array(dtype=wp.vec3),
    obj_pose: wp.array2d(dtype=wp.transform),
    link_pose: wp.array2d(dtype=wp.transform),
    centre_link: wp.array(dtype=wp.vec3),
    sphere_link: wp.array(dtype=wp.int32),
    radius: wp.array(dtype=float),
    chunk_start: wp.array(dtype=wp.int32),
    chunk_size: wp.array(dtype=wp.int32),
    pair_frame: wp.array(dtype=wp.int32),
    pair_chunk: wp.array(dtype=wp.int32),
    tolerance: float,
    max_depth: float,
    link_distance_out: wp.array2d(dtype=float),
):
    i, j = wp.tid()
    c = pair_chunk[i]
    if j >= chunk_size[c]:
        return
    t = pair_frame[i]
    s = chunk_start[c] + j
    l = sphere_link[s]
    centre = wp.transform_point(link_pose[t, l], centre_link[s])
    for m in range(mesh_ids.shape[0]):
        p = wp.transform_point(wp.transform_inverse(obj_pose[t, m]), centre)
        gap = wp.max(wp.max(mesh_lower[m] - p, p - mesh_upper[m]), wp.vec3(0.0))
        if wp.length(gap) > radius[s] + tolerance:  # beyond the object's bounding box
            continue
        # a centre inside the object lies up to max_depth from its surface
        q = wp.mesh_query_point_sign_winding_number(mesh_ids[m], p, radius[s] + wp.max(tolerance, max_depth))
        if q.result:
            d = wp.length(p - wp.mesh_eval_position(mesh_ids[m], q.face, q.u, q.v)) * q.sign - radius[s]
            if d <= tolerance:
                wp.atomic_min(link_distance_out, t, l, d)


@wp.func
def _primitive_sdf(kind: int, size: wp.vec3, planes: wp.array(dtype=wp.vec4), span: wp.vec2i, p: wp.vec3) -> float:
    """Signed distance (m) from ``p`` (geom frame) to a sphere, z-capsule, z-cylinder, box or convex hull
    (``planes[span[0] : span[0] + span[1]]``: the largest plane distance, exact inside and on the faces,
    at most the true distance beyond an edge or corner)."""
    if kind == 4:
        d = float(-1.0e30)
        for i in range(span[1]):
            h = planes[span[0] + i]
            d = wp.max(d, h[0] * p[0] + h[1] * p[1] + h[2] * p[2] + h[3])
        return d
    if kind == 0:
        return wp.length(p) - size[0]
    if kind == 1:
        return wp.length(p - wp.vec3(0.0, 0.0, wp.clamp(p[2], -size[1], size[1]))) - size[0]
    if kind == 2:
        dr = wp.length(wp.vec2(p[0], p[1])) - size[0]
        dz = wp.abs(p[2]) - size[1]
        return wp.min(wp.max(dr, dz), 0.0) + wp.length(wp.vec2(wp.max(dr, 0.0), wp.max(dz, 0.0)))
    q = wp.vec3(wp.abs(p[0]) - size[0], wp.abs(p[1]) - size[1], wp.abs(p[2]) - size[2])
    outside = wp.vec3(wp.max(q[0], 0.0), wp.max(q[1], 0.0), wp.max(q[2], 0.0))
    return wp.length(outside) + wp.min(wp.max(q[0], wp.max(q[1], q[2])), 0.0)


#: golden-section steps of the edge test: the bracket shrinks to 0.618^40 = 4e-9 of an edge's length
EDGE_STEPS = 40


@wp.func
def _edge_min_sdf(kind: int, size: wp.vec3, planes: wp.array(dtype=wp.vec4), span: wp.vec2i, a: wp.vec3,
                  b: wp.vec3) -> float:
    """The least signed distance (m) of a primitive over the segment ``a``-``b`` (geom frame): a convex
    shape's signed distance is convex along a line, so a golden-section search finds its minimum."""
    lo = float(0.0)
    hi = float(1.0)
    g = float(0.6180339887)
    x1 = hi - g * (hi - lo)
    x2 = lo + g * (hi - lo)
    f1 = _primitive_sdf(kind, size, planes, span, a + (b - a) * x1)
    f2 = _primitive_sdf(kind, size, planes, span, a + (b - a) * x2)
    for _ in range(EDGE_STEPS):
        if f1 < f2:
            hi = x2
            x2 = x1
            f2 = f1
            x1 = hi - g * (hi - lo)
            f1 = _primitive_sdf(kind, size, planes, span, a + (b - a) * x1)
        else:
            lo = x1
            x1 = x2
            f1 = f2
            x2 = lo + g * (hi - lo)
            f2 = _primitive_sdf(kind, size, planes, span, a + (b - a) * x2)
    ends = wp.min(_primitive_sdf(kind, size, planes, span, a), _primitive_sdf(kind, size, planes, span, b))
    return wp.min(wp.min(f1, f2), ends)


@wp.kernel
def _edge_distance_kernel(
    obj_pose: wp.array2d(dtype=wp.transform),
    link_pose: wp.array2d(dtype=wp.transform),
    edge_bvh: wp.array(dtype=wp.uint64),
    edge_a: wp.array(dtype=wp.vec3),
    edge_b: wp.array(dtype=wp.vec3),
    edge_offset: wp.array(dtype=wp.int32),
    prim_pose: wp.array(dtype=wp.transform),
    prim_kind: wp.array(dtype=wp.int32),
    prim_size: wp.array(dtype=wp.vec3),
    prim_extent: wp.array(dtype=wp.vec3),
    prim_link: wp.array(dtype=wp.int32),
    prim_planes: wp.array(dtype=wp.vec2i),
    planes: wp.array(dtype=wp.vec4),
    pair_frame: wp.array(dtype=wp.int32),
    pair_prim: wp.array(dtype=wp.int32),
    tolerance: float,
    link_distance_out: wp.array2d(dtype=float),
):
    i = wp.tid()
    t = pair_frame[i]
    g = pair_prim[i]
    l = prim_link[g]
    geom = link_pose[t, l] * prim_pose[g]
    for m in range(edge_bvh.shape[0]):
        obj_from_geom = wp.transform_inverse(obj_pose[t, m]) * geom
        c = wp.transform_get_translation(obj_from_geom)
        # the geom's box in the object frame: only the object's edges whose boxes meet it can touch the geom
        r = wp.quat_to_matrix(wp.transform_get_rotation(obj_from_geom))
        e = prim_extent[g]
        reach = wp.vec3(tolerance)
        for k in range(3):
            reach[k] += wp.abs(r[k, 0]) * e[0] + wp.abs(r[k, 1]) * e[1] + wp.abs(r[k, 2]) * e[2]
        geom_from_obj = wp.transform_inverse(obj_from_geom)
        query = wp.bvh_query_aabb(edge_bvh[m], c - reach, c + reach)
        j = int(0)  # noqa: UP018, RUF046 (a dynamic Warp variable, written by the query)
        while wp.bvh_query_next(query, j):
            a = wp.transform_point(geom_from_obj, edge_a[edge_offset[m] + j])
            b = wp.transform_point(geom_from_obj, edge_b[edge_offset[m] + j])
            d = _edge_min_sdf(prim_kind[g], prim_size[g], planes, prim_planes[g], a, b)
            if d <= tolerance:
                wp.atomic_min(link_distance_out, t, l, d)


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) vertex indices of the unique edges of a triangle mesh."""
    return np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)


@dataclass
class ObjectEdges:
    """The edge test's segments of M objects (their mesh edges, object frames) and a BVH of their boxes per object.

    a, b: (E,) vec3 m, the ends of each edge, object m's from ``offset[m]``; bvh_ids: (M,) uint64 ids of ``bvhs``."""

    a: wp.array
    b: wp.array
    offset: wp.array
    bvhs: list
    bvh_ids: wp.array

    @classmethod
    def build(cls, meshes: ContactMeshes) -> ObjectEdges:
        device = meshes.device
        ends = []
        for v, f in zip(meshes.vertices, meshes.faces):
            e = mesh_edges(np.asarray(f))
            ends.append((np.asarray(v, np.float32)[e[:, 0]], np.asarray(v, np.float32)[e[:, 1]]))
        bvhs = [wp.Bvh(wp.array(np.minimum(a, b), dtype=wp.vec3, device=device),
                       wp.array(np.maximum(a, b), dtype=wp.vec3, device=device)) for a, b in ends]
        return cls(
            a=wp.array(np.concatenate([a for a, _ in ends]), dtype=wp.vec3, device=device),
            b=wp.array(np.concatenate([b for _, b in ends]), dtype=wp.vec3, device=device),
            offset=wp.array(np.cumsum([0] + [len(a) for a, _ in ends[:-1]]).astype(np.int32), dtype=wp.int32, device=device),
            bvhs=bvhs,
            bvh_ids=wp.array(np.array([b.id for b in bvhs], dtype=np.uint64), dtype=wp.uint64, device=device),
        )


def primitive_extent(kind: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Half-sizes (G, 3) m of each primitive's box in its geom frame (``kind`` as ``PRIMITIVE_KIND``)."""
    r, h = size[:, :1], size[:, 1:2]
    return np.select([kind[:, None] == 0, kind[:, None] == 1, kind[:, None] == 2],
                     [np.repeat(r, 3, 1), np.hstack([r, r, h + r]), np.hstack([r, r, h])], size)


#: spheres per chunk: the sphere test launches over (frame, chunk) pairs of near links
SPHERE_CHUNK = 256


def _sphere_chunks(link: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of at most ``SPHERE_CHUNK`` spheres of one link (``link`` sorted): start (C,), size (C,), link (C,)."""
    starts = np.flatnonzero(np.r_[True, link[1:] != link[:-1]])
    ends = np.r_[starts[1:], len(link)]
    chunk_start = np.concatenate([np.arange(a, b, SPHERE_CHUNK) for a, b in zip(starts, ends)])
    run_end = ends[np.searchsorted(starts, chunk_start, side="right") - 1]
    size = np.minimum(chunk_start + SPHERE_CHUNK, run_end) - chunk_start
    return chunk_start.astype(np.int32), size.astype(np.int32), link[chunk_start]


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


@wp.kernel
def _near_links_kernel(
    link_world_in: wp.array2d(dtype=wp.mat44d),
    bound_centre: wp.array(dtype=wp.vec3d),
    bound_reach: wp.array(dtype=wp.float64),
    obj_pos_in: wp.array2d(dtype=wp.vec3d),
    obj_quat_in: wp.array2d(dtype=wp.vec4d),
    box_lo: wp.array(dtype=wp.vec3d),
    box_hi: wp.array(dtype=wp.vec3d),
    near_out: wp.array2d(dtype=wp.int32),
):
    """Per (frame, link): 1 when the link's bounding sphere (radius plus tolerance: ``bound_reach``) can touch
    some object's box, in the object's frame; else 0."""
    t, l = wp.tid()
    w = link_world_in[t, l]
    c = bound_centre[l]
    p = wp.vec3d(w[0, 0] * c[0] + w[0, 1] * c[1] + w[0, 2] * c[2] + w[0, 3],
                 w[1, 0] * c[0] + w[1, 1] * c[1] + w[1, 2] * c[2] + w[1, 3],
                 w[2, 0] * c[0] + w[2, 1] * c[1] + w[2, 2] * c[2] + w[2, 3])
    near = int(0)
    for m in range(box_lo.shape[0]):
        q = obj_quat_in[t, m]  # w-x-y-z
        rot = wp.quat_to_matrix(wp.normalize(wp.quatd(q[1], q[2], q[3], q[0])))  # object to world
        local = wp.mul(wp.transpose(rot), p - obj_pos_in[t, m])
        gap = wp.max(wp.max(box_lo[m] - local, local - box_hi[m]), wp.vec3d())
        if wp.length(gap) <= bound_reach[l]:
            near = 1
    near_out[t, l] = near


class LinkContactEngine:
    """Link contact of ``spheres`` against ``meshes``, built once and called per batch of frames.

    Holds on the device what does not change between calls (the spheres, their chunks, the links'
    primitives, the objects' boxes and their :class:`ObjectEdges`, built at the first call that
    needs them unless given) and reuses its per-call buffers (poses, active pairs, distances),
    grown only when a call has more frames or pairs than any before it. On CUDA the inputs go up
    from pinned host mirrors and the distances come back into one, asynchronously."""

    def __init__(self, spheres: LinkSpheres, meshes: ContactMeshes, cfg: LinkContactConfig | None = None,
                 edges: ObjectEdges | None = None):
        self.spheres, self.meshes, self.cfg, self.edges = spheres, meshes, cfg or LinkContactConfig(), edges
        device = self.device = wp.get_device(meshes.device)
        L = self.num_links = len(spheres.link_names)
        self.bound_centre, self.bound_radius = _bounding_spheres(spheres.centre, spheres.radius, spheres.link, L)
        self.box_lo = [v.min(axis=0) for v in meshes.vertices]
        self.box_hi = [v.max(axis=0) for v in meshes.vertices]
        start, size, self.chunk_link = _sphere_chunks(spheres.link)

        def put(values, dtype):
            return wp.array(values, dtype=dtype, device=device)

        self.mesh_lower = put(np.array(self.box_lo, np.float32), wp.vec3)
        self.mesh_upper = put(np.array(self.box_hi, np.float32), wp.vec3)
        self.centre = put(spheres.centre.astype(np.float32), wp.vec3)
        self.sphere_link = put(spheres.link.astype(np.int32), wp.int32)
        self.radius = put(spheres.radius.astype(np.float32), float)
        self.chunk_start, self.chunk_size = put(start, wp.int32), put(size, wp.int32)
        self.prim_pose = put(pose_to_xyzw(spheres.prim_pose), wp.transform)
        self.prim_kind = put(spheres.prim_kind, wp.int32)
        self.prim_size = put(spheres.prim_size.astype(np.float32), wp.vec3)
        self.prim_extent = put(primitive_extent(spheres.prim_kind, spheres.prim_size).astype(np.float32), wp.vec3)
        self.prim_link = put(spheres.prim_link, wp.int32)
        self._cull: dict | None = None  # the near-pair cull's constants and buffers, made at its first call
        self.prim_planes = put(spheres.prim_planes, wp.vec2i)
        self.planes = put(spheres.planes.astype(np.float32), wp.vec4)
        self.buffers = {name: Buffer(dtype, device, mirror=True) for name, dtype in (
            ("obj_pose", wp.transform), ("link_pose", wp.transform), ("distance", float),
            ("pair_frame", wp.int32), ("pair_chunk", wp.int32), ("prim_frame", wp.int32), ("prim_index", wp.int32))}

    @property
    def allocations(self) -> int:
        """Device allocations of the per-call buffers so far (a reused engine makes none)."""
        return sum(b.allocations for b in self.buffers.values())

    def _near(self, link_world: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(T, L) bool: the (frame, link) pairs whose bounding sphere can touch some object's box (in the
        object frame): most links are far from the object most of the time, and a table is a thin slab.
        One launch over the pairs (float64, on the engine's device); the flags come back for the host's
        compaction of the pairs into the distance kernels' launches."""
        if self._cull is None:
            put = lambda v, dtype: wp.array(np.asarray(v, np.float64), dtype=dtype, device=self.device)  # noqa: E731
            self._cull = {"centre": put(self.bound_centre, wp.vec3d),
                          "reach": put(self.bound_radius + self.cfg.tolerance, wp.float64),
                          "lo": put(self.box_lo, wp.vec3d), "hi": put(self.box_hi, wp.vec3d),
                          **{name: Buffer(dtype, self.device, mirror=True) for name, dtype in (
                              ("link_world", wp.mat44d), ("obj_pos", wp.vec3d), ("obj_quat", wp.vec4d),
                              ("near", wp.int32))}}
        c = self._cull
        T, L = link_world.shape[:2]
        wp.launch(_near_links_kernel, dim=(T, L), device=self.device,
                  inputs=[c["link_world"].put(link_world), c["centre"], c["reach"], c["obj_pos"].put(poses[..., :3]),
                          c["obj_quat"].put(poses[..., 3:7]), c["lo"], c["hi"]],
                  outputs=[c["near"].view((T, L))])
        c["near"].download(T * L)
        wp.synchronize_device(self.device)
        return c["near"].host((T, L)).astype(bool)

    def compute(self, link_world: np.ndarray, obj_poses: np.ndarray,
                link_pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:func:`link_contact` of these frames: ``distance (T, L) m`` (+inf beyond the tolerance) and
        ``touch (T, L) uint8`` (fresh host arrays). ``link_pose (T, L, 7)``: the poses of ``link_world`` when
        the caller has them (replay does), else made here."""
        cfg, b, device = self.cfg, self.buffers, self.device
        link_world = np.asarray(link_world, dtype=np.float64)
        poses = np.asarray(obj_poses, dtype=np.float64)
        T, L = link_world.shape[0], self.num_links
        near = self._near(link_world, poses)
        pair_frame, pair_chunk = np.nonzero(near[:, self.chunk_link])  # active (frame, chunk of spheres) pairs
        prim_frame, prim_index = np.nonzero(near[:, self.spheres.prim_link])  # active (frame, primitive) pairs
        out = b["distance"].view((T, L))
        out.fill_(FAR_GAP)
        obj_pose = b["obj_pose"].put(pose_to_xyzw(poses))
        link_pose = b["link_pose"].put(pose_to_xyzw(matrix_to_pose(link_world) if link_pose is None else link_pose))
        if len(pair_frame):
            wp.launch(
                _sphere_distance_kernel,
                dim=(len(pair_frame), SPHERE_CHUNK),
                inputs=[
                    self.meshes.mesh_ids, self.mesh_lower, self.mesh_upper, obj_pose, link_pose, self.centre,
                    self.sphere_link, self.radius, self.chunk_start, self.chunk_size,
                    b["pair_frame"].put(pair_frame.astype(np.int32)), b["pair_chunk"].put(pair_chunk.astype(np.int32)),
                    float(cfg.tolerance), float(cfg.max_depth),
                ],
                outputs=[out],
                device=device,
            )
        if len(prim_frame):
            if self.edges is None:
                self.edges = ObjectEdges.build(self.meshes)
            s = self.edges
            wp.launch(
                _edge_distance_kernel,
                dim=len(prim_frame),
                inputs=[
                    obj_pose, link_pose, s.bvh_ids, s.a, s.b, s.offset, self.prim_pose, self.prim_kind,
                    self.prim_size, self.prim_extent, self.prim_link, self.prim_planes, self.planes,
                    b["prim_frame"].put(prim_frame.astype(np.int32)), b["prim_index"].put(prim_index.astype(np.int32)),
                    float(cfg.tolerance),
                ],
                outputs=[out],
                device=device,
            )
        b["distance"].download(T * L)
        wp.synchronize_device(device)  # the launches and the copy back are asynchronous on CUDA
        dist = b["distance"].host((T, L)).copy()
        dist[dist > 1e29] = np.inf
        return dist, (dist <= cfg.tolerance).astype(np.uint8)


def link_contact(
    link_world: np.ndarray,
    spheres: LinkSpheres,
    obj_poses: np.ndarray,
    meshes: ContactMeshes,
    cfg: LinkContactConfig | None = None,
    edges: ObjectEdges | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-link distance to the objects and binary contact (a :class:`LinkContactEngine` made for this
    call; keep one engine to call it again with the same links and objects).

    link_world: (T, L, 4, 4) world transforms of ``spheres.link_names``; obj_poses: (T, M, 7).
    edges: the objects' :class:`ObjectEdges` (built from ``meshes`` when not given; pass them
    to reuse them across calls with the same objects).
    Returns ``distance (T, L) m`` (+inf beyond ``tolerance``) and ``touch (T, L) uint8``.
    """
    return LinkContactEngine(spheres, meshes, cfg, edges).compute(link_world, obj_poses)
