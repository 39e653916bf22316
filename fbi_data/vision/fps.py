"""Farthest-point sampling batched over frames: two Warp kernels and a torch loop.

All are exact FPS and give the same picks. The grid kernel (one thread per frame, best on the
CPU) sorts each frame's candidates into a coarse grid and skips, for each pick, every cell that
lies farther from it than the cell's current farthest distance (no point there can get closer),
a few times fewer distance updates than the plain loop once the picks have spread out. The block
kernel (one thread block per frame, for CUDA) splits each frame's candidates over the block's
threads and finds each pick with two block reductions, one launch for all picks; the torch loop
launches a few kernels per pick."""

from __future__ import annotations

import torch
import warp as wp

from fbi_data.vision.config import FPS_METHODS
from fbi_data.warp_buffers import Buffer

wp.set_module_options({"enable_backward": False})  # no gradient flows through these kernels: forward code only


#: target candidates per grid cell of the Warp FPS (cells per axis = round((n / this) ** (1/3)))
POINTS_PER_CELL = 48
#: m subtracted from a cell's box distance before it is used to skip the cell, far above the
#: float32 round-off of world coordinates, so a skip never hides an update
SKIP_MARGIN = 1.0e-6


@wp.kernel
def _fps_grid_kernel(
    points: wp.array2d(dtype=wp.vec3),
    original: wp.array2d(dtype=wp.int32),
    count_in: wp.array(dtype=wp.int32),
    start_in: wp.array(dtype=wp.int32),
    cell_start: wp.array2d(dtype=wp.int32),
    cell_lo: wp.array2d(dtype=wp.vec3),
    cell_hi: wp.array2d(dtype=wp.vec3),
    num_samples: int,
    min_d2: wp.array2d(dtype=wp.float32),
    cell_list: wp.array2d(dtype=wp.int32),
    cell_max: wp.array2d(dtype=wp.float32),
    cell_arg: wp.array2d(dtype=wp.int32),
    idx_out: wp.array2d(dtype=wp.int32),
):
    # One thread per frame. Candidates are sorted by grid cell (ties in original order); each cell
    # keeps the max of its points' distances to the picks. A pick only updates the cells whose box
    # lies nearer than that max: farther cells cannot change, which is what makes it exact.
    f = wp.tid()
    n = count_in[f]
    if n == 0:
        for j in range(num_samples):
            idx_out[f, j] = 0
        return
    for i in range(n):
        min_d2[f, i] = 3.0e38
    # the non-empty cells, in cell order (depth clouds are surfaces: most cells of the grid are empty)
    num_cells = int(0)  # noqa: UP018, RUF046 (a dynamic Warp variable)
    for c in range(cell_list.shape[1]):
        if cell_start[f, c + 1] > cell_start[f, c]:
            cell_list[f, num_cells] = c
            cell_max[f, num_cells] = 3.0e38
            cell_arg[f, num_cells] = cell_start[f, c]
            num_cells += 1
    cur = start_in[f]
    k = wp.min(num_samples, n)
    for j in range(k):
        idx_out[f, j] = original[f, cur]
        p = points[f, cur]
        for q in range(num_cells):
            c = cell_list[f, q]
            gap = wp.max(wp.max(cell_lo[f, c] - p, p - cell_hi[f, c]), wp.vec3(0.0))
            reach = wp.length(gap) - SKIP_MARGIN
            if reach > 0.0 and reach * reach >= cell_max[f, q]:
                continue
            best = float(-1.0)
            best_i = int(0)  # noqa: UP018, RUF046
            for i in range(cell_start[f, c], cell_start[f, c + 1]):
                m = wp.min(min_d2[f, i], wp.length_sq(points[f, i] - p))
                min_d2[f, i] = m
                if m > best:
                    best = m
                    best_i = i
            cell_max[f, q] = best
            cell_arg[f, q] = best_i
        # the farthest point overall; equal distances go to the first in the original order
        best = float(-1.0)
        best_o = int(2147483647)  # noqa: UP018, RUF046
        for q in range(num_cells):
            o = original[f, cell_arg[f, q]]
            if cell_max[f, q] > best or (cell_max[f, q] == best and o < best_o):
                best = cell_max[f, q]
                best_o = o
                cur = cell_arg[f, q]
    for j in range(k, num_samples):
        idx_out[f, j] = idx_out[f, j % n]


#: threads per frame of the block kernel
BLOCK_DIM = 256
#: int32 above every candidate index: the lanes without the maximum propose it
_NO_INDEX = wp.constant(2147483647)


