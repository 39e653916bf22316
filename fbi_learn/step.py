"""One optimisation step of ``fit``: targets, loss, backward, clip, AdamW, EMA update; eager or a CUDA graph.

With ``train.cuda_graph`` on a GPU the whole step is captured once and replayed (docs/benchmarks.md,
"Training step as a CUDA graph": at batch 128 a step is hundreds of small kernels, whose launches from
Python, not their arithmetic, bounded it). What a replay reads is fixed memory: the batch is copied
into static buffers, the noise generator is reseeded with the step's seed (it is registered with the
graph, so its draws are the eager step's), the learning rate lives in a device tensor that the
scheduler fills, and so does the EMA weight.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from .config import RunConfig, TrainConfig
from .generative import make_targets

#: seeds of (seed, step) pairs: ``seed * SEED_STRIDE + step``
SEED_STRIDE = 1_000_003
#: eager steps before the capture (on the capture's stream: lazy state such as AdamW's moments, cuBLAS
#: workspaces and Warp's view of the stream exist before it)
GRAPH_WARMUP = 3


def autocast(tc: TrainConfig, device: torch.device, cache: bool = True) -> torch.autocast:
    """bfloat16 autocast for a step's forward where ``train.precision`` is "bf16" on a GPU (else off); the
    backward runs in the dtypes the forward recorded. ``cache`` off under graph capture (torch's advice)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=tc.precision == "bf16" and device.type == "cuda",
                          cache_enabled=cache)


def make_optimizer(model: nn.Module, tc: TrainConfig) -> torch.optim.Optimizer:
    """AdamW of ``fit``, all parameters in one fused kernel per tensor (``fused``: on a CPU 6x faster than
    the multi-tensor ops, which loop over the tensors there; AdamW's arithmetic to float rounding)."""
    return torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay, fused=True)


def set_graph_mode(opt: torch.optim.Optimizer, graph: bool) -> None:
    """Make ``opt`` capturable with a device-tensor learning rate (``graph``), or not with a float one. Call
    it after the scheduler is made (its base rates stay floats) and after ``load_state_dict``, which brings
    back the mode of the run that saved it."""
    for group in opt.param_groups:
        lr = float(group["lr"])
        dev = group["params"][0].device
        group["lr"] = torch.tensor(lr, device=dev) if graph else lr
        group["capturable"] = graph


def graphs(tc: TrainConfig, device: torch.device | None) -> bool:
    """Whether ``fit`` captures its step (``train.cuda_graph``, on a GPU only)."""
    return tc.cuda_graph and device is not None and device.type == "cuda"


class EmaUpdate:
    """Moves ``ema``'s weights towards ``model``'s, ema += (1 - decay) (model - ema), in one op over all
    parameters (bitwise a per-tensor loop's), and copies the buffers. The tensor lists are taken once:
    listing a module's parameters walks its submodules, 4 ms of a ``tiny`` CPU step for this and the clip."""

    def __init__(self, ema: nn.Module, model: nn.Module):
        self.ema_params, self.params = list(ema.parameters()), list(model.parameters())
        self.ema_buffers, self.buffers = list(ema.buffers()), list(model.buffers())

    def __call__(self, decay: float) -> None:
        self.lerp(1.0 - decay)

    @torch.no_grad()
    def lerp(self, weight: float | torch.Tensor) -> None:
        """ema += weight (model - ema); ``weight`` a float or a 0-d tensor on the weights' device (a captured step's:
        ``_foreach_lerp_`` would read a tensor weight back to the host, which a capture forbids)."""
        if isinstance(weight, torch.Tensor):
            step = torch._foreach_sub(self.params, self.ema_params)
            torch._foreach_mul_(step, weight)
            torch._foreach_add_(self.ema_params, step)
        else:
            torch._foreach_lerp_(self.ema_params, self.params, weight)
        for be, b in zip(self.ema_buffers, self.buffers):
            be.copy_(b)


def ema_decay(tc: TrainConfig, step: int) -> float:
    """The EMA decay of ``step`` (0-based): ``min(train.ema_decay, (1 + step) / (10 + step))``."""
    return min(tc.ema_decay, (1 + step) / (10 + step))


def step_seed(cfg: RunConfig, step: int) -> int:
    """Seed of the noise generator of ``step``'s targets."""
    return cfg.seed * SEED_STRIDE + step + (1 << 40)


