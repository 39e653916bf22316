"""Depth-camera ray casting with Warp: hidden-surface removal and per-point flow.

Each pixel's ray is tested against every body's BVH (built once, in the body
frame; the ray is moved into the body frame instead of refitting meshes), and
the nearest hit wins. One launch covers a batch of frames for one camera.
Because a hit is attached to a known body at body-frame point ``p_b``, its
flow to the next frame is exact: ``pose_b(i+1) * p_b - pose_b(i) * p_b``.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from fbi_data.transforms import pose_to_matrix
from fbi_data.vision.config import CameraConfig
from fbi_data.vision.scene import SceneMeshes
from fbi_data.warp_buffers import Buffer

wp.set_module_options({"enable_backward": False})  # no gradient flows through these kernels: forward code only

#: Body index written for rays that give no point (miss, out of range, cropped).
NO_HIT = -1
#: ray parameter (m) of a miss: beyond every scene
MISS_T = wp.constant(1.0e30)
#: Side (px) of the image tiles over which the bodies a ray may hit are listed.
TILE_PX = 16


@wp.func
def _sphere_entry_t(origin: wp.vec3, direction: wp.vec3, sphere: wp.vec4) -> float:
    """Ray parameter t where ``origin + t * direction`` enters ``sphere`` (centre, radius); ``MISS_T`` if it misses."""
    oc = wp.vec3(sphere[0], sphere[1], sphere[2]) - origin
    dd = wp.dot(direction, direction)
    t_mid = wp.dot(oc, direction) / dd
    miss2 = wp.dot(oc, oc) - t_mid * t_mid * dd
    r2 = sphere[3] * sphere[3]
    if miss2 > r2:
        return MISS_T
    return t_mid - wp.sqrt((r2 - miss2) / dd)


@wp.func
def _box_span(origin: wp.vec3, direction: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> wp.vec2:
    """Ray parameters (t_enter, t_exit) of ``origin + t * direction`` in the box [lo, hi], t >= 0;
    t_enter > t_exit when the ray misses it."""
    t0 = float(0.0)
    t1 = float(MISS_T)
    for a in range(3):
        if wp.abs(direction[a]) < 1.0e-12:
            if origin[a] < lo[a] or origin[a] > hi[a]:
                return wp.vec2(MISS_T, -MISS_T)
        else:
            inv = 1.0 / direction[a]
            ta = (lo[a] - origin[a]) * inv
            tb = (hi[a] - origin[a]) * inv
            t0 = wp.max(t0, wp.min(ta, tb))
            t1 = wp.min(t1, wp.max(ta, tb))
    return wp.vec2(t0, t1)


@wp.kernel
def _cast_rays_kernel(
    # scene
    mesh_ids: wp.array(dtype=wp.uint64),
    body_pose: wp.array2d(dtype=wp.transform),
    body_sphere: wp.array2d(dtype=wp.vec4),
    tile_mask: wp.array3d(dtype=wp.int64),
    # camera
    cam_to_world: wp.transform,
    intrinsics: wp.vec4,
    depth_range: wp.vec2,
    noise_std: float,
    seed_offset: int,
    image_size: wp.vec2i,
    # per frame: its episode's seed, its index in the episode (the noise stream), the frame after it
    # in the episode (flow; -1 for an episode's last frame)
    seed_in: wp.array(dtype=wp.int32),
    episode_frame_in: wp.array(dtype=wp.int32),
    next_in: wp.array(dtype=wp.int32),
    rect_in: wp.array2d(dtype=wp.int32),
    crop_lo_in: wp.array(dtype=wp.vec3),
    crop_hi_in: wp.array(dtype=wp.vec3),
    frame0: int,
    ray_offset: int,
    # out, (frames of the batch, rays)
    point_out: wp.array2d(dtype=wp.vec3),
    flow_out: wp.array2d(dtype=wp.vec3),
    body_out: wp.array2d(dtype=wp.int32),
):
    i, k = wp.tid()
    f = frame0 + i
    col = ray_offset + k
    w = rect_in[f, 2]
    if k >= w * rect_in[f, 3]:
        body_out[i, col] = NO_HIT
        return
    u = rect_in[f, 0] + k % w
    v = rect_in[f, 1] + k // w
    # Unnormalised direction with unit z in the camera frame: t is then the z-depth.
    d_cam = wp.vec3((float(u) - intrinsics[2]) / intrinsics[0], (float(v) - intrinsics[3]) / intrinsics[1], 1.0)
    origin = wp.transform_get_translation(cam_to_world)
    direction = wp.transform_vector(cam_to_world, d_cam)

    # A hit beyond the crop box is cropped anyway: stop looking past the box's far side (plus ten
    # noise deviations, so noisy depths that fall back inside are still found), and skip rays that
    # miss the box, before any body is tested.
    lo = crop_lo_in[f]
    hi = crop_hi_in[f]
    span = _box_span(origin, direction, lo, hi)
    if span[0] > span[1]:
        body_out[i, col] = NO_HIT
        return
    best_t = wp.min(depth_range[1], span[1] + 10.0 * noise_std + 1.0e-6)
    best_b = int(NO_HIT)
    best_o = wp.vec3()
    best_d = wp.vec3()
    # bodies whose image can cover this pixel's tile (bit b: body b; all bits past 63 bodies)
    mask = tile_mask[f, v // TILE_PX, u // TILE_PX]
    for b in range(mesh_ids.shape[0]):
        if b < 63 and ((mask >> wp.int64(b)) & wp.int64(1)) == wp.int64(0):
            continue
        # Bounding-sphere test first: most rays miss most bodies.
        if _sphere_entry_t(origin, direction, body_sphere[f, b]) > best_t:
            continue
        inv = wp.transform_inverse(body_pose[f, b])
        o_b = wp.transform_point(inv, origin)
        d_b = wp.transform_vector(inv, direction)
        hit = wp.mesh_query_ray(mesh_ids[b], o_b, d_b, best_t)
        if hit.result and hit.t > 0.0 and hit.t < best_t:
            best_t = hit.t
            best_b = b
            best_o = o_b
            best_d = d_b

    # A surface nearer than the minimum range blinds the pixel rather than being seen through.
    if best_b == NO_HIT or best_t < depth_range[0]:
        body_out[i, col] = NO_HIT
        return
    depth = best_t
    if noise_std > 0.0:
        rng = wp.rand_init(seed_in[f] + seed_offset, (episode_frame_in[f] * image_size[1] + v) * image_size[0] + u)
        depth = depth + noise_std * wp.randn(rng)
    p_body = best_o + depth * best_d
    p_world = wp.transform_point(body_pose[f, best_b], p_body)
    if p_world[0] < lo[0] or p_world[1] < lo[1] or p_world[2] < lo[2]:
        body_out[i, col] = NO_HIT
        return
    if p_world[0] > hi[0] or p_world[1] > hi[1] or p_world[2] > hi[2]:
        body_out[i, col] = NO_HIT
        return
    flow = wp.vec3()
    f_next = next_in[f]
    if f_next >= 0:
        flow = wp.transform_point(body_pose[f_next, best_b], p_body) - p_world
    point_out[i, col] = p_world
    flow_out[i, col] = flow
    body_out[i, col] = best_b


@wp.func
def _tile_span(lo: wp.float64, hi: wp.float64, tiles: int) -> wp.vec2i:
    """First and last tile (clipped to [0, tiles] and [-1, tiles - 1]) of the pixel span ``lo..hi``, one pixel of slack."""
    px = wp.float64(TILE_PX)
    first = wp.floor(wp.floor(lo - wp.float64(1.0)) / px)
    last = wp.floor(wp.floor(hi + wp.float64(1.0)) / px)
    first = wp.min(wp.max(first, wp.float64(0.0)), wp.float64(tiles))
    last = wp.min(wp.max(last, wp.float64(-1.0)), wp.float64(tiles - 1))
    return wp.vec2i(int(first), int(last))


@wp.kernel
def _sphere_tiles_kernel(
    center_in: wp.array2d(dtype=wp.vec3d),
    radius_in: wp.array2d(dtype=wp.float64),
    world_to_cam: wp.mat44d,
    intrinsics: wp.vec4d,
    tiles: wp.vec2i,
    tile_range_out: wp.array2d(dtype=wp.vec4i),
):
    """Per (frame, body): the tiles ``[u0, u1, v0, v1]`` (inclusive) its bounding sphere can project into."""
    f, b = wp.tid()
    w = world_to_cam
    p = center_in[f, b]
    r = radius_in[f, b]
    x = p[0] * w[0, 0] + p[1] * w[0, 1] + p[2] * w[0, 2] + w[0, 3]
    y = p[0] * w[1, 0] + p[1] * w[1, 1] + p[2] * w[1, 2] + w[1, 3]
    z = p[0] * w[2, 0] + p[1] * w[2, 1] + p[2] * w[2, 2] + w[2, 3]
    if not (z - r > wp.float64(1.0e-6)):  # reaches behind the camera: the whole image
        tile_range_out[f, b] = wp.vec4i(0, tiles[0], 0, tiles[1])
        return
    # the image of a sphere lies within the projections of its box's corners at the nearest and farthest depth
    u_lo = wp.float64(1.0e300)
    u_hi = wp.float64(-1.0e300)
    v_lo = wp.float64(1.0e300)
    v_hi = wp.float64(-1.0e300)
    for k in range(2):
        zz = z - r
        if k == 1:
            zz = z + r
        for side in range(2):
            s = wp.float64(2 * side - 1)
            u = intrinsics[0] * (x + s * r) / zz + intrinsics[2]
            v = intrinsics[1] * (y + s * r) / zz + intrinsics[3]
            u_lo = wp.min(u_lo, u)
            u_hi = wp.max(u_hi, u)
            v_lo = wp.min(v_lo, v)
            v_hi = wp.max(v_hi, v)
    su = _tile_span(u_lo, u_hi, tiles[0])
    sv = _tile_span(v_lo, v_hi, tiles[1])
    tile_range_out[f, b] = wp.vec4i(su[0], su[1], sv[0], sv[1])


@wp.kernel
def _tile_mask_kernel(tile_range_in: wp.array2d(dtype=wp.vec4i), mask_out: wp.array3d(dtype=wp.int64)):
    """Per (frame, tile row, tile column): bit b set for each body b whose span covers the tile (all bits from
    body 63 on)."""
    f, tv, tu = wp.tid()
    mask = wp.int64(0)
    for b in range(tile_range_in.shape[1]):
        r = tile_range_in[f, b]
        if tu >= r[0] and tu <= r[1] and tv >= r[2] and tv <= r[3]:
            if b < 63:
                mask = mask | (wp.int64(1) << wp.int64(b))
            else:
                mask = wp.int64(-1)
    mask_out[f, tv, tu] = mask


@wp.kernel
def _body_frames_kernel(
    pose_in: wp.array3d(dtype=wp.float64),
    bound_center: wp.array(dtype=wp.vec3d),
    bound_radius: wp.array(dtype=wp.float64),
    pose_out: wp.array2d(dtype=wp.transform),
    sphere_out: wp.array2d(dtype=wp.vec4),
    center_out: wp.array2d(dtype=wp.vec3d),
    radius_out: wp.array2d(dtype=wp.float64),
):
    """Per (frame, body) of ``pose_in (T, B, 7)`` world ``[x, y, z, qw, qx, qy, qz]``: the cast's transform
    (float32, quaternion normalised in float64) and the body's bounding sphere in the world, float64 for
    the tile masks and float32 ``(centre, radius)`` for the rays' sphere test."""
    f, b = wp.tid()
    qw = pose_in[f, b, 3]
    qx = pose_in[f, b, 4]
    qy = pose_in[f, b, 5]
    qz = pose_in[f, b, 6]
    n = wp.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    q = wp.quatd(qx / n, qy / n, qz / n, qw / n)
    p = wp.vec3d(pose_in[f, b, 0], pose_in[f, b, 1], pose_in[f, b, 2])
    pose_out[f, b] = wp.transform(wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2])),
                                  wp.quat(wp.float32(q[0]), wp.float32(q[1]), wp.float32(q[2]), wp.float32(q[3])))
    c = wp.quat_rotate(q, bound_center[b]) + p
    r = bound_radius[b]
    center_out[f, b] = c
    radius_out[f, b] = r
    sphere_out[f, b] = wp.vec4(wp.float32(c[0]), wp.float32(c[1]), wp.float32(c[2]), wp.float32(r))


