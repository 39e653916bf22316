"""Rigid motion of one body's points: a weighted Gauss-Newton fit and ICP, as Warp kernels.

Flow2Tactile's ``rigid_object_flow`` runs these once per frame. At batch 1 on a GPU their
cost is kernel launches, not arithmetic: written in torch, each ICP step was about 75 small
kernels (the 3 x 3 algebra), 1,500 for 20 steps. Here a step is three launches: nearest
object point and moment terms per point (Warp), their sum over the points (torch), and the
Gauss-Newton update per batch element (Warp). Warp launches on torch's current stream, so a
torch CUDA graph captures them with the rest of the model (Warp's documented interop).

No gradient flows through these fits: they read detached flows and probabilities. Each
point's moment terms are taken about a weighted centroid of the body's points (``origin``),
so the float32 second moments keep the body's few-centimetre scale rather than the scene's.
"""

from __future__ import annotations

import torch
import warp as wp

wp.set_module_options({"enable_backward": False})  # no gradient flows here: compile forward code only

#: per point: weight w, w x (3), w y (3), w x x^T (9), w x y^T (9) for the pair (x, y)
N_MOMENTS = 25
#: an ICP target of object probability w1 is penalised by (1 - w1) * PENALTY * trim (other bodies are far)
PENALTY = 4.0
#: damping of the Gauss-Newton system relative to its trace: a step stays finite for points on a line
DAMPING = 1e-4


@wp.func
def _rotation(omega: wp.vec3) -> wp.mat33:
    """Rodrigues: the rotation by the rotation vector ``omega`` (rad)."""
    theta = wp.length(omega)
    if theta < 1.0e-12:
        return wp.identity(n=3, dtype=float)
    k = wp.skew(omega / theta)
    return wp.identity(n=3, dtype=float) + wp.sin(theta) * k + (1.0 - wp.cos(theta)) * (k @ k)


@wp.func
def _write_moments(mom: wp.array3d(dtype=float), b: int, i: int, w: float, x: wp.vec3, y: wp.vec3):
    mom[b, i, 0] = w
    for r in range(3):
        mom[b, i, 1 + r] = w * x[r]
        mom[b, i, 4 + r] = w * y[r]
        for c in range(3):
            mom[b, i, 7 + 3 * r + c] = w * x[r] * x[c]
            mom[b, i, 16 + 3 * r + c] = w * x[r] * y[c]


@wp.func
def _write_match(mom: wp.array3d(dtype=float), b: int, i: int, x: wp.vec3, best: float, best_j: int, trim: float,
                 p1: wp.array2d(dtype=wp.vec3), w0: wp.array2d(dtype=float), w1: wp.array2d(dtype=float),
                 origin: wp.array(dtype=wp.vec3)):
    """The moments of point i's match ``best_j`` at penalised distance ``best`` (none past ``trim``: weight 0)."""
    w = float(0.0)
    y = x
    if best_j >= 0 and best < trim:
        w = w0[b, i] * w1[b, best_j]
        y = p1[b, best_j]
    _write_moments(mom, b, i, w, x - origin[b], y - origin[b])


@wp.kernel
def pair_moments(a: wp.array2d(dtype=wp.vec3), target: wp.array2d(dtype=wp.vec3), w: wp.array2d(dtype=float),
                 rot: wp.array(dtype=wp.mat33), t: wp.array(dtype=wp.vec3), origin: wp.array(dtype=wp.vec3),
                 mom: wp.array3d(dtype=float)):
    """Moment terms of the given pairs (R a + t, target), about ``origin``; thread (batch, point)."""
    b, i = wp.tid()
    x = rot[b] @ a[b, i] + t[b]
    _write_moments(mom, b, i, w[b, i], x - origin[b], target[b, i] - origin[b])


@wp.kernel
def match_moments(a: wp.array2d(dtype=wp.vec3), p1: wp.array2d(dtype=wp.vec3), w0: wp.array2d(dtype=float),
                  w1: wp.array2d(dtype=float), candidates: wp.array2d(dtype=wp.int32), n_candidates: wp.array(dtype=wp.int32),
                  rot: wp.array(dtype=wp.mat33), t: wp.array(dtype=wp.vec3),
                  origin: wp.array(dtype=wp.vec3), trim: float, mom: wp.array3d(dtype=float)):
    """One ICP matching: the moved point R a + t pairs with its nearest point of ``p1`` (distance
    plus the other-body penalty); a pair further than ``trim`` gets weight 0, else w0 * w1. Only the
    first ``n_candidates[b]`` indices of ``candidates[b]`` (ascending) are searched: a superset of the
    points whose penalty alone stays below ``trim`` (see ``_candidates``), so the match is that of a
    search over all of ``p1``. Thread (batch, point of ``a``)."""
    b, i = wp.tid()
    x = rot[b] @ a[b, i] + t[b]
    best = float(1.0e30)
    best_j = int(-1)
    for c in range(n_candidates[b]):
        j = candidates[b, c]
        pen = (1.0 - w1[b, j]) * PENALTY
        if pen >= 1.0:  # penalised past trim on its own: never a kept pair, whatever the others are
            continue
        d = wp.length(x - p1[b, j]) + pen * trim
        if d < best:
            best = d
            best_j = j
    _write_match(mom, b, i, x, best, best_j, trim, p1, w0, w1, origin)