class TrainStep:
    """``step(i, nb) -> losses``: training step ``i`` on the preprocessed batch ``nb``, its loss terms as
    device tensors (read them at log steps only: a read waits for the GPU). ``finite`` (a bool tensor)
    stays true while every loss so far was finite.

    ``graph`` (``train.cuda_graph`` on a GPU): the first :data:`GRAPH_WARMUP` steps run eagerly on a
    stream of the step's own, the next is captured on it, and every later one replays the capture.
    A step that cannot be captured (a host read, say) runs eagerly instead; ``graph_error`` says why.
    With ``graph`` the optimiser must be in graph mode (:func:`set_graph_mode`).
    """

    def __init__(self, model: nn.Module, ema: nn.Module, loss_fn: Callable[[dict[str, Any], Any], dict[str, torch.Tensor]],
                 opt: torch.optim.Optimizer, cfg: RunConfig, device: torch.device, rows: Any = None, graph: bool = False):
        self.model, self.ema, self.loss_fn, self.opt, self.cfg, self.device, self.rows = \
            model, ema, loss_fn, opt, cfg, device, rows
        self.params = list(model.parameters())
        self.ema_update = EmaUpdate(ema, model)
        self.finite = torch.ones((), dtype=torch.bool, device=device)
        self.graph_error: str | None = None
        self.graph = graph and device.type == "cuda"
        if self.graph and rows is not None:
            self.graph, self.graph_error = False, "a data-parallel step runs eagerly (its gradients are all-reduced)"
        self._captured: torch.cuda.CUDAGraph | None = None
        self._eager_steps = 0
        if self.graph:
            self._stream = torch.cuda.Stream(device)
            self._gen = torch.Generator(device=device)
            self._weight = torch.zeros((), device=device)  # 1 - EMA decay of the step being replayed
            self._static: dict[str, Any] = {}
            self._out: dict[str, torch.Tensor] = {}

    def _body(self, nb: dict[str, Any], gen: torch.Generator, weight: float | torch.Tensor, zero: bool) -> dict[str, torch.Tensor]:
        cfg, tc = self.cfg, self.cfg.train
        nb = dict(nb)  # a model may cache parts of its forward in the batch (Flow2Tactile's object logits)
        with autocast(tc, self.device, cache=not self.graph):
            targets = make_targets(self.ema if cfg.gen.targets_from_ema else self.model, nb, cfg.gen, gen, self.rows,
                                   tc.batch_size)
            losses = self.loss_fn(nb, targets)
        self.finite &= torch.isfinite(losses["loss"].detach())  # no host sync here
        if zero:
            self.opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        if tc.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.params, tc.grad_clip)
        self.opt.step()
        self.ema_update.lerp(weight)
        return losses

    def __call__(self, step: int, nb: dict[str, Any]) -> dict[str, torch.Tensor]:
        decay, seed = ema_decay(self.cfg.train, step), step_seed(self.cfg, step)
        if not self.graph:
            return self._body(nb, torch.Generator(device=self.device).manual_seed(seed), 1.0 - decay, zero=True)
        if self._captured is None and self._eager_steps < GRAPH_WARMUP:
            self._eager_steps += 1
            return self._on_stream(lambda: self._body(nb, self._gen.manual_seed(seed), 1.0 - decay, zero=True))
        if self._captured is None:
            self._capture(nb)
            if self._captured is None:  # it could not be captured: eager from now on
                self.graph = False
                return self(step, nb)
        self._load(nb)
        self._weight.fill_(1.0 - decay)
        self._gen.manual_seed(seed)
        self._captured.replay()
        return dict(self._out)

    def _on_stream(self, fn: Callable[[], Any]) -> Any:
        main = torch.cuda.current_stream(self.device)
        self._stream.wait_stream(main)
        with torch.cuda.stream(self._stream):
            out = fn()
        main.wait_stream(self._stream)
        return out

    def _capture(self, nb: dict[str, Any]) -> None:
        """Capture the step on static copies of ``nb``'s tensors (``graph_error`` on failure)."""
        self._static = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in nb.items()}
        torch.cuda.synchronize(self.device)
        self.opt.zero_grad(set_to_none=True)  # the captured backward then writes the gradients, never adds
        graph = torch.cuda.CUDAGraph()
        try:
            graph.register_generator_state(self._gen)
            # thread_local: fit's prefetch thread copies the next batch meanwhile, which a global capture forbids
            with torch.cuda.graph(graph, stream=self._stream, capture_error_mode="thread_local"):
                self._out = self._body(self._static, self._gen, self._weight, zero=False)
        except Exception as exc:  # noqa: BLE001 - capture is an optimisation: say why, keep training eagerly
            first = exc.__context__ or exc  # the error inside the capture, not the failed end of it
            self.graph_error = f"{type(first).__name__}: {str(first).splitlines()[0] if str(first) else ''}"[:240]
            with contextlib.suppress(Exception):  # a failed capture's error may surface once more here
                torch.cuda.synchronize(self.device)
            self.opt.zero_grad(set_to_none=True)
            return
        self._captured = graph

    def _load(self, nb: dict[str, Any]) -> None:
        """Copy ``nb`` into the captured step's buffers (same keys, shapes and non-tensor values)."""
        if nb.keys() != self._static.keys():
            raise ValueError(f"train.cuda_graph: batch keys {sorted(nb)} differ from the captured {sorted(self._static)}")
        for k, v in nb.items():
            held = self._static[k]
            if isinstance(v, torch.Tensor):
                if v.shape != held.shape or v.dtype != held.dtype:
                    raise ValueError(f"train.cuda_graph: batch '{k}' is {tuple(v.shape)} {v.dtype}, the captured step "
                                     f"took {tuple(held.shape)} {held.dtype} (shapes must stay fixed)")
                held.copy_(v, non_blocking=True)
            elif v != held:
                raise ValueError(f"train.cuda_graph: batch '{k}' changed from {held!r} to {v!r}")
