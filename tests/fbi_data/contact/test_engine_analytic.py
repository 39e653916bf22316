"""The engine on shapes with known answers: box, sphere and plane (table top), posed in the world."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
import warp as wp

from fbi_data.contact import ContactConfig, ContactEngine, ContactMeshes, box_mesh, compute
from fbi_data.contact.barrier import barrier_force
from fbi_data.transforms import quat_from_axis_angle, rotate_vectors, transform_points
from tests.fbi_data.contact.conftest import DEVICES, random_pose

CFG = ContactConfig(taxel_footprint=False)  # point readings: the analytic answers are at the keypoint itself


def _box_reference(p: np.ndarray, h: np.ndarray):
    """Signed distance, closest point and outward normal of points ``p (N, 3)`` to a box of half extents ``h``."""
    q = np.abs(p) - h
    outside = np.any(q > 0, axis=1)
    d = np.where(outside, np.linalg.norm(np.maximum(q, 0), axis=1), q.max(axis=1))
    cp = np.clip(p, -h, h)
    face = q.argmax(axis=1)
    rows = np.flatnonzero(~outside)
    cp[rows, face[rows]] = np.sign(p[rows, face[rows]]) * h[face[rows]]
    n = np.zeros_like(p)
    n[outside] = (p - cp)[outside] / np.linalg.norm((p - cp)[outside], axis=1, keepdims=True)
    n[rows, face[rows]] = np.sign(p[rows, face[rows]])
    # points whose nearest inside face is ambiguous have no unique answer
    qs = np.sort(q, axis=1)
    ok = outside | (qs[:, 2] - qs[:, 1] > 1e-5)
    return d, cp, n, ok


def _run_facing(points_world, normals_obj_world, poses, meshes, device, cfg=CFG):
    """Keypoints whose hand normal faces the object (minus the expected outward normal): weight 1."""
    return compute(points_world, -normals_obj_world, poses, meshes, cfg=cfg, dt=0.04, device=device)


@pytest.mark.parametrize("device", DEVICES)
def test_box_distance_sign_closest_point_normal_force(device):
    rng = np.random.default_rng(2)
    h = np.array([0.03, 0.02, 0.01])
    meshes = ContactMeshes.build([box_mesh(h)], device=device)
    T, K = 4, 400
    poses = np.stack([random_pose(rng) for _ in range(T)])[:, None, :]
    local = rng.uniform(-h - 0.0025, h + 0.0025, size=(T, K, 3))
    d, cp, n, ok = _box_reference(local.reshape(-1, 3), h)
    d, cp, n, ok = d.reshape(T, K), cp.reshape(T, K, 3), n.reshape(T, K, 3), ok.reshape(T, K)
    kp = np.stack([transform_points(poses[t, 0], local[t]) for t in range(T)])
    n_world = np.stack([rotate_vectors(poses[t, 0], n[t]) for t in range(T)])
    cp_world = np.stack([transform_points(poses[t, 0], cp[t]) for t in range(T)])
    res = _run_facing(kp, n_world, poses, meshes, device)

    near = (np.abs(d) < CFG.query_distance - 1e-6) & ok
    far = np.abs(d) > CFG.query_distance + 1e-6  # outside, or deeper inside than the query reaches (culled)
    assert near.sum() > 300 and (d[near] < 0).sum() > 50 and far.sum() > 50
    np.testing.assert_allclose(res.distance[near], d[near], atol=1e-6, rtol=0)
    assert np.all(np.sign(res.distance[near & (np.abs(d) > 1e-6)]) == np.sign(d[near & (np.abs(d) > 1e-6)]))
    np.testing.assert_allclose(res.closest_point[near], cp_world[near], atol=1e-6, rtol=0)
    np.testing.assert_allclose(res.contact_normal[near], n_world[near], atol=1e-5, rtol=0)
    force = barrier_force(d[near], CFG.d_hat, CFG.d_ext, CFG.kappa, CFG.default_area)
    assert (force > 0.1).sum() > 50
    np.testing.assert_allclose(res.force[near], force, rtol=1e-6, atol=1e-9)
    assert np.all(res.object_id[near] == 0) and np.all(res.object_id[far] == -1)
    assert np.all(np.isinf(res.distance[far])) and np.all(res.force[far] == 0)
    np.testing.assert_array_equal(res.binary, (res.force > CFG.binary_threshold).astype(np.uint8))


@pytest.mark.parametrize("device", DEVICES)
def test_sphere_vertices_and_faces(device):
    """Icosphere: radially outside a vertex the closest point is that vertex; along a face normal it is the face centroid."""
    radius = 0.04
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    meshes = ContactMeshes.build([(sphere.vertices, sphere.faces)], device=device)
    rng = np.random.default_rng(3)
    vid = rng.choice(len(sphere.vertices), 100, replace=False)
    fid = rng.choice(len(sphere.faces), 100, replace=False)
    v = sphere.vertices[vid]
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    gap_v = rng.uniform(1e-5, 1.9e-3, 100)
    centroid = sphere.triangles_center[fid]
    fn = sphere.face_normals[fid]
    gap_f = rng.uniform(-1.9e-3, 1.9e-3, 100)
    local = np.concatenate([v + u * gap_v[:, None], centroid + fn * gap_f[:, None]])[None]
    expect_d = np.concatenate([gap_v, gap_f])
    expect_cp = np.concatenate([v, centroid])
    expect_n = np.concatenate([u, fn])
    pose = np.array([[[0.9, 1.2, 0.25, *quat_from_axis_angle(np.array([1.0, 2.0, 0.5]), 0.7)]]])
    res = _run_facing(transform_points(pose[0, 0], local[0])[None], rotate_vectors(pose[0, 0], expect_n)[None], pose, meshes, device)
    np.testing.assert_allclose(res.distance[0], expect_d, atol=1e-6, rtol=0)
    np.testing.assert_allclose(res.closest_point[0], transform_points(pose[0, 0], expect_cp), atol=1e-6, rtol=0)
    np.testing.assert_allclose(res.contact_normal[0], rotate_vectors(pose[0, 0], expect_n), atol=1e-5, rtol=0)
    np.testing.assert_allclose(
        res.force[0], barrier_force(expect_d, CFG.d_hat, CFG.d_ext, CFG.kappa, CFG.default_area), rtol=1e-6, atol=1e-9
    )


@pytest.mark.parametrize("device", DEVICES)
def test_plane_table_and_object_ids(device):
    """A table (box top face as the plane z = 0.1) and an object box: each keypoint reports the nearer one."""
    table = box_mesh([0.5, 0.5, 0.05])
    cube = box_mesh([0.02, 0.02, 0.02])
    meshes = ContactMeshes.build([cube, table], device=device)
    poses = np.array([[[0.0, 0.0, 0.12, 1, 0, 0, 0], [0.0, 0.0, 0.05, 1, 0, 0, 0]]])  # cube rests on the table top z = 0.1
    kp = np.array(
        [
            [0.2, 0.1, 0.1004],  # above the table plane: d = 0.4 mm, table
            [-0.3, 0.2, 0.0996],  # 0.4 mm inside the table
            [0.0, 0.0, 0.1405],  # above the cube top: 0.5 mm, cube
            [0.0205, 0.0, 0.12],  # beside the cube
            [0.0, 0.3, 0.2],  # far from both
        ]
    )[None]
    normals = np.tile([0.0, 0.0, -1.0], (1, 5, 1))
    normals[0, 3] = [-1.0, 0.0, 0.0]
    res = compute(kp, normals, poses, meshes, dt=0.04, device=device)
    np.testing.assert_array_equal(res.object_id[0], [1, 1, 0, 0, -1])
    np.testing.assert_allclose(res.distance[0, :4], [4e-4, -4e-4, 5e-4, 5e-4], atol=1e-6)
    np.testing.assert_allclose(res.closest_point[0, :4], [[0.2, 0.1, 0.1], [-0.3, 0.2, 0.1], [0, 0, 0.14], [0.02, 0, 0.12]], atol=1e-6)
    np.testing.assert_allclose(res.contact_normal[0, :4], [[0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0]], atol=1e-6)
    expected = barrier_force(np.array([4e-4, -4e-4, 5e-4, 5e-4]), CFG.d_hat, CFG.d_ext, CFG.kappa, CFG.default_area)
    np.testing.assert_allclose(res.force[0, :4], expected, rtol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_angular_gate_and_weighting(device):
    meshes = ContactMeshes.build([box_mesh([0.05, 0.05, 0.05])], device=device)
    angles = np.radians([0.0, 30.0, 60.0, 74.0, 76.0, 120.0])
    normals = np.stack([np.sin(angles), np.zeros_like(angles), -np.cos(angles)], axis=1)[None]
    kp = np.tile([0.0, 0.0, 0.0502], (1, len(angles), 1))  # 0.2 mm above the top face
    pose = np.array([[[0, 0, 0, 1, 0, 0, 0.0]]])
    full = barrier_force(np.array(2e-4), CFG.d_hat, CFG.d_ext, CFG.kappa, CFG.default_area)
    weighted = compute(kp, normals, pose, meshes, cfg=CFG, dt=0.04, device=device).force[0]
    gate_only = compute(kp, normals, pose, meshes, cfg=ContactConfig(angular_weighting=False, taxel_footprint=False), dt=0.04,
                        device=device).force[0]
    gate = angles <= CFG.max_angle
    np.testing.assert_allclose(weighted, np.where(gate, full * np.cos(angles), 0.0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(gate_only, np.where(gate, full, 0.0), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("device", DEVICES)
def test_slip_speed_is_relative_tangential_velocity(device):
    """Object slides +x at 0.1 m/s under keypoints that only move along the normal (or with it): slip 0.1 (or 0)."""
    meshes = ContactMeshes.build([box_mesh([0.05, 0.05, 0.05])], device=device)
    T, dt, v = 6, 0.04, 0.1
    t = np.arange(T) * dt
    poses = np.zeros((T, 1, 7))
    poses[:, 0, 0] = v * t
    poses[:, 0, 3] = 1.0
    kp = np.zeros((T, 3, 3))
    kp[:, 0] = [0.0, 0.0, 0.0502]  # fixed in the world
    kp[:, 1] = np.stack([np.zeros(T), np.zeros(T), 0.0502 - 1e-4 * np.arange(T)], 1)  # pressing along the normal
    kp[:, 2] = np.stack([v * t + 0.01, np.zeros(T), np.full(T, 0.0501)], 1)  # riding with the object
    normals = np.tile([0.0, 0.0, -1.0], (T, 3, 1))
    res = compute(kp, normals, poses, meshes, dt=dt, device=device)
    np.testing.assert_allclose(res.slip_speed[:, 0], v, rtol=1e-5)  # includes frame 0 (forward difference)
    np.testing.assert_allclose(res.slip_speed[:, 1], v, rtol=1e-5)
    np.testing.assert_allclose(res.slip_speed[:, 2], 0.0, atol=1e-6)

    # rotation: a point on the top face of a box spinning about z at w rad/s slides at w * r relative to a fixed keypoint
    w, r = 2.0, 0.03
    quats = quat_from_axis_angle(np.tile([0.0, 0.0, 1.0], (T, 1)), w * t)
    poses_rot = np.concatenate([np.zeros((T, 3)), quats], axis=1)[:, None]
    kp_rot = np.tile([r, 0.0, 0.0502], (T, 1, 1))
    res_rot = compute(kp_rot, np.tile([0.0, 0.0, -1.0], (T, 1, 1)), poses_rot, meshes, dt=dt, device=device)
    chord = 2 * r * math.sin(w * dt / 2) / dt  # finite-difference speed of the material point
    np.testing.assert_allclose(res_rot.slip_speed[:, 0], chord, rtol=1e-5)


def _frames_around_a_box(rng: np.random.Generator, T: int, K: int):
    """T random poses (T, 1, 7) of the 60 x 40 x 20 mm box below, K keypoints per frame in and around it
    (T, K, 3) world, and random unit normals (T, K, 3)."""
    poses = np.stack([random_pose(rng) for _ in range(T)])[:, None]
    local = rng.uniform(-0.033, 0.033, size=(T, K, 3)) * [1.0, 0.7, 0.35]
    kp = np.stack([transform_points(poses[t, 0], local[t]) for t in range(T)])
    normals = rng.normal(size=(T, K, 3))
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    return poses, kp, normals


@pytest.mark.parametrize("device", DEVICES)
def test_batches_give_identical_results(device):
    rng = np.random.default_rng(4)
    meshes = ContactMeshes.build([box_mesh([0.03, 0.02, 0.01])], device=device)
    T, K = 11, 64
    poses, kp, normals = _frames_around_a_box(rng, T, K)
    link = rng.integers(0, 5, K)
    one = compute(kp, normals, poses, meshes, kp_link=link, num_links=5, device=device)
    many = compute(kp, normals, poses, meshes, cfg=ContactConfig(batch_frames=3), kp_link=link, num_links=5, device=device)
    for name in ("distance", "closest_point", "contact_normal", "object_id", "face", "force", "slip_speed", "binary", "link_binary"):
        np.testing.assert_array_equal(getattr(one, name), getattr(many, name), err_msg=name)
    np.testing.assert_allclose(one.link_force, many.link_force, rtol=1e-6)
    np.testing.assert_array_equal(one.contacts, many.contacts)
    # link readings are consistent with the dense ones
    expect_links = np.zeros((T, 5), np.uint8)
    for k in range(K):
        expect_links[:, link[k]] |= one.binary[:, k]
    np.testing.assert_array_equal(one.link_binary, expect_links)
    np.testing.assert_array_equal(one.contacts, np.argwhere(one.binary))
    assert one.binary.sum() > 0


@pytest.mark.parametrize("device", DEVICES)
def test_fields_return_only_what_was_asked_for(device):
    """``ContactEngine.compute(fields=...)`` (what replay asks for): the arrays named are those of a full call,
    in batches that cross the frames; the rest are None; overflow is still flagged without the contact list
    (which contacts a full list keeps on CUDA is a race, so the lists are compared without overflow)."""
    meshes = ContactMeshes.build([box_mesh([0.03, 0.02, 0.01])], device=device)
    T, K = 7, 48
    poses, kp, normals = _frames_around_a_box(np.random.default_rng(5), T, K)
    engine = ContactEngine(meshes, ContactConfig(batch_frames=3), K, None, None, None, 3, device)
    full = engine.compute(kp, normals, poses, 0.04)
    some = engine.compute(kp, normals, poses, 0.04, fields=("binary", "force"))
    assert full.binary.sum() > 5 and not full.overflow
    np.testing.assert_array_equal(some.binary, full.binary)
    np.testing.assert_array_equal(some.force, full.force)
    assert some.distance is None and some.closest_point is None and some.contacts is None and some.link_force is None
    listed = engine.compute(kp, normals, poses, 0.04, fields=("contacts", "distance"))
    np.testing.assert_array_equal(listed.contacts, full.contacts)
    np.testing.assert_array_equal(listed.distance, full.distance)
    small = ContactEngine(meshes, ContactConfig(batch_frames=3, contact_capacity=5), K, None, None, None, 3, device)
    dropped = small.compute(kp, normals, poses, 0.04).contacts_dropped
    unlisted = small.compute(kp, normals, poses, 0.04, fields=("binary",))
    assert dropped > 0 and unlisted.overflow and unlisted.contacts_dropped == dropped
    with pytest.raises(ValueError, match="unknown fields \\['tactile'\\]"):
        engine.compute(kp, normals, poses, 0.04, fields=("tactile",))


@pytest.mark.parametrize("device", DEVICES)
def test_keypoints_as_torch_tensors_give_the_numpy_result(device):
    """A CUDA replay hands its forward kinematics to contact as tensors on the device, where they are checked
    and staged without a host copy: every array equals the numpy call's, in batches that cross the frames
    (the slip rows of a batch's edges too); a CPU tensor takes the host path; non-finite values are refused."""
    import torch

    meshes = ContactMeshes.build([box_mesh([0.03, 0.02, 0.01])], device=device)
    T, K = 8, 48
    poses, kp, normals = _frames_around_a_box(np.random.default_rng(6), T, K)
    engine = ContactEngine(meshes, ContactConfig(batch_frames=3), K, None, None, None, 3, device)
    want = engine.compute(kp, normals, poses, 0.04, episode_lengths=[5, 3])
    assert want.binary.sum() > 5 and want.slip_speed.max() > 0
    tdev = wp.device_to_torch(wp.get_device(device))
    for where in {"cpu", str(tdev)}:
        got = engine.compute(torch.as_tensor(kp, device=where), torch.as_tensor(normals, device=where), poses, 0.04,
                             episode_lengths=[5, 3])
        for name in ("distance", "closest_point", "contact_normal", "object_id", "face", "force", "slip_speed",
                     "binary", "link_binary", "contacts"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=f"{name}, tensor on {where}")
        np.testing.assert_allclose(got.link_force, want.link_force, rtol=1e-6)  # CUDA's atomic sums: any order
        bad = torch.as_tensor(kp, device=where).clone()
        bad[2, 7, 1] = float("nan")
        with pytest.raises(ValueError, match="kp_world contains non-finite values"):
            engine.compute(bad, torch.as_tensor(normals, device=where), poses, 0.04)


def test_errors_name_the_field():
    meshes = ContactMeshes.build([box_mesh([0.01, 0.01, 0.01])])
    kp = np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match="obj_poses"):
        compute(kp, kp, np.zeros((2, 2, 7)), meshes)
    with pytest.raises(ValueError, match="kp_link"):
        compute(kp, kp, np.tile([0, 0, 0, 1, 0, 0, 0.0], (2, 1, 1)), meshes, kp_link=np.array([0, 1, 5]), num_links=2)
    pose = np.tile([0, 0, 0, 1, 0, 0, 0.0], (2, 1, 1))
    with pytest.raises(ValueError, match="kp_area"):  # an engine built directly checks its layout too
        ContactEngine(meshes, ContactConfig(), 3, np.zeros(3, np.int32), 1, np.array([1e-5, 0.0, 1e-5]), 2, "cpu")
    with pytest.raises(ValueError, match="kp_world"):
        ContactEngine(meshes, ContactConfig(), 3, None, None, None, 2, "cpu").compute(kp[:, :, :2], kp, pose, 0.04)
    with pytest.raises(ValueError, match="dt"):
        compute(kp, kp, pose, meshes, dt=0.0)
    with pytest.raises(ValueError, match="ContactConfig.d_ext"):
        ContactConfig(d_ext=2e-3)
    with pytest.raises(ValueError, match="ContactConfig.sign_method"):
        ContactConfig(sign_method="rays")
    with pytest.raises(ValueError, match=r"objects\[0\] faces"):
        ContactMeshes.build([(np.zeros((8, 3)), np.array([[0, 1, 9]] * 4))])