@wp.kernel
def match_moments_grid(a: wp.array2d(dtype=wp.vec3), p1: wp.array2d(dtype=wp.vec3), w0: wp.array2d(dtype=float),
                       w1: wp.array2d(dtype=float), grid: wp.uint64, rot: wp.array(dtype=wp.mat33),
                       t: wp.array(dtype=wp.vec3), origin: wp.array(dtype=wp.vec3), trim: float,
                       mom: wp.array3d(dtype=float)):
    """``match_moments`` with the candidates of batch element b looked up in a hash grid (group b, see
    ``_candidate_grid``) within ``trim`` of the moved point: a kept pair is nearer than ``trim``
    (the penalty only adds), so no point further away can be the match that counts, and an unmatched point
    has weight 0 either way. Ties go to the lowest index, as in the scan in index order. Thread (batch, point)."""
    b, i = wp.tid()
    x = rot[b] @ a[b, i] + t[b]
    n = p1.shape[1]
    best = float(1.0e30)
    best_j = int(-1)
    query = wp.hash_grid_query(grid, x, trim, b)
    k = int(0)
    while wp.hash_grid_query_next(query, k):
        j = k - b * n
        pen = (1.0 - w1[b, j]) * PENALTY
        if pen >= 1.0:
            continue
        d = wp.length(x - p1[b, j]) + pen * trim
        if d < best or (d == best and j < best_j):
            best = d
            best_j = j
    _write_match(mom, b, i, x, best, best_j, trim, p1, w0, w1, origin)


@wp.kernel
def gauss_newton_step(mom: wp.array2d(dtype=float), origin: wp.array(dtype=wp.vec3), min_weight: float,
                      rot: wp.array(dtype=wp.mat33), t: wp.array(dtype=wp.vec3)):
    """One Gauss-Newton step of (rot, t) in place from the summed moments (B, N_MOMENTS): linearise
    the rotation about the pairs' weighted centroid, solve the 3 x 3 inertia system for the rotation
    vector, move the centroid onto the targets' one. A total weight <= ``min_weight`` leaves
    (rot, t) as they are. Thread: batch element."""
    b = wp.tid()
    w = mom[b, 0]
    if w <= min_weight:
        return
    c = wp.vec3(mom[b, 1], mom[b, 2], mom[b, 3]) / w
    cy = wp.vec3(mom[b, 4], mom[b, 5], mom[b, 6]) / w
    sxx = wp.mat33(mom[b, 7], mom[b, 8], mom[b, 9], mom[b, 10], mom[b, 11], mom[b, 12],
                   mom[b, 13], mom[b, 14], mom[b, 15]) / w
    sxy = wp.mat33(mom[b, 16], mom[b, 17], mom[b, 18], mom[b, 19], mom[b, 20], mom[b, 21],
                   mom[b, 22], mom[b, 23], mom[b, 24]) / w
    inertia = sxx - wp.outer(c, c)
    cross = sxy - wp.outer(c, cy)  # sum w (x - c)(y - cy)^T; its antisymmetric part is the torque
    torque = wp.vec3(cross[1, 2] - cross[2, 1], cross[2, 0] - cross[0, 2], cross[0, 1] - cross[1, 0])
    eye = wp.identity(n=3, dtype=float)
    system = ((1.0 + DAMPING) * wp.trace(inertia) + 1.0e-10) * eye - inertia
    step = _rotation(wp.inverse(system) @ torque)
    centre = c + origin[b]
    t[b] = step @ (t[b] - centre) + centre + (cy - c)
    rot[b] = step @ rot[b]


def _vec3(x: torch.Tensor) -> wp.array:
    return wp.from_torch(x.detach().float().contiguous(), dtype=wp.vec3)


def _scalar(x: torch.Tensor) -> wp.array:
    return wp.from_torch(x.detach().float().contiguous())


def _origin(a: torch.Tensor, w: torch.Tensor) -> wp.array:
    """Weighted centroid (B, 3) of ``a`` (the plain one where the weights vanish)."""
    w = w.detach()[..., None]
    total = w.sum(1)
    mean = torch.where(total > 1e-9, (w * a).sum(1) / total.clamp_min(1e-9), a.mean(1))
    return _vec3(mean)