def tile_grid(cam: CameraConfig) -> tuple[int, int]:
    """Tiles ``(tiles_v, tiles_u)`` of ``TILE_PX`` pixels covering the image of ``cam``."""
    return -(-cam.height // TILE_PX), -(-cam.width // TILE_PX)


def body_tile_masks(cam: CameraConfig, center: wp.array, radius: wp.array, ranges: wp.array, out: wp.array) -> wp.array:
    """Per frame and ``TILE_PX``-pixel image tile, the bodies whose bounding sphere can project
    into it: ``out (T, tiles_v, tiles_u) int64`` with bit b set for body b (all bits from body 63 on).

    center (T, B) vec3d m world, radius (T, B) float64 m, ranges (T, B) vec4i scratch, all on one device
    (two launches, no host work). The image of a sphere lies within the projections of its bounding box's
    corners (nearest and farthest depth); a sphere reaching behind the camera covers the whole image.
    """
    tiles_v, tiles_u = tile_grid(cam)
    world_to_cam = np.linalg.inv(pose_to_matrix(cam.cam_to_world()))
    wp.launch(_sphere_tiles_kernel, dim=center.shape, device=center.device,
              inputs=[center, radius, wp.mat44d(*world_to_cam.ravel()), wp.vec4d(cam.fx, cam.fy, cam.cx, cam.cy),
                      wp.vec2i(tiles_u, tiles_v)], outputs=[ranges])
    wp.launch(_tile_mask_kernel, dim=(center.shape[0], tiles_v, tiles_u), device=center.device, inputs=[ranges],
              outputs=[out])
    return out


def pixel_rects(cam: CameraConfig, box_lo: np.ndarray, box_hi: np.ndarray) -> np.ndarray:
    """Pixel rectangles ``(T, 4) int32 [u0, v0, width, height]`` covering each frame's crop box.

    Rays outside the rectangle cannot hit a point inside the box, so they are
    never cast. The image of a box in front of the camera is the convex hull of
    its projected corners; when a corner is behind the camera the whole image
    is used.
    """
    box_lo = np.asarray(box_lo, dtype=np.float64)
    box_hi = np.asarray(box_hi, dtype=np.float64)
    num = box_lo.shape[0]
    full = np.tile(np.array([0, 0, cam.width, cam.height], dtype=np.int32), (num, 1))
    if not (np.all(np.isfinite(box_lo)) and np.all(np.isfinite(box_hi))):
        return full
    bits = np.array([[(c >> j) & 1 for j in range(3)] for c in range(8)], dtype=bool)  # (8, 3)
    corners = np.where(bits[None], box_hi[:, None, :], box_lo[:, None, :])  # (T, 8, 3) world
    world_to_cam = np.linalg.inv(pose_to_matrix(cam.cam_to_world()))
    pc = corners @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = pc[..., 2]
    in_front = np.all(z > 1e-6, axis=1)
    z = np.where(z > 1e-6, z, 1.0)
    u = cam.fx * pc[..., 0] / z + cam.cx
    v = cam.fy * pc[..., 1] / z + cam.cy
    u0 = np.clip(np.floor(u.min(1)), 0, cam.width).astype(np.int64)
    u1 = np.clip(np.ceil(u.max(1)) + 1, 0, cam.width).astype(np.int64)
    v0 = np.clip(np.floor(v.min(1)), 0, cam.height).astype(np.int64)
    v1 = np.clip(np.ceil(v.max(1)) + 1, 0, cam.height).astype(np.int64)
    rects = np.stack([u0, v0, u1 - u0, v1 - v0], axis=1).astype(np.int32)
    return np.where(in_front[:, None], rects, full)


class RayCaster:
    """Casts every camera's rays for batches of frames, of one episode or several laid end to end.

    An engine: made once per scene and cameras, then :meth:`set_frames` per call (poses, crop boxes,
    seeds) and :meth:`cast` per batch of frames, one kernel launch per camera. Its device arrays
    (the per-frame inputs and the rays' outputs) are buffers reused by every call, grown only when
    a call has more frames, or a batch more rays, than any before it; on CUDA the inputs go up from
    pinned host mirrors asynchronously. Given ``body_poses (T, B, 7)`` world and the rest,
    the constructor sets those frames too.
    """

    def __init__(self, scene: SceneMeshes, cams: list[CameraConfig], body_poses: np.ndarray | None = None,
                 box_lo: np.ndarray | None = None, box_hi: np.ndarray | None = None, seed: int | list[int] = 0,
                 episode_lengths: list[int] | None = None, outputs: dict[str, Buffer] | None = None):
        """``outputs``: the rays' buffers (:meth:`output_buffers`) to share with other casters on the device
        that are never used at the same time (a replayer's casters, one per object: the largest arrays)."""
        self.scene = scene
        self.cams = list(cams)
        self.device = scene.device
        self.cam_tf = []
        for cam in self.cams:
            pose = cam.cam_to_world()
            self.cam_tf.append(wp.transform(wp.vec3(*pose[:3]), wp.quat(pose[4], pose[5], pose[6], pose[3])))

        def buffers(*specs):
            return {name: Buffer(dtype, self.device, mirror=True) for name, dtype in specs}

        self.inputs = buffers(("frame_seed", wp.int32), ("episode_frame", wp.int32), ("next_frame", wp.int32),
                              ("pose", wp.float64), ("crop_lo", wp.vec3), ("crop_hi", wp.vec3))
        # made on the device from the poses by _body_frames_kernel
        self.body_frames = {name: Buffer(dtype, self.device) for name, dtype in (
            ("body_pose", wp.transform), ("body_sphere", wp.vec4), ("sphere_center", wp.vec3d),
            ("sphere_radius", wp.float64))}
        self.bound_center = wp.array(scene.bound_center, dtype=wp.vec3d, device=self.device)
        self.bound_radius = wp.array(scene.bound_radius, dtype=wp.float64, device=self.device)
        self.tile_ranges = Buffer(wp.vec4i, self.device)
        self.per_camera = [{"tile_mask": Buffer(wp.int64, self.device), "rect": Buffer(wp.int32, self.device, mirror=True)}
                           for _ in self.cams]
        self.outputs = self.output_buffers(self.device) if outputs is None else outputs
        self.num_frames = 0
        if body_poses is not None:
            self.set_frames(body_poses, box_lo, box_hi, seed, episode_lengths)

    @staticmethod
    def output_buffers(device) -> dict[str, Buffer]:
        """Buffers for the rays of a cast: points, flow, body ids."""
        return {name: Buffer(dtype, device) for name, dtype in (("point", wp.vec3), ("flow", wp.vec3), ("body", wp.int32))}

    @property
    def allocations(self) -> int:
        """Device allocations of the buffers so far (a reused caster makes none)."""
        every = [*self.inputs.values(), *self.body_frames.values(), *self.outputs.values(),
                 *(b for c in self.per_camera for b in c.values())]
        return sum(b.allocations for b in every)

    def set_frames(self, body_poses: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, seed: int | list[int],
                   episode_lengths: list[int] | None = None) -> None:
        """The frames the next casts read: ``body_poses (T, B, 7)`` world, crop boxes ``box_lo, box_hi
        (T, 3) m``. ``episode_lengths``: the frames are these episodes laid end to end (default one),
        ``seed`` one per episode: each episode's depth noise and flow are as if it were cast alone."""
        b = self.inputs
        self.num_frames = body_poses.shape[0]
        lengths = np.asarray([self.num_frames] if episode_lengths is None else episode_lengths, dtype=np.int64)
        seeds = np.atleast_1d(np.asarray(seed, dtype=np.int64))
        if lengths.sum() != self.num_frames or len(seeds) != len(lengths):
            raise ValueError(f"RayCaster: {len(seeds)} seeds and episode lengths {lengths.tolist()} "
                             f"for {self.num_frames} frames")
        first = np.repeat(np.cumsum(lengths) - lengths, lengths)  # (T,) first frame of each frame's episode
        episode_frame = np.arange(self.num_frames) - first
        next_frame = np.arange(1, self.num_frames + 1)
        next_frame[episode_frame == np.repeat(lengths, lengths) - 1] = -1  # flow stops at each episode's end
        self.frame_seed = b["frame_seed"].put(np.repeat(seeds, lengths).astype(np.int32))
        self.episode_frame = b["episode_frame"].put(episode_frame.astype(np.int32))
        self.next_frame = b["next_frame"].put(next_frame.astype(np.int32))
        frames_bodies = body_poses.shape[:2]
        norm2 = np.einsum("...i,...i->...", body_poses[..., 3:7], body_poses[..., 3:7])
        if not np.all(norm2 > 0):  # the kernel normalises each quaternion: none may be zero or non-finite
            frame, body = np.argwhere(~(norm2 > 0))[0]
            raise ValueError(f"body_poses: frame {frame}, body {body}: quaternion {body_poses[frame, body, 3:7].tolist()} "
                             "cannot be normalised")
        frames = {name: buf.view(frames_bodies) for name, buf in self.body_frames.items()}
        wp.launch(_body_frames_kernel, dim=frames_bodies, device=self.device,
                  inputs=[b["pose"].put(np.ascontiguousarray(body_poses, dtype=np.float64)), self.bound_center,
                          self.bound_radius],
                  outputs=[frames["body_pose"], frames["body_sphere"], frames["sphere_center"], frames["sphere_radius"]])
        self.body_pose, self.body_sphere = frames["body_pose"], frames["body_sphere"]
        center, radius = frames["sphere_center"], frames["sphere_radius"]
        ranges = self.tile_ranges.view(frames_bodies)
        self.tile_masks, self.rects, self.frame_rays = [], [], []
        for cam, buf in zip(self.cams, self.per_camera, strict=True):
            mask = buf["tile_mask"].view((self.num_frames, *tile_grid(cam)))
            self.tile_masks.append(body_tile_masks(cam, center, radius, ranges, mask))
            rect = pixel_rects(cam, box_lo, box_hi)
            self.frame_rays.append(rect[:, 2].astype(np.int64) * rect[:, 3])  # (T,) rays of each frame
            self.rects.append(buf["rect"].put(rect))
        self.crop_lo = b["crop_lo"].put(np.clip(box_lo, -1e30, 1e30).astype(np.float32))
        self.crop_hi = b["crop_hi"].put(np.clip(box_hi, -1e30, 1e30).astype(np.float32))

    def cast(self, frame0: int, num: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rays of frames ``frame0 : frame0 + num`` of all cameras.

        Returns torch views on the scene's device: ``point (num, R, 3) m world``,
        ``flow (num, R, 3) m`` and ``body (num, R) int32`` (-1: no point). They are this caster's
        buffers: the next cast overwrites them.
        """
        if self.device.is_cuda:  # torch may still read the previous cast's outputs on its own stream
            torch.cuda.current_stream(wp.device_to_torch(self.device)).synchronize()
        # each camera's rays: as many as its largest crop rectangle among these frames (a batch of many
        # episodes is not sized by its largest frame)
        rays = [int(r[frame0:frame0 + num].max()) for r in self.frame_rays]
        total = max(sum(rays), 1)
        point = self.outputs["point"].view((num, total))
        flow = self.outputs["flow"].view((num, total))
        body = self.outputs["body"].view((num, total))
        body.fill_(NO_HIT)
        offset = 0
        for c, cam in enumerate(self.cams):
            if rays[c] == 0:
                continue
            wp.launch(
                _cast_rays_kernel,
                dim=(num, rays[c]),
                inputs=[
                    self.scene.mesh_ids, self.body_pose, self.body_sphere, self.tile_masks[c], self.cam_tf[c],
                    wp.vec4(cam.fx, cam.fy, cam.cx, cam.cy), wp.vec2(cam.near, cam.far),
                    float(cam.depth_noise_std), 1000 * c, wp.vec2i(cam.width, cam.height),
                    self.frame_seed, self.episode_frame, self.next_frame,
                    self.rects[c], self.crop_lo, self.crop_hi, frame0, offset,
                ],
                outputs=[point, flow, body],
                device=self.device,
            )
            offset += rays[c]
        wp.synchronize_device(self.device)
        return wp.to_torch(point), wp.to_torch(flow), wp.to_torch(body)
