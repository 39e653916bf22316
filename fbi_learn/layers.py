"""Small building blocks shared by the encoders and velocity networks."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class _NarrowInputLinear(torch.autograd.Function):
    """``F.linear`` whose weight gradient is computed as ``(x^T g)^T`` rather than autograd's ``g^T x``:
    the same sums, but for a layer with few inputs (7 or 19 features over 65,536 rows) MKL's product in
    the second orientation is 5 to 7x slower on a CPU."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return F.linear(x, weight, bias)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        g2 = grad.reshape(-1, grad.shape[-1])
        gx = grad @ weight if ctx.needs_input_grad[0] else None
        gw = (x.reshape(-1, x.shape[-1]).t() @ g2).t() if ctx.needs_input_grad[1] else None
        gb = g2.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return gx, gw, gb


class Linear(nn.Linear):
    """``nn.Linear`` (same parameters and state_dict) whose backward takes the faster product orientation
    for a layer with fewer inputs than outputs on a CPU (``_NarrowInputLinear``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.in_features < self.out_features and x.device.type == "cpu" and torch.is_grad_enabled() \
                and self.weight.requires_grad and not torch.is_autocast_enabled("cpu"):
            return _NarrowInputLinear.apply(x, self.weight, self.bias)
        return F.linear(x, self.weight, self.bias)


def mlp(dims: list[int] | tuple[int, ...], norm: bool = True, last_act: bool = False) -> nn.Sequential:
    """Linear layers ``dims[0] -> ... -> dims[-1]`` with LayerNorm + ReLU between them (DP3 style)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_act:
            if norm:
                layers.append(nn.LayerNorm(dims[i + 1]))
            # in place on a LayerNorm's fresh output, which no backward reads (a Linear's may be a view)
            layers.append(nn.ReLU(inplace=norm))
    return nn.Sequential(*layers)


def max_pool(net: nn.Sequential, x: torch.Tensor, dim: int) -> torch.Tensor:
    """``net(x)`` max-pooled over ``dim`` with ``net``'s trailing ReLU (if any) applied after the pooling:
    the maximum and the ReLU commute, values and gradients alike, and the ReLU then runs on 1 / k of the rows.
    The pooling is :func:`pool_max`."""
    if isinstance(net[-1], nn.ReLU):
        return torch.relu(pool_max(net[:-1](x), dim))
    return pool_max(net(x), dim)


def pool_max(x: torch.Tensor, dim: int, keepdim: bool = False) -> torch.Tensor:
    """``x``'s maximum over ``dim``. With a gradient to compute, ``max``, whose backward sends it to one
    maximal element; otherwise ``amax``, whose forward is 1.5 to 3x faster on a CPU but whose backward
    (a mask of the whole input, its count, a division, to share the gradient among tied elements) is
    1.2 to 3x slower (docs/benchmarks.md). The values are the same. Tied elements that are copies of
    one input (a point twice in a neighbourhood) give the same parameter gradients either way, and
    ties between distinct inputs have probability zero."""
    if x.requires_grad and torch.is_grad_enabled():
        return x.max(dim, keepdim=keepdim).values
    return x.amax(dim, keepdim=keepdim)


