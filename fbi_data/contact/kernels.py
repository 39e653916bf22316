"""Warp kernel of the dense-contact engine (private; the Python layer in ``engine.py`` launches it).

One kernel per value of the compile-time flags, each in its own module so that it compiles once
and is then loaded from Warp's kernel cache (no closure over runtime values).
"""

from __future__ import annotations

import functools

import warp as wp

from fbi_data.contact.barrier import barrier_gap_force_wp

wp.set_module_options({"enable_backward": False})  # no gradient flows through these kernels: forward code only

#: m, distance standing for "no triangle found yet" in the nearest-triangle search
FAR = wp.constant(1.0e30)


@wp.func
def closest_point_triangle_wp(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d):
    """Closest point to ``p`` on triangle ``abc`` in float64, and the feature holding it.

    Ericson, Real-Time Collision Detection, 5.1.5. Feature: 0 interior, 1/2/3 vertex a/b/c,
    4/5/6 edge ab/ac/bc (the index into the face's row of pseudonormals, see ``meshes.py``).
    """
    zero = wp.float64(0.0)
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= zero and d2 <= zero:
        return a, 1
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= zero and d4 <= d3:
        return b, 2
    vc = d1 * d4 - d3 * d2
    if vc <= zero and d1 >= zero and d3 <= zero:
        return a + ab * (d1 / (d1 - d3)), 4
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= zero and d5 <= d6:
        return c, 3
    vb = d5 * d2 - d1 * d6
    if vb <= zero and d2 >= zero and d6 <= zero:
        return a + ac * (d2 / (d2 - d6)), 5
    va = d3 * d6 - d5 * d4
    if va <= zero and (d4 - d3) >= zero and (d5 - d6) >= zero:
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))), 6
    denom = wp.float64(1.0) / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom), 0


#: points on each of the two rings (half and full radius) of a taxel's footprint (``ContactConfig.taxel_footprint``)
FOOTPRINT_RING = 6
#: m, a footprint sample's drop above this marks a sample off the link (not read)
NO_SAMPLE = wp.constant(1.0)


