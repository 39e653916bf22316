"""Farthest-point sampling batched over frames: a Warp kernel (CPU) and a torch loop (GPU)."""

from __future__ import annotations

import torch
import warp as wp


@wp.kernel
def _fps_kernel(
    points: wp.array2d(dtype=wp.vec3),
    count_in: wp.array(dtype=wp.int32),
    start_in: wp.array(dtype=wp.int32),
    num_samples: int,
    min_d2: wp.array2d(dtype=wp.float32),
    idx_out: wp.array2d(dtype=wp.int32),
):
    # One thread per frame, one fused pass over the candidates per pick.
    f = wp.tid()
    n = count_in[f]
    if n == 0:
        for j in range(num_samples):
            idx_out[f, j] = 0
        return
    for i in range(n):
        min_d2[f, i] = 3.0e38
    cur = start_in[f]
    k = wp.min(num_samples, n)
    for j in range(k):
        idx_out[f, j] = cur
        p = points[f, cur]
        best = float(-1.0)
        best_i = int(0)
        for i in range(n):
            m = wp.min(min_d2[f, i], wp.length_sq(points[f, i] - p))
            min_d2[f, i] = m
            if m > best:
                best = m
                best_i = i
        cur = best_i
    for j in range(k, num_samples):
        idx_out[f, j] = idx_out[f, j % n]


def _fps_warp(points: torch.Tensor, num_samples: int, count: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    device = wp.device_from_torch(points.device)
    if points.is_cuda:  # the inputs come from torch's stream, the kernel runs on Warp's
        torch.cuda.current_stream(points.device).synchronize()
    pts = wp.from_torch(points.detach().to(torch.float32).contiguous(), dtype=wp.vec3)
    num_frames, num_cand = points.shape[:2]
    min_d2 = wp.empty((num_frames, max(num_cand, 1)), dtype=wp.float32, device=device)
    idx = wp.empty((num_frames, num_samples), dtype=wp.int32, device=device)
    wp.launch(
        _fps_kernel, dim=num_frames,
        inputs=[pts, wp.from_torch(count.to(torch.int32).contiguous()),
                wp.from_torch(start.to(torch.int32).contiguous()), num_samples, min_d2],
        outputs=[idx], device=device,
    )
    wp.synchronize_device(device)
    return wp.to_torch(idx).long()


def _fps_torch(points: torch.Tensor, num_samples: int, count: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    num_frames, num_cand = points.shape[:2]
    device = points.device
    idx = torch.zeros(num_frames, num_samples, dtype=torch.long, device=device)
    # Coordinates first (3, T, M): the per-pick distance update then streams
    # three contiguous planes, about 20x faster than reducing over a last axis of 3.
    # Slots past a frame's count get -1 so they never win the argmax; valid ones start at +inf.
    valid = torch.arange(num_cand, device=device)[None, :] < count[:, None]
    # Those slots may hold garbage (torch.minimum propagates NaN, which then wins every argmax).
    coords = torch.where(valid[..., None], points, 0.0).permute(2, 0, 1).contiguous()
    diff = torch.empty_like(coords)
    min_d2 = torch.where(valid, torch.inf, -1.0).to(points.dtype)
    rows = torch.arange(num_frames, device=device)
    cur = start.to(torch.long)
    for j in range(min(num_samples, num_cand)):
        idx[:, j] = cur
        torch.sub(coords, coords[:, rows, cur][..., None], out=diff)
        torch.minimum(min_d2, diff.square_().sum(0), out=min_d2)
        cur = torch.argmax(min_d2, dim=1)
    cols = torch.arange(num_samples, device=device)[None, :]
    n = count.clamp(min=1)[:, None]
    return torch.gather(idx, 1, torch.where(cols < n, cols, cols % n))


def farthest_point_sample(points: torch.Tensor, num_samples: int, count: torch.Tensor | None = None,
                          start: torch.Tensor | None = None, method: str = "auto") -> torch.Tensor:
    """Farthest-point sampling batched over frames.

    points: (T, M, 3); count: (T,) number of valid candidates, which are the
    first ``count[t]`` of frame t (default all M); start: (T,) index of the
    first pick (default 0). Returns ``idx (T, num_samples) int64``. The first
    ``min(count, num_samples)`` picks are distinct; a frame with fewer valid
    points than ``num_samples`` is padded by cycling through its picks
    (pick j = pick j mod count). A frame without any valid point returns 0s.

    method: ``"warp"`` (a fused Warp kernel, one thread per frame: best on CPU),
    ``"torch"`` (vectorised over frames and points, one step per pick: best on
    GPU) or ``"auto"`` (warp on CPU, torch on CUDA). Both pick the first of
    equal distances, so they agree.
    """
    num_frames, num_cand = points.shape[:2]
    if count is None:
        count = torch.full((num_frames,), num_cand, dtype=torch.long, device=points.device)
    if start is None:
        start = torch.zeros(num_frames, dtype=torch.long, device=points.device)
    if num_cand == 0:
        return torch.zeros(num_frames, num_samples, dtype=torch.long, device=points.device)
    if method == "auto":
        method = "warp" if points.device.type == "cpu" else "torch"
    if method == "warp":
        return _fps_warp(points, num_samples, count, start)
    if method == "torch":
        return _fps_torch(points, num_samples, count, start)
    raise ValueError(f"farthest_point_sample: method must be 'auto', 'warp' or 'torch', got {method!r}")
