"""The Warp rigid fit and ICP (fbi_learn.rigid) against known motions and an SVD Kabsch oracle."""

import numpy as np
import pytest
import torch

from fbi_data.rotation import rodrigues
from fbi_learn.rigid import displacement, rigid_fit, rigid_icp

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _rotation(axis: list[float], angle: float) -> torch.Tensor:
    """The rotation by ``angle`` rad about ``axis``."""
    return rodrigues(torch.tensor(axis) / torch.tensor(axis).norm() * angle)


def _kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rotation and translation b ~ R a + t by SVD (float64 oracle)."""
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    u, _, vt = np.linalg.svd((a - ca).T @ (w[:, None] * (b - cb)))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rot, cb - rot @ ca


def test_displacement_is_the_motion_minus_the_points_to_float32_rounding_under_tf32():
    gen = torch.Generator().manual_seed(0)
    p = 0.1 + 0.05 * torch.randn(2, 50, 3, generator=gen)
    rot = torch.stack([_rotation([1.0, 2.0, 0.5], 0.02), _rotation([0.0, 0.3, 1.0], -0.05)])
    t = 1e-3 * torch.randn(2, 3, generator=gen)
    exact = (p.double() @ rot.double().transpose(1, 2) + t.double()[:, None] - p.double())
    torch.set_float32_matmul_precision("high")  # TF32 products, where a GPU has them: not used here
    try:
        d = displacement(p, rot, t)
    finally:
        torch.set_float32_matmul_precision("highest")
    assert d.shape == (2, 50, 3) and d.dtype == torch.float32
    assert torch.allclose(d.double(), exact, rtol=0, atol=2e-7)  # TF32 products would be off by ~1e-4
    assert exact.abs().max() > 1e-3  # a motion of millimetres, resolved to 0.2 um


@pytest.mark.parametrize("device", DEVICES)
def test_rigid_fit_recovers_the_motion_of_the_weighted_points_only(device):
    torch.manual_seed(0)
    rot, t = _rotation([1.0, 2.0, 0.5], 0.2), torch.tensor([0.01, -0.02, 0.005])
    a = torch.rand(1, 200, 3) * 0.05 + torch.tensor([0.3, -0.2, 0.5])  # a 5 cm body away from the origin
    b = a @ rot.T + t
    b[:, 150:] = torch.rand(1, 50, 3)  # other bodies, weighted 0
    w = torch.ones(1, 200)
    w[:, 150:] = 0.0
    a, b, w = a.to(device), b.to(device), w.to(device)
    r_fit, t_fit = rigid_fit(a, b, w)
    assert r_fit.device.type == device
    assert torch.allclose(r_fit[0].cpu(), rot, atol=1e-5) and torch.allclose(t_fit[0].cpu(), t, atol=2e-6)
    assert torch.det(r_fit[0]) > 0.99  # a rotation, not a reflection
    r_all, _ = rigid_fit(a, b, torch.ones_like(w))
    assert not torch.allclose(r_all[0].cpu(), rot, atol=1e-2)
    # no weight at all: no motion rather than an arbitrary one
    r0, t0 = rigid_fit(a, b, torch.zeros_like(w))
    assert torch.equal(r0[0].cpu(), torch.eye(3)) and torch.equal(t0[0].cpu(), torch.zeros(3))


def test_rigid_fit_matches_a_weighted_kabsch_on_noisy_pairs_per_batch_element():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 300, 3)) * [0.04, 0.02, 0.01] + [0.1, 0.4, 0.3]
    rots = [_rotation(list(rng.normal(size=3)), ang).double().numpy() for ang in (0.02, 0.1, 0.3)]
    b = np.stack([a[i] @ rots[i].T + rng.normal(size=3) * 0.01 for i in range(3)])
    b += rng.normal(size=b.shape) * 0.002  # 2 mm noise: the least-squares motion is no longer exact
    w = rng.uniform(0.0, 1.0, size=(3, 300))
    r_fit, t_fit = rigid_fit(*(torch.tensor(x, dtype=torch.float32) for x in (a, b, w)), steps=5)
    for i in range(3):
        r_ref, t_ref = _kabsch(a[i], b[i], w[i])
        np.testing.assert_allclose(r_fit[i].numpy(), r_ref, atol=2e-5)
        np.testing.assert_allclose(t_fit[i].numpy(), t_ref, atol=2e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_rigid_icp_finds_a_body_motion_between_clouds_without_correspondences(device):
    torch.manual_seed(0)
    body = torch.randn(1, 400, 3) * torch.tensor([0.03, 0.02, 0.01])  # an ellipsoidal blob (m), no symmetry
    rot, t = _rotation([0.3, -1.0, 0.4], 0.05), torch.tensor([0.004, -0.003, 0.002])  # 3 degrees, 5 mm
    other = torch.rand(1, 100, 3) * 0.1 + torch.tensor([0.1, 0.0, 0.0])  # a second body, static
    p0 = torch.cat([body, other], 1)
    p1 = torch.cat([(body @ rot.T + t)[:, torch.randperm(400)], other], 1)[:, torch.randperm(500)]
    w0 = torch.cat([torch.ones(1, 400), torch.zeros(1, 100)], 1)
    w1 = (torch.cdist(p1, other).amin(-1) > 1e-6).float()
    p0, p1, w0, w1 = (x.to(device) for x in (p0, p1, w0, w1))
    zero = torch.zeros_like(p0)
    r_fit, t_fit = rigid_icp(p0, p1, w0, w1, zero, iters=20)
    assert r_fit.device.type == device
    err = (body @ r_fit[0].cpu().T + t_fit[0].cpu() - (body @ rot.T + t)).norm(dim=-1)
    assert err.max() < 2e-4, err.max()  # m
    r_init, t_init = rigid_icp(p0, p1, w0, w1, zero, iters=0)  # from the (zero) flow alone: no motion
    assert torch.allclose(r_init[0].cpu(), torch.eye(3), atol=1e-5) and t_init.abs().max() < 1e-6
    # the other body's points are no targets: a body without object points to match keeps its estimate
    r_none, t_none = rigid_icp(p0, p1, w0, torch.zeros_like(w1), zero, iters=5)
    assert torch.allclose(r_none[0].cpu(), torch.eye(3), atol=1e-5) and t_none.abs().max() < 1e-6


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
def test_rigid_icp_is_captured_by_a_torch_cuda_graph():
    torch.manual_seed(0)
    body = torch.randn(1, 400, 3, device="cuda") * torch.tensor([0.03, 0.02, 0.01], device="cuda")
    rot, t = _rotation([0.0, 1.0, 0.2], 0.04).cuda(), torch.tensor([0.003, 0.001, -0.002], device="cuda")
    p0, p1, w = body.clone(), body @ rot.T + t, torch.ones(1, 400, device="cuda")
    flow = torch.zeros_like(p0)
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        eager = rigid_icp(p0, p1, w, w, flow, iters=10)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, stream=side):
        out = rigid_icp(p0, p1, w, w, flow, iters=10)
    p1.copy_(body)  # replays read the static inputs: no motion now
    graph.replay()
    torch.cuda.synchronize()
    assert torch.allclose(out[0], torch.eye(3, device="cuda").expand(1, 3, 3), atol=1e-5)
    p1.copy_(body @ rot.T + t)
    graph.replay()
    torch.cuda.synchronize()
    assert torch.allclose(out[0], eager[0], atol=1e-6) and torch.allclose(out[1], eager[1], atol=1e-7)
    assert torch.allclose(out[0][0], rot, atol=1e-4)


def test_rigid_kernels_compile_to_cuda_code(cuda_cubin):
    import fbi_learn.rigid

    assert cuda_cubin(fbi_learn.rigid).stat().st_size > 1000


def test_icp_over_its_candidate_points_or_their_hash_grid_is_the_search_over_every_point(replayed_store, monkeypatch):
    from fbi_learn import rigid
    from fbi_learn.dataset import open_store

    a = open_store(replayed_store, ("point_cloud", "point_flow", "point_segment")).arrays
    t = np.array([2, 9, 30, 55, 80])
    p0, p1 = torch.from_numpy(a["point_cloud"][t]), torch.from_numpy(a["point_cloud"][t + 1])
    is_obj = torch.from_numpy(a["point_segment"][np.stack([t, t + 1])] == 0).float()  # (2, B, N)
    torch.manual_seed(0)  # probabilities as a half-trained segmentation gives them, some near the 0.75 cut
    w0, w1 = (0.1 + 0.8 * m + 0.1 * torch.rand_like(m) for m in is_obj)
    w1[:, ::7] = 0.75
    flow = torch.from_numpy(a["point_flow"][t]) + 0.001 * torch.randn(*p0.shape)
    _, count = rigid._candidates(w1)
    assert 0 < int(count.min()) and int(count.max()) < p1.shape[1]  # the search does skip points
    fast = rigid_icp(p0, p1, w0, w1, flow, iters=10, grid=False)
    grid = rigid_icp(p0, p1, w0, w1, flow, iters=10, grid=True)  # candidates within trim, hashed
    assert torch.equal(grid[0], rigid_icp(p0, p1, w0, w1, flow, iters=10)[0])  # the default, whichever it takes
    every = (torch.arange(p1.shape[1], dtype=torch.int32).repeat(len(t), 1), torch.full((len(t),), p1.shape[1], dtype=torch.int32))
    monkeypatch.setattr(rigid, "_candidates", lambda w: every)
    full = rigid_icp(p0, p1, w0, w1, flow, iters=10, grid=False)
    assert torch.equal(fast[0], full[0]) and torch.equal(fast[1], full[1])
    assert torch.equal(grid[0], full[0]) and torch.equal(grid[1], full[1])
    assert not torch.allclose(full[0], torch.eye(3).expand_as(full[0]), atol=1e-6)  # it did move
