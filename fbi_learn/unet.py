"""Conditional 1D U-Net over an action sequence with FiLM conditioning (diffusion_policy / DP3 layout)."""

from __future__ import annotations

import torch
from torch import nn

from .layers import TimeEmbedding


class _ConvBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class _FiLMResBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias after the first."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = _ConvBlock(c_in, c_out, kernel, groups)
        self.block2 = _ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond)[:, :, None].chunk(2, dim=1)
        h = self.block2(self.block1(x) * scale + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Velocity (or noise) network ``v(x, t, d, cond)`` over ``x (B, H, A)``.

    ``dims`` are the down-path widths (DP3: 512/1024/2048, Simple DP3: 128/256/384);
    H must be divisible by 2 ** (len(dims) - 1). ``cond (B, C)`` is the global condition.
    """

    def __init__(self, action_dim: int, cond_dim: int, dims: tuple[int, ...], kernel: int,
                 groups: int, embed_dim: int):
        super().__init__()
        self.time = TimeEmbedding(embed_dim)
        c = self.time.out_dim + cond_dim
        widths = [action_dim, *dims]
        pairs = list(zip(widths[:-1], widths[1:]))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                _FiLMResBlock(a, b, c, kernel, groups), _FiLMResBlock(b, b, c, kernel, groups),
                nn.Identity() if last else nn.Conv1d(b, b, 3, stride=2, padding=1)]))
        self.mid = nn.ModuleList([_FiLMResBlock(dims[-1], dims[-1], c, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([
                _FiLMResBlock(2 * b, a, c, kernel, groups), _FiLMResBlock(a, a, c, kernel, groups),
                nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(_ConvBlock(dims[0], dims[0], kernel, groups), nn.Conv1d(dims[0], action_dim, 1))
        self.min_horizon = 2 ** (len(dims) - 1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, d: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.time(t, d), cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for r1, r2, down in self.down:
            h = r2(r1(h, c), c)
            skips.append(h)
            h = down(h)
        for r in self.mid:
            h = r(h, c)
        for r1, r2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(r2(r1(h, c), c))
        return self.final(h).transpose(1, 2)