@pytest.mark.parametrize("winding_sign", [False, True])
@pytest.mark.parametrize("footprint", [False, True])
def test_contact_kernel_cuda_layout_compiles_to_cuda_code(cuda_cubin, winding_sign, footprint):
    from fbi_data.contact.kernels import contact_kernel

    kernel = contact_kernel(angular_weighting=True, winding_sign=winding_sign, per_frame=False, footprint=footprint)
    assert cuda_cubin(kernel.module).stat().st_size > 1000


def test_compute_checks_each_input_once(monkeypatch):
    """The functional ``compute`` hands its checked frames to the engine, which checks the layout it builds."""
    import fbi_data.contact.engine as engine_module

    calls = []
    for name in ("_validate_frames", "_validate_layout"):
        real = getattr(engine_module, name)
        monkeypatch.setattr(engine_module, name, lambda *a, _real=real, _name=name: calls.append(_name) or _real(*a))
    meshes = ContactMeshes.build([box_mesh([0.01, 0.01, 0.01])])
    kp = np.tile([[0.0, 0.0, 0.0105]], (2, 3, 1))
    normals = np.tile([[0.0, 0.0, -1.0]], (2, 3, 1))
    out = compute(kp, normals, np.tile([0, 0, 0, 1, 0, 0, 0.0], (2, 1, 1)), meshes)
    assert sorted(calls) == ["_validate_frames", "_validate_layout"] and out.binary.shape == (2, 3)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("where", ["centre", "half ring", "full ring", "outside"])