def _candidate_mask(w1: torch.Tensor) -> torch.Tensor:
    """``(B, M)`` bool: the points an ICP match can pick. A point whose other-body penalty
    (1 - w1) * PENALTY is >= 1 is never kept (the match kernels skip it), so the search visits only the
    others, a few hundred object points out of the whole cloud once the segmentation has learnt. The
    bound is loosened by 1e-5 so that float rounding here never drops a point the kernel would keep."""
    return w1.detach() > 1.0 - 1.0 / PENALTY - 1e-5


def _candidates(w1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The points of each batch element an ICP match can pick (``_candidate_mask``), ``(B, M)`` int32
    indices (those first, ascending), and their count ``(B,)`` int32."""
    keep = _candidate_mask(w1)
    order = torch.argsort((~keep).to(torch.uint8), dim=1, stable=True)
    return order.int().contiguous(), keep.sum(1).int().contiguous()


#: cells of the ICP's hash grid per axis: hashed, so a cloud wider than 64 cells only shares buckets
GRID_DIM = 64
#: fewest candidates (in the batch element with the most) for which a CPU ICP looks matches up in a hash
#: grid (``rigid_icp``'s ``grid``): an untrained segmentation leaves a handful, which a scan visits faster
GRID_MIN_CANDIDATES = 80
_GRIDS: dict[str, wp.HashGrid] = {}


def _candidate_grid(p1: torch.Tensor, keep: torch.Tensor, cell: float) -> tuple[wp.HashGrid, list]:
    """A hash grid of cell ``cell`` m over the points of ``p1 (B, M, 3)`` m, those that ``keep (B, M)``
    marks (``_candidate_mask``) of batch element b in group b and the others in group -1
    (never queried), and the Warp arrays it reads (to be kept alive while it is in use). One grid per
    device, rebuilt on each call: making one clears its GRID_DIM^3 cells."""
    b, m = p1.shape[:2]
    groups = torch.where(keep, torch.arange(b, device=p1.device)[:, None], -1).int().flatten().contiguous()
    points, group_ids = _vec3(p1.reshape(b * m, 3)), wp.from_torch(groups, dtype=wp.int32)
    device = wp.device_from_torch(p1.device)
    if str(device) not in _GRIDS:
        _GRIDS[str(device)] = wp.HashGrid(GRID_DIM, GRID_DIM, GRID_DIM, device=device)
    grid = _GRIDS[str(device)]
    grid.build(points, cell, groups=group_ids)
    return grid, [points, group_ids, groups]


_STREAMS: dict[int, wp.Stream] = {}


def _warp_stream(device: torch.device) -> wp.Stream:
    """Warp's view of torch's current stream, made once per stream: registering a stream while a CUDA
    graph is being captured would be one more call inside the capture."""
    stream = torch.cuda.current_stream(device)
    if stream.cuda_stream not in _STREAMS:
        _STREAMS[stream.cuda_stream] = wp.stream_from_torch(stream)  # keeps the torch stream alive
    return _STREAMS[stream.cuda_stream]


class _Motion:
    """(R, t) per batch element of ``n`` points each, in torch buffers the kernels update in place, and
    the launches: on CUDA on torch's current stream, so a torch CUDA graph captures them."""

    def __init__(self, shape: torch.Size, device: torch.device, rot: torch.Tensor | None = None,
                 t: torch.Tensor | None = None):
        wp.init()  # no-op once done; lazy, so importing the learner does not start the CUDA driver
        b, n = shape[0], shape[1]
        if rot is None or t is None:
            self.rot, self.t = torch.eye(3, device=device).repeat(b, 1, 1), torch.zeros(b, 3, device=device)
        else:
            self.rot, self.t = rot.detach().float().contiguous().clone(), t.detach().float().contiguous().clone()
        self.wp_rot, self.wp_t = wp.from_torch(self.rot, dtype=wp.mat33), wp.from_torch(self.t, dtype=wp.vec3)
        self.terms = torch.empty(b, n, N_MOMENTS, device=device)  # per point; summed into `moments`
        self.moments = torch.empty(b, N_MOMENTS, device=device)
        self.wp_terms, self.wp_moments = wp.from_torch(self.terms), wp.from_torch(self.moments)
        self.device = wp.device_from_torch(device)
        self.stream = _warp_stream(device) if device.type == "cuda" else None

    def iterate(self, kernel: wp.Kernel, dim: tuple[int, ...], inputs: list, origin: wp.array, min_weight: float,
                steps: int) -> None:
        """``steps`` times: ``kernel`` on ``inputs`` writes each point's moment terms, torch sums them, one
        Gauss-Newton step updates (R, t) (:func:`gauss_newton_step`; a total weight <= ``min_weight`` leaves
        them). Both launches are packed once and replayed: every step reads the same buffers, and packing
        the arguments was most of a CPU launch's cost."""
        terms = wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, record_cmd=True)
        update = wp.launch(gauss_newton_step, dim=(self.rot.shape[0],), device=self.device, record_cmd=True,
                           inputs=[self.wp_moments, origin, min_weight, self.wp_rot, self.wp_t])
        for _ in range(steps):
            terms.launch(self.stream)
            torch.sum(self.terms, 1, out=self.moments)
            update.launch(self.stream)