@wp.kernel
def _fps_block_kernel(
    points: wp.array2d(dtype=wp.vec3),
    count_in: wp.array(dtype=wp.int32),
    start_in: wp.array(dtype=wp.int32),
    num_samples: int,
    min_d2: wp.array2d(dtype=wp.float32),
    idx_out: wp.array2d(dtype=wp.int32),
):
    # One block per frame; lane l owns candidates l, l + B, l + 2B, ... (coalesced reads). Each pick
    # is the first candidate, in index order, of those at the largest distance: the block's max,
    # then the smallest index among the lanes holding it (each lane keeps its own first).
    f, lane = wp.tid()
    n = count_in[f]
    stride = wp.block_dim()
    if n == 0:
        if lane == 0:
            for j in range(num_samples):
                idx_out[f, j] = 0
        return
    for i in range(lane, n, stride):
        min_d2[f, i] = 3.0e38
    cur = start_in[f]
    k = wp.min(num_samples, n)
    for j in range(k):
        if lane == 0:
            idx_out[f, j] = cur
        p = points[f, cur]
        best = float(-1.0)  # noqa: UP018 (a dynamic Warp variable)
        best_i = int(_NO_INDEX)
        for i in range(lane, n, stride):
            m = wp.min(min_d2[f, i], wp.length_sq(points[f, i] - p))
            min_d2[f, i] = m
            if m > best:
                best = m
                best_i = i
        top = wp.tile_max(wp.tile(best))[0]
        proposal = int(_NO_INDEX)
        if best == top:
            proposal = best_i
        cur = wp.tile_min(wp.tile(proposal))[0]
    if lane == 0:  # lane 0 wrote every pick: it alone pads, reading its own writes
        for j in range(k, num_samples):
            idx_out[f, j] = idx_out[f, j % n]


def _warp_device(points: torch.Tensor) -> wp.Device:
    """The Warp device of ``points``, once torch's pending work on them is done."""
    if points.is_cuda:  # the inputs come from torch's stream, the kernels run on Warp's
        torch.cuda.current_stream(points.device).synchronize()
    return wp.device_from_torch(points.device)


def _as_warp(t: torch.Tensor, dtype) -> wp.array:
    """A Warp view of a (made contiguous) torch tensor."""
    return wp.from_torch(t.contiguous(), dtype=dtype)


class FarthestPointSampler:
    """:func:`farthest_point_sample` with its Warp scratch and pick arrays kept between calls: buffers
    grown only when a call has more frames, candidates or samples than any before it (a replay keeps
    one sampler per scene, so a batch of episodes allocates nothing once the largest one has run)."""

    def __init__(self, device: wp.Device | str):
        self.device = wp.get_device(device)
        self.buffers = {name: Buffer(dtype, self.device) for name, dtype in (
            ("min_d2", wp.float32), ("cell_list", wp.int32), ("cell_max", wp.float32), ("cell_arg", wp.int32),
            ("idx", wp.int32))}

    @property
    def allocations(self) -> int:
        return sum(b.allocations for b in self.buffers.values())

    def __call__(self, points: torch.Tensor, num_samples: int, count: torch.Tensor | None = None,
                 start: torch.Tensor | None = None, method: str = "auto") -> torch.Tensor:
        return farthest_point_sample(points, num_samples, count, start, method, sampler=self)


def _fps_block(points: torch.Tensor, num_samples: int, count: torch.Tensor, start: torch.Tensor,
               buffers: dict[str, Buffer]) -> torch.Tensor:
    device = _warp_device(points)
    num_frames, num_cand = points.shape[:2]
    min_d2 = buffers["min_d2"].view((num_frames, num_cand))
    idx = buffers["idx"].view((num_frames, num_samples))
    wp.launch_tiled(
        _fps_block_kernel, dim=[num_frames],
        inputs=[_as_warp(points.detach().to(torch.float32), wp.vec3), _as_warp(count.to(torch.int32), wp.int32),
                _as_warp(start.to(torch.int32), wp.int32), num_samples, min_d2],
        outputs=[idx], block_dim=BLOCK_DIM, device=device,
    )
    wp.synchronize_device(device)
    return wp.to_torch(idx).long()


