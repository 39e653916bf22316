"""Multimodal encoders of the policy (paper §III-A)."""

from __future__ import annotations

import torch
from torch import nn

from .layers import mlp, pool_max


class StateEncoder(nn.Module):
    """3-layer MLP over the two states s(t-1), s(t): ``(B, 2, J) -> (B, out)``."""

    def __init__(self, state_dim: int, hidden: tuple[int, ...], out: int):
        super().__init__()
        self.net = mlp([2 * state_dim, *hidden, out])

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state.flatten(1))


class PointEncoder(nn.Module):
    """DP3-like encoder of P(t-1), P(t) and the goal cloud.

    A shared 3-layer per-point MLP (xyz + one-hot of the cloud, + an object flag with
    ``object_tag``) is max-pooled per cloud; the three pooled features go through an output
    MLP to ``(B, out)``.
    """

    def __init__(self, hidden: tuple[int, ...], out: int, object_tag: bool = False):
        super().__init__()
        self.object_tag = object_tag
        self.per_point = mlp([6 + object_tag, *hidden], last_act=False)
        self.out = nn.Sequential(nn.Linear(3 * hidden[-1], out), nn.LayerNorm(out))

    def forward(self, clouds: torch.Tensor, goal: torch.Tensor, is_object: torch.Tensor | None = None) -> torch.Tensor:
        """clouds (B, 2, Np, 3) and goal (B, Ng, 3), normalised; ``is_object (B, 2, Np)`` 0/1 with
        ``object_tag`` (every goal point is the object's) -> (B, out)."""
        pooled = []
        for i, pts in enumerate((clouds[:, 0], clouds[:, 1], goal)):
            tag = torch.zeros(*pts.shape[:2], 3 + self.object_tag, device=pts.device, dtype=pts.dtype)
            tag[..., i] = 1.0
            if self.object_tag:
                tag[..., 3] = is_object[:, i] if i < 2 else 1.0
            pooled.append(pool_max(self.per_point(torch.cat([pts, tag], dim=-1)), 1))
        return self.out(torch.cat(pooled, dim=-1))


class TactileEncoder(nn.Module):
    """4-layer MLP over the tactile readings R(t): ``(B, K) -> (B, out)``."""

    def __init__(self, tactile_dim: int, hidden: tuple[int, ...], out: int):
        super().__init__()
        self.net = mlp([tactile_dim, *hidden, out])

    def forward(self, tactile: torch.Tensor) -> torch.Tensor:
        return self.net(tactile)
