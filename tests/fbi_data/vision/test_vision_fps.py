"""Farthest-point sampling: reference equality, coverage, padding, determinism, candidate cap."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from fbi_data.vision import SceneMeshes, VisionConfig, farthest_point_sample, render_point_clouds


def naive_fps(points: np.ndarray, num: int, start: int) -> list[int]:
    picks, dist = [start], np.full(len(points), np.inf)
    for _ in range(num - 1):
        dist = np.minimum(dist, ((points - points[picks[-1]]) ** 2).sum(1))
        picks.append(int(np.argmax(dist)))
    return picks


def covering_radius(points: np.ndarray, subset: np.ndarray) -> float:
    """Largest distance from a point of the cloud to its nearest subset point."""
    d = np.linalg.norm(points[:, None, :] - subset[None, :, :], axis=-1)
    return float(d.min(1).max())


@pytest.mark.parametrize("method", ["warp", "block", "torch"])
def test_fps_matches_reference_and_covers_better_than_random(device, method):
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(3, 2000, 3)) * [0.1, 0.05, 0.02]
    tdev = wp.device_to_torch(device)
    pts = torch.as_tensor(cloud, dtype=torch.float32, device=tdev)
    start = torch.tensor([0, 5, 17], device=tdev)
    idx = farthest_point_sample(pts, 128, start=start, method=method).cpu().numpy()
    for f in range(3):
        assert idx[f].tolist() == naive_fps(cloud[f], 128, int(start[f]))
        assert len(set(idx[f].tolist())) == 128
        random_pick = rng.choice(2000, 128, replace=False)
        assert covering_radius(cloud[f], cloud[f, idx[f]]) < 0.7 * covering_radius(cloud[f], cloud[f, random_pick])


@pytest.mark.parametrize("method", ["warp", "block", "torch"])
def test_fps_uses_only_counted_points_and_pads_by_cycling(device, method):
    tdev = wp.device_to_torch(device)
    pts = torch.rand(3, 50, 3, device=tdev)
    count = torch.tensor([50, 7, 0], device=tdev)  # valid candidates come first
    idx = farthest_point_sample(pts, 20, count, start=torch.tensor([0, 3, 0], device=tdev), method=method).cpu()
    assert len(set(idx[0].tolist())) == 20
    first = idx[1, :7].tolist()
    assert sorted(first) == list(range(7)) and first[0] == 3  # all valid ones, each once
    assert idx[1].tolist() == [first[j % 7] for j in range(20)]
    assert idx[2].tolist() == [0] * 20  # no valid point


def test_fps_methods_agree_on_large_batches(device):
    tdev = wp.device_to_torch(device)
    pts = torch.rand(4, 3000, 3, generator=torch.Generator().manual_seed(1)).to(tdev)
    count = torch.tensor([3000, 2500, 900, 1], device=tdev)
    start = torch.tensor([10, 0, 899, 0], device=tdev)
    a = farthest_point_sample(pts, 1024, count, start, method="warp")
    b = farthest_point_sample(pts, 1024, count, start, method="torch")
    c = farthest_point_sample(pts, 1024, count, start, method="block")
    assert torch.equal(a, b) and torch.equal(a, c)


def test_render_pads_small_clouds_and_is_deterministic(device, vis):
    scene = SceneMeshes.build([vis.box_mesh((0.02, 0.02, 0.02))], [0], device=device)
    poses = vis.static_poses([[0, 0, 0]], 2)
    cfg = VisionConfig(num_points=1024, seed=1)
    out = render_point_clouds(poses, scene, [vis.down_camera()], cfg, device=device)
    n = int(out.num_visible[0])
    assert 0 < n < 1024  # a 2 cm box covers fewer pixels than points asked
    assert len(np.unique(out.points[0], axis=0)) == n  # all visible points, then repeats
    np.testing.assert_array_equal(out.points[0, n:], out.points[0, np.arange(n, 1024) % n])
    again = render_point_clouds(poses, scene, [vis.down_camera()], cfg, device=device)
    np.testing.assert_array_equal(out.points, again.points)
    big = SceneMeshes.build([vis.box_mesh((0.3, 0.3, 0.02))], [0], device=device)
    a = render_point_clouds(poses, big, [vis.down_camera()], VisionConfig(num_points=64, seed=1), device=device)
    b = render_point_clouds(poses, big, [vis.down_camera()], VisionConfig(num_points=64, seed=2), device=device)
    assert not np.array_equal(a.points, b.points)  # the seed picks the FPS start point
    assert len(np.unique(a.points[0], axis=0)) == 64


def test_max_candidates_subsamples_before_fps(device, vis):
    scene = SceneMeshes.build([vis.box_mesh((0.3, 0.3, 0.02))], [0], device=device)
    poses = vis.static_poses([[0, 0, 0]], 2)
    exact = render_point_clouds(poses, scene, [vis.down_camera()], VisionConfig(num_points=128), device=device)
    capped = render_point_clouds(poses, scene, [vis.down_camera()], VisionConfig(num_points=128, max_candidates=512),
                                 device=device)
    assert capped.num_visible[0] == exact.num_visible[0] > 512  # counts what the camera saw
    assert len(np.unique(capped.points[0], axis=0)) == 128
    np.testing.assert_allclose(capped.points[..., 2], 0.01, atol=1e-5)
    assert not np.array_equal(capped.points, exact.points)
    # still spread over the whole face: FPS over a random subset
    assert np.all(np.abs(capped.points[0, :, :2]).max(0) > 0.13)


@pytest.mark.parametrize("method", ["torch", "warp", "block"])
def test_garbage_past_the_count_is_never_picked(method):
    """Ray buffers hold uninitialised memory (NaN on CUDA) past each frame's hit count; a NaN
    distance would win every argmax (torch.minimum propagates NaN)."""
    import warp as wp

    wp.init()
    pts = torch.rand(2, 50, 3, generator=torch.Generator().manual_seed(0))
    pts[:, 30:] = float("nan")
    count = torch.tensor([30, 20])
    idx = farthest_point_sample(pts, 16, count, torch.zeros(2, dtype=torch.long), method=method)
    assert (idx[0] < 30).all() and (idx[1] < 20).all()
    assert len(set(idx[0].tolist())) == 16


def test_grid_fps_is_exact_on_surfaces_with_duplicates_and_ties():
    """The Warp kernel skips grid cells; on surface-like clouds (most cells empty), with duplicated
    points and a lattice full of equal distances, it must pick exactly what the plain loop picks."""
    g = torch.Generator().manual_seed(3)
    sphere = torch.randn(6, 700, 3, generator=g)
    sphere = sphere / sphere.norm(dim=-1, keepdim=True) * 0.03
    lattice = torch.stack(torch.meshgrid(*(torch.arange(9.0),) * 2, indexing="ij"), -1).reshape(-1, 2) * 0.004
    plane = torch.cat([lattice, torch.full((81, 1), -0.04)], 1).expand(6, -1, -1)
    pts = torch.cat([sphere, plane, sphere[:, :50]], 1) + torch.tensor([0.4, -0.1, 0.6])
    count = torch.tensor([831, 831, 600, 100, 5, 1])
    start = (torch.rand(6, generator=g) * count).long()
    a = farthest_point_sample(pts, 512, count, start, method="warp")
    b = farthest_point_sample(pts, 512, count, start, method="torch")
    assert torch.equal(a, b)


def test_block_fps_with_many_lanes_is_exact(monkeypatch):
    """The block kernel's reductions across lanes (max, then the smallest index holding it) decide
    every pick; Warp runs the lanes of a CPU block as fibers when enable_cpu_blocks is set, so the
    CUDA layout is checked here against the grid kernel, ties and duplicates included."""
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    g = torch.Generator().manual_seed(5)
    sphere = torch.randn(4, 900, 3, generator=g)
    sphere = sphere / sphere.norm(dim=-1, keepdim=True) * 0.03
    lattice = torch.stack(torch.meshgrid(*(torch.arange(12.0),) * 2, indexing="ij"), -1).reshape(-1, 2) * 0.004
    plane = torch.cat([lattice, torch.full((144, 1), -0.04)], 1).expand(4, -1, -1)
    pts = torch.cat([sphere, plane, sphere[:, :60]], 1)  # 1104 points: several per lane, duplicates
    count = torch.tensor([1104, 1000, 300, 3])  # fewer than the lanes, too, and padding by cycling
    start = torch.tensor([7, 1050, 0, 2])
    a = farthest_point_sample(pts, 512, count, start, method="warp")
    b = farthest_point_sample(pts, 512, count, start, method="block")
    assert torch.equal(a, b)


def test_fps_kernels_compile_to_cuda_code(cuda_cubin):
    import fbi_data.vision.fps

    assert cuda_cubin(fbi_data.vision.fps).stat().st_size > 1000