def _fps_warp(points: torch.Tensor, num_samples: int, count: torch.Tensor, start: torch.Tensor,
              buffers: dict[str, Buffer]) -> torch.Tensor:
    device = _warp_device(points)
    points = points.detach().to(torch.float32)
    num_frames, num_cand = points.shape[:2]
    # a grid over each frame's valid points; cells per axis from the largest count
    per_axis = int(min(16, max(1, round((int(count.max()) / POINTS_PER_CELL) ** (1 / 3)))))
    num_cells = per_axis**3
    valid = torch.arange(num_cand, device=points.device)[None, :] < count[:, None]
    lo = torch.where(valid[..., None], points, torch.inf).amin(1, keepdim=True)
    hi = torch.where(valid[..., None], points, -torch.inf).amax(1, keepdim=True)
    ijk = ((points - lo) / (hi - lo).clamp(min=1e-9) * per_axis).long().clamp(0, per_axis - 1)
    cell = torch.where(valid, (ijk[..., 0] * per_axis + ijk[..., 1]) * per_axis + ijk[..., 2], num_cells)
    order = torch.argsort(cell, dim=1, stable=True)  # sorted position -> original index
    cell_sorted = torch.gather(cell, 1, order)
    sorted_pts = torch.gather(points, 1, order[..., None].expand(-1, -1, 3)).contiguous()
    sizes = torch.zeros(num_frames, num_cells + 1, dtype=torch.long, device=points.device).scatter_add_(
        1, cell_sorted, torch.ones_like(cell_sorted))
    cell_start = torch.cat([torch.zeros_like(sizes[:, :1]), sizes.cumsum(1)], 1)[:, : num_cells + 1]
    index3 = cell_sorted[..., None].expand(-1, -1, 3)
    cell_lo = torch.full((num_frames, num_cells + 1, 3), torch.inf, device=points.device).scatter_reduce(
        1, index3, sorted_pts, "amin", include_self=True)[:, :num_cells]
    cell_hi = torch.full((num_frames, num_cells + 1, 3), -torch.inf, device=points.device).scatter_reduce(
        1, index3, sorted_pts, "amax", include_self=True)[:, :num_cells]
    start_pos = torch.argsort(order, dim=1).gather(1, start[:, None].long()).squeeze(1)

    min_d2 = buffers["min_d2"].view((num_frames, max(num_cand, 1)))
    cell_list = buffers["cell_list"].view((num_frames, num_cells))
    cell_max = buffers["cell_max"].view((num_frames, num_cells))
    cell_arg = buffers["cell_arg"].view((num_frames, num_cells))
    idx = buffers["idx"].view((num_frames, num_samples))
    wp.launch(
        _fps_grid_kernel, dim=num_frames,
        inputs=[_as_warp(sorted_pts, wp.vec3), _as_warp(order.to(torch.int32), wp.int32),
                _as_warp(count.to(torch.int32), wp.int32), _as_warp(start_pos.to(torch.int32), wp.int32),
                _as_warp(cell_start.to(torch.int32), wp.int32), _as_warp(cell_lo, wp.vec3), _as_warp(cell_hi, wp.vec3),
                num_samples, min_d2, cell_list, cell_max, cell_arg],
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
                          start: torch.Tensor | None = None, method: str = "auto",
                          sampler: FarthestPointSampler | None = None) -> torch.Tensor:
    """Farthest-point sampling batched over frames.

    points: (T, M, 3); count: (T,) number of valid candidates, which are the
    first ``count[t]`` of frame t (default all M); start: (T,) index of the
    first pick (default 0). Returns ``idx (T, num_samples) int64``. The first
    ``min(count, num_samples)`` picks are distinct; a frame with fewer valid
    points than ``num_samples`` is padded by cycling through its picks
    (pick j = pick j mod count). A frame without any valid point returns 0s.

    method: ``"warp"`` (the grid kernel, one thread per frame: best on CPU),
    ``"block"`` (one thread block per frame: for CUDA; on the CPU its lanes run one
    after another unless ``wp.config.enable_cpu_blocks``), ``"torch"`` (vectorised over
    frames and points, a few launches per pick) or ``"auto"`` (warp on CPU, block on
    CUDA, 1.9x torch end to end in replay on an H100). All pick the first of equal distances,
    so they agree. ``sampler``: the :class:`FarthestPointSampler` whose buffers the Warp methods use
    (default a new one); the picks are the same.
    """
    num_frames, num_cand = points.shape[:2]
    if count is None:
        count = torch.full((num_frames,), num_cand, dtype=torch.long, device=points.device)
    if start is None:
        start = torch.zeros(num_frames, dtype=torch.long, device=points.device)
    if num_cand == 0:
        return torch.zeros(num_frames, num_samples, dtype=torch.long, device=points.device)
    if method == "auto":
        method = "warp" if points.device.type == "cpu" else "block"
    if method == "torch":
        return _fps_torch(points, num_samples, count, start)
    if method not in ("warp", "block"):
        raise ValueError(f"farthest_point_sample: method must be one of {FPS_METHODS}, got {method!r}")
    if sampler is None:
        sampler = FarthestPointSampler(wp.device_from_torch(points.device))
    elif sampler.device != wp.device_from_torch(points.device):
        raise ValueError(f"farthest_point_sample: the sampler is on {sampler.device}, the points on {points.device}")
    return (_fps_warp if method == "warp" else _fps_block)(points, num_samples, count, start, sampler.buffers)