@functools.cache
def contact_kernel(angular_weighting: bool, winding_sign: bool, per_frame: bool, footprint: bool = False) -> wp.Kernel:
    """The contact kernel, specialised on the angular weighting, the sign method, the thread layout and the
    taxel footprint.

    ``footprint``: a keypoint reads the object's nearest approach over its taxel, a disc of radius
    ``kp_footprint`` around it, sampled at its centre and on two rings of ``FOOTPRINT_RING`` points (half
    and full radius) in its tangent plane, each lowered by ``kp_drop[k, s - 1]`` along the normal onto the
    link's surface (a drop above ``NO_SAMPLE``: the sample lies off the link and is not read), read only
    where the object is within ``d_ext`` of the link there or inside it (a contact between keypoints; the
    barrier's reach of a near object stays the centre's); the tangent
    axis points towards keypoint ``kp_neighbour[k]`` (a world axis where it is -1). The centre looks for the
    object out to the radius plus ``d_ext`` (or the query distance, if further); the rings are queried only
    where it finds it, each out to ``d_hat``. Otherwise the keypoint reads at its centre.

    ``per_frame``: one thread per frame looping over its keypoints (launch dim ``(n,)``; on the CPU,
    where a launch runs its threads in sequence, this is 1.5x faster); otherwise one thread per
    (frame, keypoint) (launch dim ``(n, K)``, for CUDA).

    ``winding_sign``: inside/outside from Warp's fast winding number (robust on imperfect meshes, about
    4x slower on CPU); otherwise from the angle-weighted pseudonormal of the closest feature
    (Baerentzen and Aanaes 2005; exact for closed, consistently wound meshes).
    """

    @wp.kernel(enable_backward=False, module="unique")
    def _contact(
        # model
        mesh_ids: wp.array(dtype=wp.uint64),
        verts: wp.array(dtype=wp.vec3d),
        tris: wp.array(dtype=wp.vec3i),
        pseudonormals: wp.array2d(dtype=wp.vec3d),
        face_offset: wp.array(dtype=wp.int32),
        kp_link: wp.array(dtype=wp.int32),
        kp_area: wp.array(dtype=wp.float64),
        kp_footprint: wp.array(dtype=wp.float64),
        kp_neighbour: wp.array(dtype=wp.int32),
        kp_drop: wp.array2d(dtype=wp.float64),
        query_distance: wp.float32,
        winding_accuracy: wp.float32,
        d_hat: wp.float64,
        d_ext: wp.float64,
        kappa: wp.float64,
        cos_max_angle: wp.float64,
        inv_dt: wp.float64,
        binary_threshold: wp.float64,
        frame_offset: wp.int32,
        contact_capacity: wp.int32,
        # data in: local frame t is row ``row0 + t``; its previous frame (for slip) is row ``prev_in[t]``
        # (the row before, or the frame after for an episode's first frame: several episodes share a launch)
        row0: wp.int32,
        prev_in: wp.array(dtype=wp.int32),
        kp_in: wp.array2d(dtype=wp.vec3d),
        kpn_in: wp.array2d(dtype=wp.vec3d),
        rot_in: wp.array2d(dtype=wp.mat33d),
        pos_in: wp.array2d(dtype=wp.vec3d),
        # data out
        distance_out: wp.array2d(dtype=wp.float32),
        closest_out: wp.array2d(dtype=wp.vec3),
        normal_out: wp.array2d(dtype=wp.vec3),
        object_out: wp.array2d(dtype=wp.int32),
        face_out: wp.array2d(dtype=wp.int32),
        force_out: wp.array2d(dtype=wp.float32),
        slip_out: wp.array2d(dtype=wp.float32),
        binary_out: wp.array2d(dtype=wp.uint8),
        link_binary_out: wp.array2d(dtype=wp.uint8),
        link_force_out: wp.array2d(dtype=wp.float32),
        contacts_out: wp.array(dtype=wp.vec2i),
        count_out: wp.array(dtype=wp.int32),
    ):
        if wp.static(per_frame):
            t = wp.tid()
            k_begin = int(0)  # noqa: RUF046 (a dynamic Warp variable)
            k_end = kp_in.shape[1]
        else:
            t, k_begin = wp.tid()
            k_end = k_begin + 1
        row = row0 + t
        prev = prev_in[t]
        for k in range(k_begin, k_end):
            p = kp_in[row, k]
            kn = kpn_in[row, k]
            radius = wp.float64(0.0)
            e1 = wp.vec3d()
            e2 = wp.vec3d()
            if wp.static(footprint):
                radius = kp_footprint[k]
                nb = kp_neighbour[k]
                if nb >= 0:  # the tangent axis rides with the link: towards a neighbouring keypoint
                    toward = kp_in[row, nb] - p
                    e2 = wp.normalize(toward - kn * wp.dot(toward, kn))
                    e1 = wp.cross(e2, kn)
                else:
                    a = wp.vec3d(wp.float64(1.0), wp.float64(0.0), wp.float64(0.0))
                    if wp.abs(kn[0]) > wp.float64(0.9):
                        a = wp.vec3d(wp.float64(0.0), wp.float64(1.0), wp.float64(0.0))
                    e1 = wp.normalize(wp.cross(kn, a))
                    e2 = wp.cross(kn, e1)

            # nearest object surface within the query distance (culled by each BVH), refined in float64,
            # at the keypoint and (footprint) over its taxel's disc
            best_d = wp.float64(FAR)
            best_m = int(-1)  # noqa: UP018, RUF046 (a dynamic Warp variable, reassigned in the loop)
            best_face = int(-1)  # noqa: UP018, RUF046
            best_pl = wp.vec3d()
            best_cp = wp.vec3d()
            near = bool(False)
            for s in range(wp.static(1 + 2 * FOOTPRINT_RING if footprint else 1)):
                ps = p
                reach = query_distance
                on_link = bool(True)
                if s == 0:  # far enough to find an object a ring sample could touch
                    reach = wp.max(query_distance, wp.float32(radius + d_ext))
                else:  # a ring sample counts only touching (within d_ext, or inside up to d_hat)
                    reach = wp.float32(d_hat)
                    ring = (s - 1) // FOOTPRINT_RING
                    angle = wp.float64(6.283185307179586) * (wp.float64((s - 1) % FOOTPRINT_RING) + wp.float64(0.5) * wp.float64(ring)) / wp.float64(FOOTPRINT_RING)
                    r = radius * (wp.float64(0.5) + wp.float64(0.5) * wp.float64(ring))
                    drop = kp_drop[k, s - 1]
                    on_link = drop <= wp.float64(NO_SAMPLE)
                    ps = p + (e1 * wp.cos(angle) + e2 * wp.sin(angle)) * r - kn * drop
                if s == 0 or (near and on_link):
                    for m in range(mesh_ids.shape[0]):
                        pl = wp.transpose(rot_in[row, m]) @ (ps - pos_in[row, m])
                        if wp.static(winding_sign):
                            q = wp.mesh_query_point_sign_winding_number(
                                mesh_ids[m], wp.vec3(pl), reach, winding_accuracy, 0.5
                            )
                        else:
                            q = wp.mesh_query_point_no_sign(mesh_ids[m], wp.vec3(pl), reach)
                        if q.result:
                            near = True
                            face = face_offset[m] + q.face
                            tri = tris[face]
                            cp, feature = closest_point_triangle_wp(pl, verts[tri[0]], verts[tri[1]], verts[tri[2]])
                            d = wp.length(pl - cp)
                            within = d <= wp.float64(query_distance)  # the centre may look further (the disc)
                            if wp.static(winding_sign):
                                if q.sign < 0.0:
                                    d = -d
                            else:
                                if wp.dot(pl - cp, pseudonormals[face, feature]) < wp.float64(0.0):
                                    d = -d
                            # a ring sample counts where the object touches the link (inside it, or within the
                            # barrier's linear part, d_ext), not where it only comes near: the barrier's reach
                            # of a near object stays the centre's
                            if within and d < best_d and (s == 0 or d <= d_ext):
                                best_d = d
                                best_m = m
                                best_face = q.face
                                best_pl = pl
                                best_cp = cp

            if best_m < 0:
                distance_out[t, k] = wp.inf
                closest_out[t, k] = wp.vec3()
                normal_out[t, k] = wp.vec3()
                object_out[t, k] = -1
                face_out[t, k] = -1
                force_out[t, k] = 0.0
                slip_out[t, k] = 0.0
                binary_out[t, k] = wp.uint8(0)
                continue

            # outward object normal at the closest point: along the gap, or the face normal when touching
            delta = best_pl - best_cp
            gap = wp.length(delta)
            n_local = wp.vec3d()
            if gap > wp.float64(1.0e-12):
                n_local = delta / gap
                if best_d < wp.float64(0.0):
                    n_local = -n_local
            else:
                n_local = pseudonormals[face_offset[best_m] + best_face, 0]
            rot = rot_in[row, best_m]
            pos = pos_in[row, best_m]
            n_world = rot @ n_local
            cp_world = rot @ best_cp + pos

            # only the contact-facing side of the hand senses
            cos_angle = -wp.dot(kpn_in[row, k], n_world)
            weight = wp.float64(0.0)
            if cos_angle >= cos_max_angle:
                if wp.static(angular_weighting):
                    weight = cos_angle
                else:
                    weight = wp.float64(1.0)
            force = kappa * kp_area[k] * barrier_gap_force_wp(best_d, d_hat, d_ext) * weight

            # slip: keypoint velocity minus the velocity of the object's material point under it, tangential part
            cp_prev = rot_in[prev, best_m] @ best_cp + pos_in[prev, best_m]
            v_rel = ((p - kp_in[prev, k]) - (cp_world - cp_prev)) * inv_dt
            v_tan = v_rel - n_world * wp.dot(v_rel, n_world)

            distance_out[t, k] = wp.float32(best_d)
            closest_out[t, k] = wp.vec3(cp_world)
            normal_out[t, k] = wp.vec3(n_world)
            object_out[t, k] = best_m
            face_out[t, k] = best_face
            force_out[t, k] = wp.float32(force)
            slip_out[t, k] = wp.float32(wp.length(v_tan))
            if force > binary_threshold:
                binary_out[t, k] = wp.uint8(1)
                link = kp_link[k]
                link_binary_out[t, link] = wp.uint8(1)  # every writer stores 1: a benign race
                slot = wp.atomic_add(count_out, 0, 1)
                if slot < contact_capacity:
                    contacts_out[slot] = wp.vec2i(t + frame_offset, k)
            else:
                binary_out[t, k] = wp.uint8(0)
            if force > wp.float64(0.0):
                wp.atomic_add(link_force_out, t, kp_link[k], wp.float32(force))

    return _contact
