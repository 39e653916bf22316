"""Training targets and samplers shared by every generative model (one trainer for all).

A generative model exposes three methods on a normalised batch ``nb``:

* ``target(nb) -> x1``: the clean sample (actions ``(B, H, A)`` or flow ``(B, Np, 3)``);
* ``condition(nb) -> cond``: a tensor or tuple of tensors with batch first;
* ``velocity(x, t, d, cond) -> (B, ...)``: the network output (a velocity for the
  shortcut objective, the noise epsilon for DDIM), with t, d of shape (B,) in [0, 1].

Shortcut models (Frans et al. 2024) flow from noise x0 (t = 0) to data x1 (t = 1):
x_t = (1 - (1 - 1e-5) t) x0 + t x1. The first B // bootstrap_every rows of a batch get
self-consistency targets (two half steps d/2 of the target model, d = 2^-k, k < log2_sections);
the others flow-matching targets x1 - (1 - 1e-5) x0 at the smallest step 2^-log2_sections.
DDIM (DP3 baseline): epsilon prediction (or, ``ddim_prediction="sample"``, the clean action as DP3's
release predicts it) on a squared-cosine schedule, deterministic sampling. ``regression``: no noise; the
network sees x = 0 at t = 0 with d = 1 (what one shortcut step from the noise's mean sees) and regresses
the clean sample, so that ``x_t + (1 - t) v`` is its estimate as for the shortcut rows.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .config import GenerativeConfig

_FM_EPS = 1e-5


@dataclass
class Targets:
    """Inputs and regression target of one training step.

    x_t, v_target: (B, ...); t, d: (B,); n_bootstrap: the first rows that carry
    self-consistency targets; x0: the noise; x1: the clean sample.
    """

    x_t: torch.Tensor
    t: torch.Tensor
    d: torch.Tensor
    v_target: torch.Tensor
    n_bootstrap: int
    x0: torch.Tensor
    x1: torch.Tensor


def slice_batch(nb: dict[str, Any], rows: slice) -> dict[str, Any]:
    """Rows of a normalised batch (its tensors are batch first; anything else is kept as is)."""
    return {k: v[rows] if isinstance(v, torch.Tensor) else v for k, v in nb.items()}


def _bcast(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return v.view(-1, *([1] * (like.dim() - 1)))


@torch.no_grad()
def make_targets(model: Any, nb: dict[str, torch.Tensor], cfg: GenerativeConfig,
                 generator: torch.Generator, rows: np.ndarray | None = None, batch_size: int | None = None) -> Targets:
    """Build the targets of ``cfg.objective`` for a normalised batch (pure given the generator).

    ``model`` is the network the self-consistency targets come from (the EMA copy by
    default); for DDIM it is not called. ``rows`` (sorted): ``nb`` holds these rows of a batch of
    ``batch_size`` (a data-parallel rank, ``fbi_learn.distributed``); the random draws are the whole
    batch's, so the targets are those rows of the whole batch's targets.
    """
    x1 = model.target(nb)
    dev = x1.device
    if cfg.objective == "regression":  # no draw: the head sees x = 0 at t = 0, d = 1
        zeros = torch.zeros(x1.shape[0], device=dev)
        return Targets(torch.zeros_like(x1), zeros, torch.ones_like(zeros), x1, 0, torch.zeros_like(x1), x1)
    b = x1.shape[0] if rows is None else int(batch_size)
    sel = slice(None) if rows is None else torch.as_tensor(rows, device=dev)
    x0 = torch.randn((b, *x1.shape[1:]), generator=generator, device=dev)[sel]
    if cfg.objective == "ddim":
        k = torch.randint(0, cfg.ddim_train_steps, (b,), generator=generator, device=dev)[sel]
        ab = _bcast(alphas_cumprod(cfg.ddim_train_steps, dev)[k], x1)
        x_t = ab.sqrt() * x1 + (1 - ab).sqrt() * x0
        target = x1 if cfg.ddim_prediction == "sample" else x0
        return Targets(x_t, k.float() / cfg.ddim_train_steps, torch.zeros(len(k), device=dev), target, 0, x0, x1)

    n_sc = b // cfg.bootstrap_every
    n_min = 2 ** cfg.log2_sections
    # flow-matching rows: t on the finest grid, d = 1 / n_min
    t_fm = torch.randint(0, n_min, (b,), generator=generator, device=dev).float() / n_min
    d = torch.full((b,), 1.0 / n_min, device=dev)
    t = t_fm
    if n_sc:
        level = torch.randint(0, cfg.log2_sections, (n_sc,), generator=generator, device=dev)
        sections = (2.0 ** level)
        t_sc = torch.floor(torch.rand(n_sc, generator=generator, device=dev) * sections) / sections
        t = torch.cat([t_sc, t_fm[n_sc:]])
        d = torch.cat([1.0 / sections, d[n_sc:]])
    t, d = t[sel], d[sel]
    if rows is not None:  # this part's self-consistency rows: its first ones (rows are sorted)
        n_sc = int(np.sum(np.asarray(rows) < n_sc))
    tb = _bcast(t, x1)
    x_t = (1 - (1 - _FM_EPS) * tb) * x0 + tb * x1
    v_target = x1 - (1 - _FM_EPS) * x0
    if n_sc:
        cond = model.condition(slice_batch(nb, slice(0, n_sc)))  # rows are independent: only the bootstrap rows
        half = d[:n_sc] / 2
        xs, ts = x_t[:n_sc], t[:n_sc]
        v1 = model.velocity(xs, ts, half, cond)
        v2 = model.velocity(xs + _bcast(half, xs) * v1, ts + half, half, cond)
        v_sc = ((v1 + v2) / 2).clamp(-cfg.target_clip, cfg.target_clip)
        v_target = torch.cat([v_sc, v_target[n_sc:]])
    return Targets(x_t, t, d, v_target, n_sc, x0, x1)


def alphas_cumprod(n_steps: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Squared-cosine ("squaredcos_cap_v2") cumulative alphas (n_steps,), as DP3's scheduler."""
    return _alphas_cumprod(n_steps, str(torch.device(device)))