def broadcast_linear(layer: nn.Linear, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """``layer(cat([x, g[:, None].expand(...)], -1))`` for ``x (B, N, Cx)`` and one ``g (B, Cg)`` per row,
    without the expanded copy: the weights' ``g`` columns act once per row, not once per point (the same
    sums, split in two)."""
    cx = x.shape[-1]
    return F.linear(x, layer.weight[:, :cx], layer.bias) + F.linear(g, layer.weight[:, cx:])[:, None]


class SinusoidalEmbedding(nn.Module):
    """Sinusoidal features of a scalar ``x (B,)`` (times 1000, so t, d in [0, 1] spread well)."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        arg = (1000.0 * x)[:, None] * self.freqs[None]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class TimeEmbedding(nn.Module):
    """Embedding of the denoising time t and the step size d (both (B,) in [0, 1])."""

    def __init__(self, dim: int):
        super().__init__()
        self.t_emb = nn.Sequential(SinusoidalEmbedding(dim), nn.Linear(dim, dim), nn.Mish(), nn.Linear(dim, dim))
        self.d_emb = nn.Sequential(SinusoidalEmbedding(dim), nn.Linear(dim, dim), nn.Mish(), nn.Linear(dim, dim))
        self.out_dim = 2 * dim

    def forward(self, t: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.t_emb(t), self.d_emb(d)], dim=-1)


@torch.no_grad()
def knn(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, Q, k) of the k nearest ``points (B, N, 3)`` to each ``query (B, Q, 3)``, nearest first.

    On a CPU a k-d tree per batch element (scipy, float64 distances), points at the same distance in
    index order (as a stable sort of the distances): a dense (B, Q, N) distance matrix and its ``topk``
    cost 10 to 30x more there, and a static point is often at exactly the same place in P(t-1) and P(t).
    On a GPU the dense search (``torch.cdist``, whose float32 expansion |q|^2 - 2 q.p + |p|^2 can order
    points within its rounding of an equal distance differently, and ``topk`` breaks ties as it may)."""
    k = min(k, points.shape[1])
    if query.device.type != "cpu":
        return torch.cdist(query, points).topk(k, dim=-1, largest=False).indices
    from scipy.spatial import cKDTree  # imported late: only the CPU search needs it

    q, p = query.double().numpy(), points.double().numpy()
    n = p.shape[1]
    wide = min(k + 1, n)  # one more: is the k-th tied with a point past it?
    out = np.empty((*q.shape[:2], k), np.int64)
    for b in range(len(q)):
        dist, idx = cKDTree(p[b]).query(q[b], k=wide)
        dist, idx = dist.reshape(len(q[b]), wide), idx.reshape(len(q[b]), wide)
        tied = np.flatnonzero((dist[:, 1:] == dist[:, :-1]).any(1))
        order = np.lexsort((idx[tied], dist[tied]), axis=-1)  # by distance, then index
        idx[tied] = np.take_along_axis(idx[tied], order, -1)
        out[b] = idx[:, :k]
        if wide > k:  # a tie across the k-th distance: the row from all points
            for r in np.flatnonzero(dist[:, k] == dist[:, k - 1]):
                out[b, r] = np.argsort(np.linalg.norm(p[b] - q[b, r], axis=-1), kind="stable")[:k]
    return torch.from_numpy(out)


@torch.no_grad()
def nearest(query: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Index (B, Q, 1) of the nearest of ``points (B, N, 3)`` to each ``query (B, Q, 3)``, ties as the
    search meets them: for a minimum distance (Chamfer) the tied points give the same value, and
    :func:`knn`'s index order costs a second neighbour per query (a quarter of a k-d tree's query time)."""
    if query.device.type != "cpu":
        return torch.cdist(query, points).argmin(-1, keepdim=True)
    from scipy.spatial import cKDTree  # imported late: only the CPU search needs it

    q, p = query.double().numpy(), points.double().numpy()
    out = np.empty((*q.shape[:2], 1), np.int64)
    for b in range(len(q)):
        out[b] = cKDTree(p[b]).query(q[b], k=[1])[1]
    return torch.from_numpy(out)


class _Gather(torch.autograd.Function):
    """``x (B, N, C)`` at ``idx (B, Q, k)``: forward by ``index_select`` on the flattened rows, backward by
    ``scatter_add`` into each batch element; 2 to 3x faster on a CPU than advanced indexing, whose
    forward is slow and whose backward is an accumulating ``index_put``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        ctx.save_for_backward(idx)
        ctx.x_shape = x.shape
        flat = (idx + torch.arange(b, device=x.device).view(-1, *([1] * (idx.dim() - 1))) * n).flatten()
        return x.reshape(b * n, c).index_select(0, flat).view(*idx.shape, c)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (idx,) = ctx.saved_tensors
        b, n, c = ctx.x_shape
        index = idx.long().reshape(b, -1, 1).expand(-1, -1, c)  # scatter_add_ takes int64 indices only
        return grad.new_zeros(b, n, c).scatter_add_(1, index, grad.reshape(b, -1, c)), None


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x (B, N, C)`` gathered at ``idx (B, Q, k)`` -> (B, Q, k, C)."""
    return _Gather.apply(x, idx)
