"""The point-cloud stage: ray cast, crop, farthest-point sample, flow and goal cloud."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from fbi_data.vision.config import CameraConfig, VisionConfig
from fbi_data.vision.fps import FarthestPointSampler, farthest_point_sample
from fbi_data.vision.goal import goal_point_clouds
from fbi_data.vision.raycast import RayCaster
from fbi_data.vision.scene import SceneMeshes


@dataclass
class PointCloudFrames:
    """Per-frame partial point clouds of one episode (host numpy arrays).

    points: (T, Np, 3) float32 m world, seen by the cameras, cropped, FPS-sampled.
    segment: (T, Np) int16, segment id of the body each point lies on.
    flow: (T, Np, 3) float32 m, motion of each point from frame i to i + 1 (last frame 0).
    goal_points: (T, Ng, 3) float32 m world, object surface at the goal pose (0 without goal).
    num_visible: (T,) int32, visible points inside the crop box before sampling;
        rows with fewer than Np repeat points, rows with 0 are all zeros.
    """

    points: np.ndarray
    segment: np.ndarray
    flow: np.ndarray
    goal_points: np.ndarray
    num_visible: np.ndarray


def _host(x) -> np.ndarray | None:
    """Host float64 copy of an array-like or torch tensor (the kinematics may run on a GPU)."""
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def crop_boxes(num_frames: int, cfg: VisionConfig, crop_points: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """World AABB crop boxes ``(lo, hi)``, each ``(T, 3) m``.

    Around ``crop_points (T, K, 3)`` plus ``cfg.crop_margin`` when given, else the
    fixed ``cfg.crop_box_*``, else unbounded (no crop). ``crop_points`` may be a torch tensor on any
    device: the boxes are reduced there and only they come to the host.
    """
    if crop_points is not None:
        if not isinstance(crop_points, torch.Tensor):
            crop_points = np.asarray(crop_points, dtype=np.float64)
        if crop_points.ndim != 3 or crop_points.shape[0] != num_frames or crop_points.shape[2] != 3:
            raise ValueError(f"crop_points: shape {tuple(crop_points.shape)}, expected ({num_frames}, K, 3)")
        if isinstance(crop_points, torch.Tensor):
            points = crop_points.detach().to(torch.float64)
            lo, hi = torch.stack([points.amin(1), points.amax(1)]).cpu().numpy()
        else:
            lo, hi = crop_points.min(1), crop_points.max(1)
        return lo - cfg.crop_margin, hi + cfg.crop_margin
    if cfg.crop_box_center is not None:
        half = 0.5 * np.asarray(cfg.crop_box_size, dtype=np.float64)
        center = np.asarray(cfg.crop_box_center, dtype=np.float64)
        return np.tile(center - half, (num_frames, 1)), np.tile(center + half, (num_frames, 1))
    return np.full((num_frames, 3), -np.inf), np.full((num_frames, 3), np.inf)


class PointCloudRenderer:
    """The point-cloud stage as an engine: one :class:`RayCaster` and one :class:`FarthestPointSampler`
    for a scene and its cameras, made once and reused by every :meth:`render` (their device buffers
    grow only for a larger call). On CUDA each batch's picks are copied into pinned host arrays
    asynchronously, with one wait per call; on the CPU they are written into plain arrays."""

    def __init__(self, scene: SceneMeshes, cams: list[CameraConfig] | None = None,
                 sampler: FarthestPointSampler | None = None, ray_outputs: dict | None = None):
        """``sampler``, ``ray_outputs`` (:meth:`RayCaster.output_buffers`): shared with the other renderers
        of a replayer (one per object, used one at a time): the largest buffers then exist once."""
        self.scene = scene
        self.cams = list(cams) if cams is not None else [CameraConfig()]
        if not self.cams:
            raise ValueError("render_point_clouds: cams is empty")
        self.caster = RayCaster(scene, self.cams, outputs=ray_outputs)
        self.sampler = FarthestPointSampler(scene.device) if sampler is None else sampler
        self.tdev = wp.device_to_torch(scene.device)
        self.seg_lut = torch.as_tensor(scene.segment_ids, device=self.tdev)

    def _host_out(self, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        """A fresh host array the caller keeps: pinned on CUDA (the device copies into it asynchronously;
        torch's caching host allocator makes it cheap), zeros on the CPU."""
        if self.scene.device.is_cuda:
            return torch.empty(shape, dtype=dtype, pin_memory=True)
        return torch.zeros(shape, dtype=dtype)

    def render(self, body_poses: np.ndarray, cfg: VisionConfig | None = None, goal_pose: np.ndarray | None = None,
               object_mesh: tuple[np.ndarray, np.ndarray] | None = None, crop_points: np.ndarray | None = None,
               episode_lengths: list[int] | None = None, episode_seeds: list[int] | None = None) -> PointCloudFrames:
        """:func:`render_point_clouds` with this renderer's scene, cameras and buffers."""
        cfg = cfg or VisionConfig()
        scene, tdev = self.scene, self.tdev
        body_poses = _host(body_poses)
        if body_poses.ndim != 3 or body_poses.shape[1:] != (scene.num_bodies, 7):
            raise ValueError(f"body_poses: shape {body_poses.shape}, expected (T, {scene.num_bodies}, 7)")
        num_frames = body_poses.shape[0]
        lengths = [num_frames] if episode_lengths is None else [int(n) for n in episode_lengths]
        seeds = [cfg.seed] if episode_seeds is None else [int(x) for x in episode_seeds]
        if len(seeds) != len(lengths) or sum(lengths) != num_frames or min(lengths) < 1:
            raise ValueError(f"render_point_clouds: episode_lengths {lengths} (>= 1 each, summing to T = {num_frames}) "
                             f"and {len(seeds)} episode_seeds")
        if len(lengths) > 1 and cfg.max_candidates is not None:
            raise ValueError("render_point_clouds: several episodes per call need max_candidates None")
        box_lo, box_hi = crop_boxes(num_frames, cfg, crop_points)
        caster = self.caster
        caster.set_frames(body_poses, box_lo, box_hi, seeds, lengths)
        start_u = torch.as_tensor(np.concatenate([np.random.default_rng(seed).random(n)
                                                  for seed, n in zip(seeds, lengths, strict=True)]), device=tdev)
        gen = torch.Generator().manual_seed(cfg.seed)  # host generator: the same draws on every device

        n_p = cfg.num_points
        points = self._host_out((num_frames, n_p, 3), torch.float32)
        flow = self._host_out((num_frames, n_p, 3), torch.float32)
        segment = self._host_out((num_frames, n_p), torch.int16)
        num_visible = self._host_out((num_frames,), torch.int32)
        async_copy = scene.device.is_cuda
        per_batch = cfg.frames_per_batch or (256 if scene.device.is_cuda else 32)
        for frame0 in range(0, num_frames, per_batch):
            num = min(per_batch, num_frames - frame0)
            ray_point, ray_flow, ray_body = caster.cast(frame0, num)
            # Pack each frame's hits to the front (stable: ray order kept) and drop the rest.
            valid = ray_body >= 0
            count = visible = valid.sum(1)
            width = int(count.max())
            order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)[:, :width]
            if cfg.max_candidates is not None and width > cfg.max_candidates:
                # Seeded random subset of each frame's hits, kept in ray order.
                keys = torch.rand(num, width, generator=gen).to(tdev)
                keys[torch.arange(width, device=tdev)[None, :] >= count[:, None]] = 2.0
                keep = torch.sort(torch.argsort(keys, dim=1)[:, : cfg.max_candidates], dim=1).values
                order = torch.gather(order, 1, keep)
                count = count.clamp(max=cfg.max_candidates)
                width = cfg.max_candidates
            cand = torch.gather(ray_point, 1, order[..., None].expand(-1, -1, 3))
            start = (start_u[frame0:frame0 + num] * count).long().clamp(max=max(width - 1, 0))
            pick = farthest_point_sample(cand, n_p, count, start, method=cfg.fps_method, sampler=self.sampler)
            ray_idx = torch.gather(order, 1, pick) if width else torch.zeros_like(pick)
            has = (count > 0)[:, None]
            sl = slice(frame0, frame0 + num)
            gather3 = ray_idx[..., None].expand(-1, -1, 3)
            body = torch.gather(ray_body, 1, ray_idx).long().clamp(min=0)
            points[sl].copy_(torch.where(has[..., None], torch.gather(ray_point, 1, gather3), 0.0), non_blocking=async_copy)
            flow[sl].copy_(torch.where(has[..., None], torch.gather(ray_flow, 1, gather3), 0.0), non_blocking=async_copy)
            segment[sl].copy_(torch.where(has, self.seg_lut[body], 0), non_blocking=async_copy)
            num_visible[sl].copy_(visible, non_blocking=async_copy)
        if async_copy:
            torch.cuda.current_stream(tdev).synchronize()  # the copies into the pinned arrays are done

        goal_poses = goal_pose if len(lengths) > 1 else [goal_pose]
        if len(goal_poses) != len(lengths):
            raise ValueError(f"render_point_clouds: {len(goal_poses)} goal poses for {len(lengths)} episodes")
        goal = _goal_clouds(scene, cfg, [_host(g) for g in goal_poses], object_mesh, lengths, seeds)
        return PointCloudFrames(points.numpy(), segment.numpy(), flow.numpy(), goal, num_visible.numpy())