def test_taxel_footprint_reads_a_corner_under_its_samples(device, where):
    """A cube's corner 0.2 mm into the plane of a keypoint's taxel (area 16 mm^2, disc radius 2.26 mm):
    under the centre or under a sample of the footprint's rings (e1 = +y, e2 = -x for a +z normal) the
    keypoint reads the depth of that sample inside the cube (0.2 mm / sqrt(3) under its three faces)
    and registers contact; point readings register it under the centre only; beyond the disc, nothing."""
    area = 16e-6
    radius = np.sqrt(area / np.pi)
    e1, e2 = np.array([0.0, 1.0, 0.0]), np.array([-1.0, 0.0, 0.0])
    corner = {"centre": np.zeros(3), "half ring": 0.5 * radius * e1,
              "full ring": radius * (np.cos(np.pi / 6) * e1 + np.sin(np.pi / 6) * e2), "outside": 1.5 * radius * e1}[where]
    v, f = box_mesh([0.005, 0.005, 0.005])
    a = np.array([1.0, 1.0, 1.0]) / np.sqrt(3)  # the body diagonal turned onto -z: a corner points down
    axis = np.cross(a, [0, 0, -1.0])
    R = _rotation(axis / np.linalg.norm(axis), np.arccos(-a[2]))
    pose = np.array([[[corner[0], corner[1], 0.005 * np.sqrt(3) - 0.0002, *_quat(R)]]])
    meshes = ContactMeshes.build([(v, f)], device=device)
    kp, normal = np.zeros((1, 1, 3)), np.array([[[0.0, 0.0, 1.0]]])
    on = compute(kp, normal, pose, meshes, cfg=ContactConfig(), kp_area=np.array([area]), device=device)
    off = compute(kp, normal, pose, meshes, cfg=ContactConfig(taxel_footprint=False), kp_area=np.array([area]),
                  device=device)
    if where == "outside":
        assert on.binary[0, 0] == 0 and off.binary[0, 0] == 0
        return
    assert on.distance[0, 0] == pytest.approx(-0.0002 / np.sqrt(3), abs=2e-6) and on.binary[0, 0] == 1
    assert off.binary[0, 0] == (1 if where == "centre" else 0)


def _rotation(k: np.ndarray, angle: float) -> np.ndarray:
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _quat(R: np.ndarray) -> np.ndarray:
    from fbi_data.transforms import matrix_to_pose

    M = np.eye(4)
    M[:3, :3] = R
    return matrix_to_pose(M)[3:]
