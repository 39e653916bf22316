"""Ray-cast point clouds against analytic scenes: surfaces, occlusion, flow, segments, crop."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh
import warp as wp

from fbi_data.transforms import quat_from_axis_angle, quat_to_matrix, transform_points
from fbi_data.vision import CameraConfig, RayCaster, SceneMeshes, VisionConfig, render_point_clouds
from fbi_data.vision.render import crop_boxes


def raw_hits(scene, cams, poses, box_lo=None, box_hi=None, seed=0):
    """All rays of frame 0..T-1 as numpy: points (T, R, 3), flow (T, R, 3), body (T, R)."""
    num = poses.shape[0]
    lo = np.full((num, 3), -np.inf) if box_lo is None else np.tile(box_lo, (num, 1))
    hi = np.full((num, 3), np.inf) if box_hi is None else np.tile(box_hi, (num, 1))
    point, flow, body = RayCaster(scene, cams, poses, lo, hi, seed).cast(0, num)
    return point.cpu().numpy(), flow.cpu().numpy(), body.cpu().numpy()


def test_box_points_lie_on_the_visible_face_only(device, vis):
    scene = SceneMeshes.build([vis.box_mesh((0.2, 0.2, 0.2))], [0], device=device)
    out = render_point_clouds(vis.static_poses([[0, 0, 0]]), scene, [vis.down_camera()], VisionConfig(num_points=256),
                              device=device)
    pts = out.points[0]
    assert out.num_visible[0] > 1000
    np.testing.assert_allclose(pts[:, 2], 0.1, atol=1e-5)  # top face only, never the bottom (z = -0.1)
    assert np.all(np.abs(pts[:, :2]) <= 0.1 + 1e-5)
    assert np.all(out.segment == 0)


def test_rotated_box_and_sphere_points_on_front_surface(device, vis):
    """Every point is on the mesh (1e-5 m) on a face turned towards the camera."""
    rot = quat_from_axis_angle([1.0, 1.0, 0.0], 0.7)
    cases = ((vis.box_mesh((0.15, 0.1, 0.2)), rot), (vis.sphere_mesh(0.08), np.array([1.0, 0, 0, 0])))
    for (verts, faces), quat in cases:
        pose = np.concatenate([[0.02, -0.01, 0.0], quat])[None, None]
        scene = SceneMeshes.build([(verts, faces)], [0], device=device)
        cam = vis.down_camera(0.8)
        out = render_point_clouds(pose, scene, [cam], VisionConfig(num_points=512), device=device)
        world = trimesh.Trimesh(transform_points(pose[0, 0], verts), faces, process=False)
        closest, dist, tri = trimesh.proximity.closest_point(world, out.points[0].astype(np.float64))
        assert dist.max() < 1e-5
        to_cam = np.asarray(cam.position) - out.points[0]
        assert np.all(np.einsum("ij,ij->i", world.face_normals[tri], to_cam) > 0)


def test_occluded_body_is_hidden_behind_the_near_one(device, vis):
    """A small box at z 0.25..0.35 above a wide slab (top z = 0.1): the slab is shadowed."""
    scene = SceneMeshes.build([vis.box_mesh((0.4, 0.4, 0.2)), vis.box_mesh((0.1, 0.1, 0.1))], [-1, 3], device=device)
    poses = vis.static_poses([[0, 0, 0], [0, 0, 0.3]])
    _, _, body = raw_hits(scene, [vis.down_camera()], poses)
    point, _, _ = raw_hits(scene, [vis.down_camera()], poses)
    rear = point[0][body[0] == 0]
    front = point[0][body[0] == 1]
    np.testing.assert_allclose(rear[:, 2], 0.1, atol=1e-5)
    np.testing.assert_allclose(front[:, 2], 0.35, atol=1e-5)
    shadow = 0.05 * (1.0 - 0.1) / (1.0 - 0.35)  # top face of the near box projected onto the slab
    in_shadow = np.all(np.abs(rear[:, :2]) < shadow - 1e-3, axis=1)
    assert not np.any(in_shadow)
    ring = np.all(np.abs(rear[:, :2]) < shadow + 0.02, axis=1)
    assert ring.sum() > 50  # the slab is seen right up to the shadow's edge
    out = render_point_clouds(poses, scene, [vis.down_camera()], VisionConfig(num_points=256), device=device)
    assert set(np.unique(out.segment)) == {-1, 3}
    seg_of_height = np.where(np.isclose(out.points[0, :, 2], 0.35, atol=1e-5), 3, -1)
    np.testing.assert_array_equal(out.segment[0], seg_of_height)


def test_flow_of_translating_and_rotating_bodies_is_analytic(device, vis):
    num = 5
    verts, faces = vis.box_mesh((0.1, 0.08, 0.06))
    scene = SceneMeshes.build([(verts, faces), vis.sphere_mesh(0.04)], [0, 1], device=device)
    poses = vis.static_poses([[0.0, 0.0, 0.0], [0.12, 0.0, 0.02]], num)
    poses[:, 1, :3] += np.arange(num)[:, None] * np.array([0.003, -0.002, 0.001])  # sphere translates
    angles = 0.05 * np.arange(num)
    poses[:, 0, 3:] = quat_from_axis_angle(np.array([0.3, 0.2, 1.0]), angles)  # box spins about its centre
    out = render_point_clouds(poses, scene, [vis.down_camera(0.9)], VisionConfig(num_points=512), device=device)
    rot = quat_to_matrix(poses[:, 0, 3:])
    for i in range(num - 1):
        p, f, s = out.points[i].astype(np.float64), out.flow[i], out.segment[i]
        np.testing.assert_allclose(f[s == 1], np.tile([0.003, -0.002, 0.001], ((s == 1).sum(), 1)), atol=2e-6)
        expected = p[s == 0] @ (rot[i + 1] @ rot[i].T).T - p[s == 0]
        np.testing.assert_allclose(f[s == 0], expected, atol=2e-6)
        assert (s == 0).sum() > 50 and (s == 1).sum() > 50
    assert np.all(out.flow[-1] == 0)


def test_crop_box_keeps_exactly_the_hits_inside(device, vis):
    scene = SceneMeshes.build([vis.box_mesh((0.4, 0.4, 0.2)), vis.sphere_mesh(0.05)], [-1, 0], device=device)
    poses = vis.static_poses([[0, 0, 0], [0.05, 0.02, 0.2]])
    cam = vis.down_camera()
    lo, hi = np.array([-0.03, -0.05, 0.05]), np.array([0.12, 0.1, 0.3])
    point, _, body = raw_hits(scene, [cam], poses)
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)  # the kernel compares in float32
    inside = (body[0] >= 0) & np.all((point[0] >= lo32) & (point[0] <= hi32), axis=1)
    cfg = VisionConfig(num_points=256, crop_box_center=tuple((lo + hi) / 2), crop_box_size=tuple(hi - lo))
    out = render_point_clouds(poses, scene, [cam], cfg, device=device)
    assert out.num_visible[0] == inside.sum() > 300  # pixel-rectangle culling loses no ray
    assert np.all((out.points[0] >= lo - 1e-6) & (out.points[0] <= hi + 1e-6))
    # Cropping around given hand points: the box is their AABB plus the margin.
    hand = np.array([[[0.0, 0.0, 0.2], [0.08, 0.05, 0.25]]])
    out = render_point_clouds(poses, scene, [cam], VisionConfig(num_points=128, crop_margin=0.02),
                              crop_points=hand, device=device)
    assert np.all(out.points[0] >= hand[0].min(0) - 0.02 - 1e-6)
    assert np.all(out.points[0] <= hand[0].max(0) + 0.02 + 1e-6)


def test_near_range_blinds_and_far_range_drops(device, vis):
    scene = SceneMeshes.build([vis.box_mesh((0.1, 0.1, 0.1))], [0], device=device)
    poses = vis.static_poses([[0, 0, 0]])
    assert render_point_clouds(poses, scene, [vis.down_camera(1.0, far=0.8)], device=device).num_visible[0] == 0
    # The top face is 0.25 m from a camera at 0.3 m: inside a 0.26 m minimum range, beyond 0.24 m.
    blind = render_point_clouds(poses, scene, [replace(vis.down_camera(0.3), near=0.26)], device=device)
    seen = render_point_clouds(poses, scene, [replace(vis.down_camera(0.3), near=0.24)], device=device)
    assert blind.num_visible[0] == 0 and seen.num_visible[0] > 0
    assert np.all(blind.points == 0)


def test_two_cameras_fuse_both_sides(device, vis):
    """Cameras above and below a thin slab see both faces."""
    scene = SceneMeshes.build([vis.box_mesh((0.2, 0.2, 0.02))], [0], device=device)
    up = CameraConfig(position=(0, 0, -1.0), look_at=(0, 0, 0), up=(0, 1, 0), near=0.05)
    out = render_point_clouds(vis.static_poses([[0, 0, 0]]), scene, [vis.down_camera(), up],
                              VisionConfig(num_points=512),
                              device=device)
    z = out.points[0, :, 2]
    assert np.all(np.isclose(np.abs(z), 0.01, atol=1e-5))
    assert (z > 0).sum() > 150 and (z < 0).sum() > 150


def test_depth_noise_is_seeded(device, vis):
    scene = SceneMeshes.build([vis.box_mesh((0.2, 0.2, 0.2))], [0], device=device)
    cam = vis.down_camera(depth_noise_std=0.002)
    poses = vis.static_poses([[0, 0, 0]])
    a = render_point_clouds(poses, scene, [cam], VisionConfig(num_points=256, seed=3), device=device)
    b = render_point_clouds(poses, scene, [cam], VisionConfig(num_points=256, seed=3), device=device)
    np.testing.assert_array_equal(a.points, b.points)
    dz = a.points[0, :, 2] - 0.1
    assert 0.001 < dz.std() < 0.003  # noise along the ray is ~ along z here


def _moving_scene(vis, num_frames: int) -> tuple[list, np.ndarray]:
    """A table, a sphere and a box moving over it: meshes and (T, 3, 7) poses."""
    meshes = [vis.box_mesh((0.4, 0.4, 0.1)), vis.sphere_mesh(0.05), vis.box_mesh((0.05, 0.08, 0.03))]
    poses = vis.static_poses([[0, 0, 0], [0.0, 0.05, 0.15], [0.02, -0.03, 0.1]], num_frames)
    poses[:, 2, :3] += np.arange(num_frames)[:, None] * 0.01
    poses[:, 1, 0] -= np.arange(num_frames) * 0.004
    return meshes, poses


def test_episodes_laid_end_to_end_render_as_each_alone(device, vis):
    """Episodes in one call (``episode_lengths``, one seed each) give each episode exactly the clouds
    of a call for it alone: its own noise and FPS starts, flow zero on its last frame only."""
    lengths, seeds = [3, 1, 5], [4, 9, 2]
    meshes, poses = _moving_scene(vis, sum(lengths))
    scene = SceneMeshes.build(meshes, [-1, 0, 1], device=device)
    cam = vis.down_camera(depth_noise_std=0.002)
    cfg = VisionConfig(num_points=128, goal_points=16, frames_per_batch=4)  # batches across episode ends
    goals = [poses[0, 1], None, poses[-1, 1]]
    got = render_point_clouds(poses, scene, [cam], cfg, goal_pose=goals, device=device,
                              episode_lengths=lengths, episode_seeds=seeds)
    bounds = np.cumsum(lengths)[:-1]
    alone = [render_point_clouds(p, scene, [cam], replace(cfg, seed=s), goal_pose=g, device=device)
             for p, s, g in zip(np.split(poses, bounds), seeds, goals, strict=True)]
    for name in ("points", "segment", "flow", "goal_points", "num_visible"):
        np.testing.assert_array_equal(getattr(got, name), np.concatenate([getattr(a, name) for a in alone]), err_msg=name)
    moving = np.abs(got.flow).sum(axis=(1, 2)) > 0
    np.testing.assert_array_equal(moving, [True, True, False, False, True, True, True, True, False])
    with pytest.raises(ValueError, match="max_candidates"):
        render_point_clouds(poses, scene, [cam], replace(cfg, max_candidates=64), goal_pose=goals, device=device,
                            episode_lengths=lengths, episode_seeds=seeds)


def test_episodes_laid_end_to_end_on_cuda_match_the_cpu(vis):
    """CUDA parity of the per-episode seeds, frame indices and flow ends (the same rays hit, 1e-5 m)."""
    if "cuda" not in vis.devices:
        pytest.skip("device cuda not available")
    lengths, seeds = [3, 1, 5], [4, 9, 2]
    meshes, poses = _moving_scene(vis, sum(lengths))
    cam = vis.down_camera(depth_noise_std=0.002)
    out = {}
    for dev in ("cpu", "cuda"):
        scene = SceneMeshes.build(meshes, [-1, 0, 1], device=dev)
        caster = RayCaster(scene, [cam], poses, np.full((9, 3), -np.inf), np.full((9, 3), np.inf), seeds, lengths)
        out[dev] = [x.cpu().numpy() for x in caster.cast(0, sum(lengths))]
    (pa, fa, ba), (pb, fb, bb) = out["cpu"], out["cuda"]
    agree = ba == bb
    assert agree.mean() > 0.999
    hit = agree & (ba >= 0)
    np.testing.assert_allclose(pa[hit], pb[hit], atol=1e-5)
    np.testing.assert_allclose(fa[hit], fb[hit], atol=1e-5)
    assert np.all(fb[[2, 3, 8]][hit[[2, 3, 8]]] == 0)


@pytest.mark.parametrize("other", ["cpu", "cuda"])
def test_device_parity(device, other, vis):
    """Same scene on two devices: the same rays hit, at the same places (1e-5 m)."""
    if other not in vis.devices:
        pytest.skip(f"device {other} not available")
    meshes = [vis.box_mesh((0.4, 0.4, 0.1)), vis.sphere_mesh(0.05), vis.box_mesh((0.05, 0.08, 0.03))]
    poses = vis.static_poses([[0, 0, 0], [0.0, 0.05, 0.15], [0.02, -0.03, 0.1]], 3)
    poses[:, 2, :3] += np.arange(3)[:, None] * 0.01
    results = []
    for dev in (device, other):
        scene = SceneMeshes.build(meshes, [-1, 0, 1], device=dev)
        results.append(raw_hits(scene, [vis.down_camera()], poses))
    (pa, fa, ba), (pb, fb, bb) = results
    agree = ba == bb
    assert agree.mean() > 0.999  # rays grazing an edge may flip
    hit = agree & (ba >= 0)
    np.testing.assert_allclose(pa[hit], pb[hit], atol=1e-5)
    np.testing.assert_allclose(fa[hit], fb[hit], atol=1e-5)


def test_bad_inputs_name_the_field(vis):
    box = vis.box_mesh((0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="segment_ids has shape"):
        SceneMeshes.build([box, box], [0], device="cpu")
    with pytest.raises(ValueError, match=r"bodies\[1\] faces index outside"):
        SceneMeshes.build([box, (box[0], box[1] + 100)], [0, 1], device="cpu")
    scene = SceneMeshes.build([box], [0], device="cpu")
    with pytest.raises(ValueError, match=r"body_poses: shape \(2, 7\), expected \(T, 1, 7\)"):
        render_point_clouds(np.zeros((2, 7)), scene)
    with pytest.raises(ValueError, match=r"crop_points: shape"):
        render_point_clouds(vis.static_poses([[0, 0, 0]], 2), scene, crop_points=np.zeros((3, 4, 3)))


def test_torch_inputs_give_the_same_cloud(device, vis):
    import torch

    scene = SceneMeshes.build([vis.box_mesh((0.2, 0.2, 0.2))], [0], device=device)
    poses = vis.static_poses([[0, 0, 0]], 2)
    hand = np.array([[[0.0, 0.0, 0.1], [0.05, 0.05, 0.1]]] * 2)
    a = render_point_clouds(poses, scene, [vis.down_camera()], VisionConfig(num_points=64), crop_points=hand)
    for where in {"cpu", str(wp.device_to_torch(scene.device))}:  # a CUDA replay's keypoints stay on its device
        b = render_point_clouds(torch.as_tensor(poses, device=where), scene, [vis.down_camera()],
                                VisionConfig(num_points=64), crop_points=torch.as_tensor(hand, device=where))
        np.testing.assert_array_equal(a.points, b.points)
    # the boxes reduced from a tensor are the numpy ones, bit for bit
    points = np.random.default_rng(3).normal(size=(5, 40, 3))
    cfg = VisionConfig(crop_margin=0.013)
    for got, want in zip(crop_boxes(5, cfg, torch.as_tensor(points, device=where)), crop_boxes(5, cfg, points),
                         strict=True):
        assert got.dtype == want.dtype == np.float64
        np.testing.assert_array_equal(got, want)


def test_the_casts_body_frames_are_the_host_formulas(device, vis):
    """The set-up's per-(frame, body) transforms and bounding spheres, made on the device from the poses: the
    host formulas (quaternion normalised in float64, then float32; the sphere centre moved by the pose), for
    quaternions off unit length and frames of several episodes."""
    from fbi_data.transforms import pose_to_xyzw, transform_points

    scene = SceneMeshes.build([vis.box_mesh((0.1, 0.05, 0.02)), vis.sphere_mesh(0.03)], [0, 1], device=device)
    rng = np.random.default_rng(8)
    T = 9
    poses = np.concatenate([rng.normal(scale=0.1, size=(T, 2, 3)), rng.normal(size=(T, 2, 4))], axis=-1)
    caster = RayCaster(scene, [vis.down_camera()])
    caster.set_frames(poses, np.full((T, 3), -1.0), np.full((T, 3), 1.0), [3, 4], [5, 4])
    np.testing.assert_allclose(caster.body_pose.numpy(), pose_to_xyzw(poses), rtol=0, atol=1e-7)
    centres = transform_points(poses, np.broadcast_to(scene.bound_center, (T, 2, 3))[:, :, None])[:, :, 0]
    np.testing.assert_allclose(caster.body_sphere.numpy()[..., :3], centres, rtol=0, atol=1e-7)
    np.testing.assert_allclose(caster.body_sphere.numpy()[..., 3], np.broadcast_to(scene.bound_radius, (T, 2)),
                               rtol=1e-7)
    assert caster.allocations > 0 and caster.body_pose.shape == (T, 2)
    for bad in (0.0, np.nan):
        poses[4, 1, 3:7] = bad
        with pytest.raises(ValueError, match=r"body_poses: frame 4, body 1: quaternion .* cannot be normalised"):
            caster.set_frames(poses, np.full((T, 3), -1.0), np.full((T, 3), 1.0), [3, 4], [5, 4])


def test_tile_masks_never_drop_a_body_a_ray_can_hit():
    """Every pixel whose ray enters a body's bounding sphere lies in a tile listing that body,
    including spheres partly outside the image and one reaching behind the camera."""
    from fbi_data.transforms import pose_to_matrix
    from fbi_data.vision.raycast import TILE_PX

    cam = CameraConfig()
    to_world = pose_to_matrix(cam.cam_to_world())
    rng = np.random.default_rng(0)
    # sphere centres in the camera frame: in view, at the image border, around the camera
    local = np.concatenate([rng.uniform([-0.3, -0.3, 0.4], [0.3, 0.3, 1.2], (40, 3)),
                            [[0.55, 0.0, 0.6], [0.0, 0.0, 0.02], [0.0, -0.5, 0.5]]])
    radii = np.concatenate([rng.uniform(0.005, 0.08, 40), [0.05, 0.1, 0.08]])
    centers = local @ to_world[:3, :3].T + to_world[:3, 3]
    masks = tile_masks(cam, centers[None], radii[None], "cpu")[0]
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    seen, tiles = 0, masks[v.ravel() // TILE_PX, u.ravel() // TILE_PX]
    for b, (c, r) in enumerate(zip(local, radii)):
        t = d @ c  # closest approach along each unit ray, camera at the origin
        hit = (np.linalg.norm(c) <= r) | ((t > 0) & (np.sum(c**2) - t**2 <= r**2))
        seen += hit.any()
        listed = (tiles >> b) & 1
        assert np.all(listed[hit] == 1), f"body {b}: a pixel that sees it is in a tile without it"
    assert seen >= 30
    # the sphere around the camera is in every tile; a small one in view in a few
    assert np.all((masks >> 41) & 1)
    small = int(np.argmin(np.where(np.abs(local[:40, :2]).max(1) < 0.1, radii[:40], 1.0)))
    assert ((masks >> small) & 1).sum() < masks.size / 4


def tile_masks(cam, centers: np.ndarray, radii: np.ndarray, device: str) -> np.ndarray:
    """``body_tile_masks`` of ``centers (T, B, 3)``, ``radii (T, B)`` on ``device``, back on the host."""
    import warp as wp

    from fbi_data.vision.raycast import body_tile_masks, tile_grid

    T, B = radii.shape
    out = wp.empty((T, *tile_grid(cam)), dtype=wp.int64, device=device)
    body_tile_masks(cam, wp.array(centers, dtype=wp.vec3d, device=device), wp.array(radii, dtype=wp.float64, device=device),
                    wp.empty((T, B), dtype=wp.vec4i, device=device), out)
    return out.numpy()


def numpy_tile_masks(cam, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """The host version the kernels replaced (fbi_data/vision/raycast.py at 79db959), as the reference."""
    from fbi_data.transforms import pose_to_matrix
    from fbi_data.vision.raycast import TILE_PX

    T, B = radii.shape
    world_to_cam = np.linalg.inv(pose_to_matrix(cam.cam_to_world()))
    c = centers @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    x, y, z, r = c[..., 0], c[..., 1], c[..., 2], radii
    front = z - r > 1e-6
    z0, z1 = np.where(front, z - r, 1.0), np.where(front, z + r, 1.0)
    u = np.stack([cam.fx * (x + sx * r) / zz + cam.cx for sx in (-1, 1) for zz in (z0, z1)])
    v = np.stack([cam.fy * (y + sy * r) / zz + cam.cy for sy in (-1, 1) for zz in (z0, z1)])
    tiles_u, tiles_v = -(-cam.width // TILE_PX), -(-cam.height // TILE_PX)
    tu0 = np.where(front, np.floor(u.min(0) - 1) // TILE_PX, 0).clip(0, tiles_u)
    tu1 = np.where(front, np.floor(u.max(0) + 1) // TILE_PX, tiles_u).clip(-1, tiles_u - 1)
    tv0 = np.where(front, np.floor(v.min(0) - 1) // TILE_PX, 0).clip(0, tiles_v)
    tv1 = np.where(front, np.floor(v.max(0) + 1) // TILE_PX, tiles_v).clip(-1, tiles_v - 1)
    ju, jv = np.arange(tiles_u), np.arange(tiles_v)
    in_u = (ju >= tu0[..., None]) & (ju <= tu1[..., None])
    in_v = (jv >= tv0[..., None]) & (jv <= tv1[..., None])
    bits = np.left_shift(np.int64(1), np.minimum(np.arange(B), 63).astype(np.int64))
    bits[63:] = -1
    cover = in_v[:, :, :, None] & in_u[:, :, None, :]
    return np.bitwise_or.reduce(np.where(cover, bits[None, :, None, None], np.int64(0)), axis=1)


def test_tile_mask_kernels_are_bitwise_the_host_version(device):
    """Spheres in view, across the image border, behind and around the camera, with more than 63 bodies
    (whose tiles test every body): the kernels' masks equal the numpy ones bit for bit."""
    from fbi_data.transforms import pose_to_matrix

    cam = CameraConfig(width=200, height=150)  # tiles that do not divide the image
    to_world = pose_to_matrix(cam.cam_to_world())
    rng = np.random.default_rng(1)
    local = rng.uniform([-0.5, -0.5, -0.3], [0.5, 0.5, 1.5], (60, 70, 3))
    radii = rng.uniform(0.005, 0.15, (60, 70))
    centers = local @ to_world[:3, :3].T + to_world[:3, 3]
    masks = tile_masks(cam, centers, radii, device)
    np.testing.assert_array_equal(masks, numpy_tile_masks(cam, centers, radii))
    assert (masks == -1).any() and ((masks >= 0) & (masks != 0)).any()  # both kinds of tile were made


def test_raycast_kernels_compile_to_cuda_code(cuda_cubin):
    import fbi_data.vision.raycast

    assert cuda_cubin(fbi_data.vision.raycast).stat().st_size > 1000
