"""Data-parallel ``fit`` under torchrun: one process per device, ``DistributedDataParallel``.

``torchrun --nproc-per-node N -m fbi_learn.cli fit ...`` sets ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK``; :func:`setup` then joins the process group (NCCL on GPUs, gloo on CPUs). Without
them ``fit`` runs in one process, as before.

The same run as one process: each step's global batch (``train.batch_indices``, a function of seed
and step, so of no world size) is split by rows, rank r taking rows r, r + W, r + 2W, ... of it
(:meth:`DistContext.rows`), and the random draws of the step's targets are those of the whole batch,
each rank keeping its rows (``make_targets(rows=...)``). Strided rows give every rank the same share
of each kind of row that a loss averages on its own: the self-consistency rows (the batch's first
``batch_size // gen.bootstrap_every``), the flow-matching rows, and Flow2Tactile's last
``search_on_predicted`` share. When those shares split evenly (``batch_size`` a multiple of
``world_size * gen.bootstrap_every``, and the predicted share of ``world_size``), the mean of the
ranks' losses is the one-process loss and DDP's mean of their gradients its gradient, up to the
order of float sums. The models hold no batch norm and no dropout (their norms are per sample), so
nothing else in a rank's step depends on the other ranks' rows.

Rank 0 alone writes the run directory (config, logs, checkpoints, calibration); the checkpoint
holds the unwrapped model's state, so ``--resume`` works with any world size.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn


@dataclass
class DistContext:
    """This process's place in the run: rank of world_size, on device."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes the run directory."""
        return self.rank == 0

    def rows(self, batch_size: int) -> np.ndarray | None:
        """This rank's rows (sorted) of a global batch of ``batch_size``; None in one process (all rows)."""
        if self.world_size == 1:
            return None
        if batch_size % self.world_size:
            raise ValueError(f"config field 'train.batch_size' ({batch_size}) must be a multiple of the "
                             f"{self.world_size} processes of the run (torchrun --nproc-per-node)")
        return np.arange(self.rank, batch_size, self.world_size)

    def loss_fn(self, model: nn.Module) -> Callable[[dict[str, Any], Any], dict[str, torch.Tensor]]:
        """``model.compute_loss``; with several processes run through DDP's forward, whose backward
        averages the gradients over the ranks (DDP syncs only what runs in its forward)."""
        if self.world_size == 1:
            return model.compute_loss
        device_ids = [self.device.index] if self.device.type == "cuda" else None
        # static graph: the parameters that get no gradient (Flow2Tactile's rigid fits are Warp kernels
        # outside autograd, and some heads are unused by a config) are the same at every step, so DDP
        # finds them once instead of traversing the graph every step (find_unused_parameters)
        return nn.parallel.DistributedDataParallel(_ComputeLoss(model), device_ids=device_ids, static_graph=True)

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """Mean over the ranks of each value (a key some ranks lack, e.g. a loss of rows only some hold,
        is the mean of those that have it)."""
        if self.world_size == 1:
            return values
        gathered: list[dict[str, float]] = [{} for _ in range(self.world_size)]
        dist.all_gather_object(gathered, values)
        keys = dict.fromkeys(k for g in gathered for k in g)
        return {k: float(np.mean([g[k] for g in gathered if k in g])) for k in keys}

    def all_true(self, flag: torch.Tensor) -> bool:
        """Whether the bool tensor ``flag`` holds on every rank (a host sync: call it at log steps only)."""
        if self.world_size == 1:
            return bool(flag)
        t = flag.to(torch.int32).reshape(1)
        dist.all_reduce(t, op=dist.ReduceOp.MIN)
        return bool(t.item())

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()

    def close(self) -> None:
        if self.world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()


class _ComputeLoss(nn.Module):
    """A model's ``compute_loss`` as its forward (what DDP wraps)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, nb: dict[str, Any], targets: Any) -> dict[str, torch.Tensor]:
        return self.model.compute_loss(nb, targets)


def setup(device: torch.device) -> DistContext:
    """The context of this process: under torchrun (``WORLD_SIZE`` > 1) join the process group, NCCL
    on ``cuda`` (each rank on GPU ``LOCAL_RANK``), gloo on ``cpu``; otherwise one process on ``device``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return DistContext(0, 1, device)
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), device)


def exactly_one_process(cfg: Any, world_size: int) -> bool:
    """Whether a run of ``world_size`` processes equals the one-process run (see the module docstring)."""
    b = cfg.train.batch_size
    local = b // world_size
    even = b % world_size == 0
    if cfg.gen.objective == "shortcut":
        even = even and b % (world_size * cfg.gen.bootstrap_every) == 0
    if cfg.model == "flow2tactile":
        share = cfg.flow2tactile.search_on_predicted
        n_pred = round(share * b)
        even = even and n_pred % world_size == 0 and round(share * local) == n_pred // world_size
    return even