def _fit(a: wp.array, b: torch.Tensor, w: wp.array, origin: wp.array, motion: _Motion, steps: int) -> None:
    """``steps`` Gauss-Newton steps of ``motion`` on the pairs (a, b) weighted ``w``, moments about ``origin``."""
    motion.iterate(pair_moments, a.shape, [a, _vec3(b), w, motion.wp_rot, motion.wp_t, origin, motion.wp_terms],
                   origin, 1e-9, steps)


def displacement(p: torch.Tensor, rot: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """How far the rigid motion (``rot (B, 3, 3)``, ``t (B, 3)`` m) moves the points ``p (B, N, 3)`` m:
    p R^T + t - p, (B, N, 3) m. Elementwise products and sums, not a matrix product, so that it stays
    IEEE float32 under TF32 or bfloat16 products (``train.precision``): the displacement is millimetres of
    points a tenth of a metre from the origin, which a 10-bit mantissa would round by about 0.1 mm."""
    p, rot, t = p.float(), rot.float(), t.float()
    return (p[:, :, None, :] * rot[:, None]).sum(-1) + t[:, None] - p


@torch.no_grad()
def rigid_fit(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor, rot: torch.Tensor | None = None,
              t: torch.Tensor | None = None, steps: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least-squares rigid motion: the rotation R (B, 3, 3) and translation t (B, 3) that best
    map ``a (B, N, 3)`` m onto ``b (B, N, 3)`` m with weights ``w (B, N)`` (b ~ a R^T + t), by ``steps``
    Gauss-Newton steps on the rotation vector from (``rot``, ``t``) (default: no motion). No weight at
    all leaves the motion unchanged. For the small rotations between frames it converges in a few
    steps (Kabsch's SVD would synchronise the GPU with the host)."""
    motion = _Motion(a.shape, a.device, rot, t)
    _fit(_vec3(a), b, _scalar(w), _origin(a, w), motion, steps)
    return motion.rot, motion.t


@torch.no_grad()
def rigid_icp(p0: torch.Tensor, p1: torch.Tensor, w0: torch.Tensor, w1: torch.Tensor,
              flow_init: torch.Tensor, iters: int, trim: float = 0.01,
              grid: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid motion (R, t) of the body that weights ``w0 (B, N)`` pick out of ``p0 (B, N, 3)`` m, from
    the rigid fit of ``flow_init (B, N, 3)`` m, refined by ``iters`` ICP steps towards the points of
    ``p1 (B, M, 3)`` m weighted ``w1 (B, M)``: each step pairs every point with its nearest point of
    ``p1`` (other bodies' points, w1 -> 0, are pushed ``PENALTY * trim`` away), drops pairs further
    than ``trim`` m apart and takes one Gauss-Newton step; with fewer than about 3 matched points it
    keeps the last estimate. ``grid``: find the matches in a hash grid of the candidates
    (``match_moments_grid``; default on a CPU, where scanning a trained segmentation's few hundred object
    points for each of the cloud's points was most of a step's ICP) or scan them in index order
    (``match_moments``; default on a GPU, where the scan's fixed launches are captured in a CUDA graph).
    Both give the same matches, bitwise."""
    motion = _Motion(p0.shape, p0.device)
    a, w, origin = _vec3(p0), _scalar(w0), _origin(p0, w0)  # one origin for the fit and every ICP step
    _fit(a, p0 + flow_init, w, origin, motion, 3)
    if iters == 0:
        return motion.rot, motion.t
    tail = [motion.wp_rot, motion.wp_t, origin, float(trim), motion.wp_terms]
    candidates, n_candidates = _candidates(w1)
    if grid is None:  # reading the count synchronises a GPU: there, always the scan
        grid = p0.device.type == "cpu" and int(n_candidates.max()) >= GRID_MIN_CANDIDATES
    if grid:
        hash_grid, alive = _candidate_grid(p1, _candidate_mask(w1), trim)
        kernel, inputs = match_moments_grid, [a, _vec3(p1), w, _scalar(w1), hash_grid.id, *tail]
    else:
        kernel, inputs = match_moments, [a, _vec3(p1), w, _scalar(w1), wp.from_torch(candidates, dtype=wp.int32),
                                         wp.from_torch(n_candidates, dtype=wp.int32), *tail]
    motion.iterate(kernel, tuple(p0.shape[:2]), inputs, origin, 3.0, iters)
    return motion.rot, motion.t
