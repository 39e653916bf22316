"""The engine on real object meshes (envpool torus and duck) against IPC Toolkit and trimesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fbi_data.contact import ContactConfig, ContactMeshes, compute
from fbi_data.transforms import transform_points
from tests.fbi_data.contact.conftest import DEVICES, random_pose

ipctk = pytest.importorskip("ipctk")


def _nearest_squared_distance(mesh: trimesh.Trimesh, points: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """Exact min over triangles of ``ipctk.point_triangle_distance`` (m^2), for points whose distance is <= bound.

    Only triangles whose bounding sphere comes within ``bound`` can hold the minimum, so ipctk runs on those.
    """
    tris = mesh.vertices[mesh.faces]
    centre = tris.mean(axis=1)
    radius = np.linalg.norm(tris - centre[:, None], axis=2).max(axis=1)
    out = np.empty(len(points))
    for i, p in enumerate(points):
        cand = np.flatnonzero(np.linalg.norm(centre - p, axis=1) - radius <= bound[i] + 1e-9)
        out[i] = min(ipctk.point_triangle_distance(p, *tris[f]) for f in cand)
    return out


def _points_around(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator, reach: float) -> np.ndarray:
    """Random points within ``reach`` (m) of the surface, both sides, in the object frame."""
    surface, face = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(1 << 31)))
    offset = rng.uniform(-reach, reach, n)[:, None] * mesh.face_normals[face]
    return surface + offset + rng.normal(scale=reach / 4, size=(n, 3))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ["torus_mesh", "duck_mesh"])
@pytest.mark.parametrize("sign_method", ["pseudonormal", "winding"])
def test_squared_distance_and_sign_match_ipctk_and_trimesh(name, sign_method, device, request):
    mesh: trimesh.Trimesh = request.getfixturevalue(name)
    rng = np.random.default_rng(5)
    cfg = ContactConfig(sign_method=sign_method, taxel_footprint=False)  # point readings, as ipctk measures
    local = _points_around(mesh, 300, rng, reach=0.0015)
    pose = random_pose(rng)
    meshes = ContactMeshes.build([(mesh.vertices, mesh.faces)], device=device)
    kp = transform_points(pose, local)[None]
    res = compute(kp, np.zeros_like(kp), pose[None, None], meshes, cfg=cfg, device=device)

    found = res.object_id[0] == 0
    nearest = _nearest_squared_distance(mesh, local, np.full(len(local), cfg.query_distance))
    assert np.array_equal(found, nearest < cfg.query_distance**2) and found.sum() > 250
    d = res.distance[0, found].astype(np.float64)
    tris = mesh.vertices[mesh.faces]
    ours = np.array([ipctk.point_triangle_distance(p, *tris[f]) for p, f in zip(local[found], res.face[0, found])])
    np.testing.assert_allclose(d * d, ours, rtol=1e-6)  # our distance is the ipctk distance to our face
    np.testing.assert_allclose(d * d, nearest[found], rtol=1e-6)  # and that face is the nearest one
    inside = mesh.contains(local[found])
    clear = np.abs(d) > 1e-5
    np.testing.assert_array_equal((d < 0)[clear], inside[clear])


def _posed_frames(mesh: trimesh.Trimesh, T: int, K: int, rng: np.random.Generator):
    """T random object poses (T, 1, 7), K points within 1.8 mm of the surface per frame in the object
    frame (T, K, 3) and in the world, and random unit keypoint normals (T, K, 3)."""
    poses = np.stack([random_pose(rng) for _ in range(T)])[:, None]
    local = np.stack([_points_around(mesh, K, rng, reach=0.0018) for _ in range(T)])
    kp = np.stack([transform_points(poses[t, 0], local[t]) for t in range(T)])
    normals = rng.normal(size=(T, K, 3))
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    return poses, local, kp, normals


@pytest.mark.parametrize("device", DEVICES)
def test_matches_cpu_reference(device, torus_mesh):
    """Parity: every device reproduces the float64 numpy/trimesh reference, so CPU and CUDA agree with each other."""
    poses, local, kp, normals = _posed_frames(torus_mesh, 3, 200, np.random.default_rng(6))
    meshes_cpu = ContactMeshes.build([(torus_mesh.vertices, torus_mesh.faces)], device="cpu")
    meshes_dev = ContactMeshes.build([(torus_mesh.vertices, torus_mesh.faces)], device=device)
    point = ContactConfig(taxel_footprint=False)  # point readings: the ipctk distance below is at the keypoint
    ref = compute(kp, normals, poses, meshes_cpu, point, dt=0.04, device="cpu")
    got = compute(kp, normals, poses, meshes_dev, point, dt=0.04, device=device)
    np.testing.assert_array_equal(got.object_id, ref.object_id)
    hit = ref.object_id >= 0
    np.testing.assert_allclose(got.distance[hit], ref.distance[hit], atol=1e-7)
    np.testing.assert_allclose(got.closest_point[hit], ref.closest_point[hit], atol=1e-7)
    np.testing.assert_allclose(got.contact_normal[hit], ref.contact_normal[hit], atol=1e-5)
    np.testing.assert_allclose(got.force, ref.force, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got.slip_speed, ref.slip_speed, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(got.binary, ref.binary)
    np.testing.assert_array_equal(got.contacts, ref.contacts)
    # and the reference itself is right: exact nearest distance from ipctk
    nearest = _nearest_squared_distance(torus_mesh, local[hit], np.abs(ref.distance[hit]).astype(np.float64))
    np.testing.assert_allclose(got.distance[hit].astype(np.float64) ** 2, nearest, rtol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_episodes_laid_end_to_end_read_as_each_alone(device, torus_mesh):
    """Several episodes in one call (``episode_lengths``), in staged batches that cross their
    boundaries (2 frames), read exactly what each episode reads alone on the CPU (on CUDA: to the
    parity tolerances of ``test_matches_cpu_reference``); slip is never taken across episodes."""
    lengths = [3, 1, 4]
    poses, _, kp, normals = _posed_frames(torus_mesh, sum(lengths), 120, np.random.default_rng(9))
    meshes_cpu = ContactMeshes.build([(torus_mesh.vertices, torus_mesh.faces)], device="cpu")
    meshes_dev = ContactMeshes.build([(torus_mesh.vertices, torus_mesh.faces)], device=device)
    got = compute(kp, normals, poses, meshes_dev, ContactConfig(batch_frames=2), dt=0.04, device=device,
                  episode_lengths=lengths)
    bounds = np.cumsum(lengths)[:-1]
    alone = [compute(k, n, p, meshes_cpu, dt=0.04, device="cpu")
             for k, n, p in zip(np.split(kp, bounds), np.split(normals, bounds), np.split(poses, bounds), strict=True)]
    assert np.any(got.slip_speed > 0) and np.all(got.slip_speed[3] == 0)  # a one-frame episode has no motion
    for name in ("distance", "force", "slip_speed", "binary", "object_id"):
        want = np.concatenate([getattr(r, name) for r in alone])
        if device == "cpu":
            np.testing.assert_array_equal(getattr(got, name), want, err_msg=name)
        elif name in ("binary", "object_id"):
            np.testing.assert_array_equal(getattr(got, name), want, err_msg=name)
        else:
            finite = np.isfinite(want)
            np.testing.assert_allclose(getattr(got, name)[finite], want[finite], rtol=1e-5, atol=1e-7, err_msg=name)
    with pytest.raises(ValueError, match="episode_lengths"):
        compute(kp, normals, poses, meshes_cpu, dt=0.04, device="cpu", episode_lengths=[3, 3])


@pytest.mark.parametrize("device", DEVICES)
def test_contact_list_overflow_is_flagged(device):
    from fbi_data.contact import box_mesh

    meshes = ContactMeshes.build([box_mesh([0.05, 0.05, 0.05])], device=device)
    T, K = 5, 40
    kp = np.zeros((T, K, 3))
    kp[..., 0] = np.linspace(-0.04, 0.04, K)
    kp[..., 2] = 0.0499  # all 0.1 mm inside the top face: all in binary contact
    normals = np.tile([0.0, 0.0, -1.0], (T, K, 1))
    poses = np.tile([0, 0, 0, 1, 0, 0, 0.0], (T, 1, 1))
    ok = compute(kp, normals, poses, meshes, device=device)
    assert not ok.overflow and ok.contacts_dropped == 0 and len(ok.contacts) == T * K
    small = compute(kp, normals, poses, meshes, cfg=ContactConfig(contact_capacity=50, batch_frames=2), device=device)
    assert small.overflow
    assert small.contacts_dropped == (2 * K - 50) * 2 + (K - 50 if K > 50 else 0)
    assert len(small.contacts) + small.contacts_dropped == T * K
    np.testing.assert_array_equal(small.binary, ok.binary)  # dense readings are never truncated


def test_thread_layouts_agree(torus_mesh):
    """The CPU's one-thread-per-frame kernel reading frames in place, and CUDA's one-thread-per-(frame,
    keypoint) kernel in place and from staged batches (row 0 the frame before the batch, the last row
    the one after), all run on the CPU, write identical outputs, for one episode and for several laid
    end to end in one launch or in batches of 2 frames (the CUDA-vs-CPU parity runs only where a GPU is)."""
    from fbi_data.contact.engine import previous_frames

    rng = np.random.default_rng(8)
    T, K = 6, 150
    poses, _, kp, normals = _posed_frames(torus_mesh, T, K, rng)
    meshes = ContactMeshes.build([(torus_mesh.vertices, torus_mesh.faces)], device="cpu")
    link = rng.integers(0, 4, size=K)
    for lengths in ([T], [1, 3, 2]):
        prev = previous_frames(lengths)
        out = {(v, b): _run_engine(meshes, poses, kp, normals, link, prev, K, v, b)
               for v in ("cpu", "cuda-layout", "cuda-staged") for b in (T, 2)}
        ref = out[("cpu", T)]
        assert (ref["object_id"] >= 0).mean() > 0.3 and len(ref["contacts"]) > 0
        assert np.any(ref["slip_speed"] > 0)  # the previous-frame rows are read
        for key, value in out.items():
            for name in ref:
                np.testing.assert_array_equal(value[name], ref[name], err_msg=f"{key} {lengths}: {name}")
    # slip of an episode's first frame is taken against its second, never the previous episode's last
    one = _run_engine(meshes, poses[1:4], kp[1:4], normals[1:4], link, previous_frames([3]), K, "cuda-staged", 2)
    np.testing.assert_array_equal(ref["slip_speed"][1:4], one["slip_speed"])
    assert not np.array_equal(previous_frames([T])[1:4], previous_frames([1, 3, 2])[1:4])


def _run_engine(meshes, poses, kp, normals, link, prev, K, variant, batch):
    """Outputs of the contact engine over all frames in batches of ``batch`` frames, one thread layout."""
    import warp as wp

    from fbi_data.contact import ContactEngine
    from fbi_data.contact.engine import _Staged
    from fbi_data.transforms import quat_to_matrix

    T = len(kp)
    engine = ContactEngine(meshes, ContactConfig(), K, link, 4, np.full(K, 1e-5), batch, "cpu",
                           per_frame=variant == "cpu")
    if variant == "cuda-staged":
        engine._staged_inputs = tuple(_Staged((batch + 2, n), dtype, engine.device) for n, dtype in
                                      ((K, wp.vec3d), (K, wp.vec3d), (1, wp.mat33d), (1, wp.vec3d)))
        engine._staged_prev = _Staged((batch,), wp.int32, engine.device)
    rot, pos = quat_to_matrix(poses[..., 3:7]), np.ascontiguousarray(poses[..., :3])
    out = {name: [] for name in engine.outputs}
    contacts = []
    for start in range(0, T, batch):
        n = engine.stage(kp, normals, rot, pos, prev, start, min(start + batch, T))
        engine.launch(n, 0.04, start)
        batch_contacts, dropped = engine.fetch(n, None, start)
        assert dropped == 0
        contacts.append(batch_contacts)
        for name, buf in engine.outputs.items():
            out[name].append(buf.np[:n].copy())
    out = {name: np.concatenate(parts) for name, parts in out.items()}
    contacts = np.concatenate(contacts)
    out["contacts"] = contacts[np.lexsort((contacts[:, 1], contacts[:, 0]))]
    return out


def test_winding_sign_on_a_nearly_closed_mesh():
    """A sphere with a hole (as envpool's bowl or phone meshes have, see ObjectAsset.closed): the
    winding-number sign, which replay uses for such objects, still tells inside from outside."""
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.02)
    fan = np.flatnonzero(np.any(ball.faces == 0, axis=1))  # the triangles around vertex 0 go
    ball.update_faces(np.setdiff1d(np.arange(len(ball.faces)), fan))
    ball.remove_unreferenced_vertices()
    assert not ball.is_watertight
    rng = np.random.default_rng(9)
    dirs = rng.normal(size=(400, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    depth = rng.choice([-0.001, 0.001], size=400)  # 1 mm inside or outside
    kp = (dirs * (0.02 + depth)[:, None])[None]
    meshes = ContactMeshes.build([(ball.vertices, ball.faces)], device="cpu")
    res = compute(kp, -dirs[None], np.array([[[0, 0, 0, 1, 0, 0, 0.0]]]), meshes,
                  cfg=ContactConfig(sign_method="winding"), dt=0.04)
    hit = res.object_id[0] >= 0
    assert hit.mean() > 0.95
    np.testing.assert_array_equal(res.distance[0][hit] < 0, depth[hit] < 0)