def render_point_clouds(body_poses: np.ndarray, scene: SceneMeshes, cams: list[CameraConfig] | None = None,
                        cfg: VisionConfig | None = None, goal_pose: np.ndarray | None = None,
                        object_mesh: tuple[np.ndarray, np.ndarray] | None = None,
                        crop_points: np.ndarray | None = None, device=None,
                        episode_lengths: list[int] | None = None,
                        episode_seeds: list[int] | None = None) -> PointCloudFrames:
    """Partial point clouds with ground-truth flow for one episode, or several laid end to end (a
    :class:`PointCloudRenderer` made for this call; keep one renderer to call it again on the scene).

    body_poses: (T, B, 7) world poses of the scene's B bodies (numpy or torch; same order as
        ``SceneMeshes.build``). cams: cameras whose clouds are fused (default one
        ``CameraConfig()``). goal_pose: (7,) or (T, 7) or None; with several episodes a list of
        those, one per episode. object_mesh: (vertices, faces) sampled for the goal cloud, default
        the scene's segment-0 body. crop_points: (T, K, 3) hand points to crop around.
    episode_lengths, episode_seeds: the T frames are these episodes (default one, seeded by
        ``cfg.seed``); each one's clouds are exactly those of a call for it alone with its seed
        (flow stops at its last frame), so episodes can share the launches. Not with
        ``cfg.max_candidates``, whose subsets draw from one generator per call.
    Deterministic for ``cfg.seed``: FPS starts at a seeded random visible point.
    """
    if device is not None and wp.get_device(device) != scene.device:
        raise ValueError(f"render_point_clouds: device {device} differs from the scene's device {scene.device}")
    return PointCloudRenderer(scene, cams).render(body_poses, cfg, goal_pose, object_mesh, crop_points,
                                                  episode_lengths, episode_seeds)


def _goal_clouds(scene: SceneMeshes, cfg: VisionConfig, goal_poses: list, object_mesh, lengths: list[int],
                 seeds: list[int]) -> np.ndarray:
    """The episodes' goal clouds (T, Ng, 3) m, laid end to end: zeros for an episode without a goal."""
    if object_mesh is None and any(g is not None for g in goal_poses):
        objects = np.flatnonzero(scene.segment_ids == 0)
        if len(objects) == 0:
            raise ValueError("render_point_clouds: goal_pose given but no object_mesh and no segment-0 body")
        object_mesh = (scene.vertices[objects[0]], scene.faces[objects[0]])
    vertices, faces = object_mesh if object_mesh is not None else (None, None)
    return goal_point_clouds(vertices, faces, goal_poses, lengths, cfg.goal_points, seeds)