@functools.lru_cache(maxsize=8)
def _alphas_cumprod(n_steps: int, device: str) -> torch.Tensor:
    def abar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = [min(1 - abar((i + 1) / n_steps) / abar(i / n_steps), 0.999) for i in range(n_steps)]
    return torch.cumprod(1 - torch.tensor(betas, dtype=torch.float32), 0).to(device)


def ddim_timesteps(cfg: GenerativeConfig) -> list[int]:
    """Inference timesteps, high to low ("leading" spacing: 90, 80, ..., 0 for 100 / 10)."""
    ratio = cfg.ddim_train_steps // cfg.ddim_inference_steps
    return [i * ratio for i in reversed(range(cfg.ddim_inference_steps))]


@torch.no_grad()
def sample(model: Any, cond: Any, shape: tuple[int, ...], cfg: GenerativeConfig,
           generator: torch.Generator | None = None, device: torch.device | str = "cpu",
           steps: int | None = None, x0: torch.Tensor | None = None) -> torch.Tensor:
    """Draw x1 given ``cond``: shortcut with ``steps`` (default cfg.sample_steps; 1 = one step, d = 1),
    deterministic DDIM with cfg.ddim_inference_steps, or the regression head's output."""
    if cfg.objective == "regression":
        zeros = torch.zeros(shape[0], device=device)
        return model.velocity(torch.zeros(shape, device=device), zeros, torch.ones_like(zeros), cond)
    x = x0 if x0 is not None else torch.randn(shape, generator=generator, device=device)
    b = x.shape[0]
    if cfg.objective == "ddim":
        ab = alphas_cumprod(cfg.ddim_train_steps, x.device)
        ts = ddim_timesteps(cfg)
        zeros = torch.zeros(b, device=x.device)
        for i, k in enumerate(ts):
            out = model.velocity(x, torch.full((b,), k / cfg.ddim_train_steps, device=x.device), zeros, cond)
            a_t = ab[k]
            a_prev = ab[ts[i + 1]] if i + 1 < len(ts) else torch.ones((), device=x.device)
            if cfg.ddim_prediction == "sample":  # DP3's release: the network predicts the clean action
                x1 = out.clamp(-1, 1)
                eps = (x - a_t.sqrt() * x1) / (1 - a_t).sqrt()
            else:
                eps = out
                x1 = ((x - (1 - a_t).sqrt() * eps) / a_t.sqrt()).clamp(-1, 1)
            x = a_prev.sqrt() * x1 + (1 - a_prev).sqrt() * eps
        return x
    n = steps or cfg.sample_steps
    d = torch.full((b,), 1.0 / n, device=x.device)
    for i in range(n):
        x = x + (1.0 / n) * model.velocity(x, torch.full((b,), i / n, device=x.device), d, cond)
    return x
