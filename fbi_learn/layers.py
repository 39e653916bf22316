"""Small building blocks shared by the encoders and velocity networks."""

from __future__ import annotations

import math

import torch
from torch import nn


def mlp(dims: list[int] | tuple[int, ...], norm: bool = True, last_act: bool = False) -> nn.Sequential:
    """Linear layers ``dims[0] -> ... -> dims[-1]`` with LayerNorm + ReLU between them (DP3 style)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_act:
            if norm:
                layers.append(nn.LayerNorm(dims[i + 1]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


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


def knn(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, Q, k) of the k nearest ``points (B, N, 3)`` to each ``query (B, Q, 3)``."""
    k = min(k, points.shape[1])
    return torch.cdist(query, points).topk(k, dim=-1, largest=False).indices


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x (B, N, C)`` gathered at ``idx (B, Q, k)`` -> (B, Q, k, C)."""
    b = torch.arange(x.shape[0], device=x.device)[:, None, None]
    return x[b, idx]
