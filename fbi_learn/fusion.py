"""Visuotactile fusion (paper §III-B) and its ablation variants.

Every variant maps (F_v (B, Dv), F_tac (B, Dt)) to F_fuse (B, out_dim).
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import mlp


class TransformerFusion(nn.Module):
    """Cross-attention with the visual feature as template (query) and tactile as search (key/value).

    F_v and F_tac are split into ``tokens`` tokens each; the attended visual tokens
    (plus a feed-forward block) are flattened and concatenated with F_v.
    """

    def __init__(self, visual_dim: int, tactile_dim: int, tokens: int, heads: int):
        super().__init__()
        self.tokens = tokens
        d = visual_dim // tokens
        self.kv_proj = nn.Linear(tactile_dim // tokens, d)
        self.pos = nn.Parameter(torch.zeros(2, tokens, d))
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        self.norm2 = nn.LayerNorm(d)
        self.out_dim = 2 * visual_dim

    def forward(self, f_v: torch.Tensor, f_tac: torch.Tensor) -> torch.Tensor:
        b = f_v.shape[0]
        q = f_v.view(b, self.tokens, -1) + self.pos[0]
        kv = self.kv_proj(f_tac.view(b, self.tokens, -1)) + self.pos[1]
        h = self.norm1(q + self.attn(q, kv, kv, need_weights=False)[0])
        h = self.norm2(h + self.ffn(h))
        return torch.cat([h.flatten(1), f_v], dim=-1)


class MLPFusion(nn.Module):
    """Ablation: an MLP over [F_v, F_tac], concatenated with F_v."""

    def __init__(self, visual_dim: int, tactile_dim: int):
        super().__init__()
        self.net = mlp([visual_dim + tactile_dim, visual_dim, visual_dim])
        self.out_dim = 2 * visual_dim

    def forward(self, f_v: torch.Tensor, f_tac: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.net(torch.cat([f_v, f_tac], dim=-1)), f_v], dim=-1)


class AddFusion(nn.Module):
    """Ablation: F_fuse = F_v + F_tac."""

    def __init__(self, visual_dim: int):
        super().__init__()
        self.out_dim = visual_dim

    def forward(self, f_v: torch.Tensor, f_tac: torch.Tensor) -> torch.Tensor:
        return f_v + f_tac


class NoFusion(nn.Module):
    """Ablation without tactile: F_fuse = F_v."""

    def __init__(self, visual_dim: int):
        super().__init__()
        self.out_dim = visual_dim

    def forward(self, f_v: torch.Tensor, f_tac: torch.Tensor | None) -> torch.Tensor:
        return f_v


def make_fusion(kind: str, visual_dim: int, tactile_dim: int, tokens: int, heads: int) -> nn.Module:
    """The fusion module named by ``policy.fusion``."""
    if kind == "transformer":
        return TransformerFusion(visual_dim, tactile_dim, tokens, heads)
    if kind == "mlp":
        return MLPFusion(visual_dim, tactile_dim)
    if kind == "add":
        return AddFusion(visual_dim)
    return NoFusion(visual_dim)
