"""``fbi_learn.step``: fit's training step, eager (bitwise the loop it replaced) and as a CUDA graph."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from fbi_learn.config import TrainConfig, make_config
from fbi_learn.generative import make_targets
from fbi_learn.step import SEED_STRIDE, EmaUpdate, TrainStep, graphs, make_optimizer, set_graph_mode
from fbi_learn.train import batch_indices, build_model, lr_factor, model_dims

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="a CUDA graph needs a GPU (the GPU suite runs it)")


def _setup(tiny_batch, overrides, model_name, device="cpu"):
    store, ds, norm, _ = tiny_batch
    cfg = make_config(None, overrides, model=model_name)
    torch.manual_seed(0)
    model = build_model(cfg, model_dims(cfg, store.arrays), norm).to(device)
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = make_optimizer(model, cfg.train)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(cfg.train, s))
    batches = [model.preprocess(ds.batch(batch_indices(len(ds), cfg.train.batch_size, cfg.seed, s)), torch.device(device))
               for s in range(8)]
    return cfg, model, ema, opt, sched, batches


def _state(model, ema) -> list[torch.Tensor]:
    return [p.detach().cpu() for p in [*model.parameters(), *ema.parameters()]]


@pytest.mark.parametrize("model_name", ["policy", "flow2tactile"])
def test_eager_step_is_bitwise_the_loop_fit_ran_before(tiny_batch, tiny_overrides, model_name):
    """The loop of ``fit`` as it was written inline (before ``TrainStep``), against ``TrainStep``: same weights,
    EMA and losses, bit for bit, over steps whose learning rate and EMA decay change."""
    overrides = tiny_overrides + ["train.warmup_steps=3"]
    cfg, model, ema, opt, sched, batches = _setup(tiny_batch, overrides, model_name)
    ref_cfg, ref, ref_ema, ref_opt, ref_sched, _ = _setup(tiny_batch, overrides, model_name)
    tc = cfg.train
    ema_update, params = EmaUpdate(ref_ema, ref), list(ref.parameters())
    train_step = TrainStep(model, ema, model.compute_loss, opt, cfg, torch.device("cpu"))
    for step, nb in enumerate(batches[:5]):
        gen = torch.Generator().manual_seed(cfg.seed * SEED_STRIDE + step + (1 << 40))
        ref_nb = dict(nb)  # the model caches parts of its forward in the batch
        targets = make_targets(ref_ema if ref_cfg.gen.targets_from_ema else ref, ref_nb, ref_cfg.gen, gen, None,
                               tc.batch_size)
        losses = ref.compute_loss(ref_nb, targets)
        ref_opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        nn.utils.clip_grad_norm_(params, tc.grad_clip)
        ref_opt.step()
        ref_sched.step()
        ema_update(min(tc.ema_decay, (1 + step) / (10 + step)))

        out = train_step(step, nb)
        sched.step()
        assert torch.equal(out["loss"], losses["loss"]), step
    assert all(torch.equal(a, b) for a, b in zip(_state(model, ema), _state(ref, ref_ema)))
    assert bool(train_step.finite) and train_step.graph_error is None
    assert not all(torch.equal(a, b) for a, b in zip(_state(model, ema), _state(*_setup(tiny_batch, overrides, model_name)[1:3])))


def test_graph_mode_is_gpu_only_and_the_optimiser_switches_both_ways():
    assert not graphs(TrainConfig(cuda_graph=True), torch.device("cpu"))
    assert graphs(TrainConfig(cuda_graph=True), torch.device("cuda"))
    assert not graphs(TrainConfig(), torch.device("cuda"))
    model = nn.Linear(3, 2)
    opt = make_optimizer(model, TrainConfig(lr=2e-3))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5)
    set_graph_mode(opt, True)  # after the scheduler: its base rate stays a float
    group = opt.param_groups[0]
    assert isinstance(group["lr"], torch.Tensor) and float(group["lr"]) == pytest.approx(1e-3) and group["capturable"]
    sched.step()  # fills the tensor in place (what a captured step reads)
    lr = group["lr"]
    assert float(lr) == pytest.approx(1e-3) and sched.base_lrs == [2e-3]
    saved = opt.state_dict()
    other = make_optimizer(nn.Linear(3, 2), TrainConfig())
    other.load_state_dict(saved)  # a run saved in graph mode, resumed without it
    set_graph_mode(other, False)
    assert other.param_groups[0]["lr"] == pytest.approx(1e-3) and not other.param_groups[0]["capturable"]
    assert isinstance(other.param_groups[0]["lr"], float)


@cuda
@pytest.mark.parametrize("model_name", ["policy", "flow2tactile"])
def test_cuda_graph_step_follows_the_eager_step(tiny_batch, tiny_overrides, model_name):
    """Eight steps captured once and replayed, against eight eager steps from the same weights: the same
    losses and weights to float rounding, and a step that changes the weights."""
    dev = torch.device("cuda")
    overrides = tiny_overrides + ["train.warmup_steps=3", "train.cuda_graph=true"]
    runs = {}
    for graph in (False, True):
        cfg, model, ema, opt, sched, batches = _setup(tiny_batch, overrides, model_name, "cuda")
        set_graph_mode(opt, graph)
        train_step = TrainStep(model, ema, model.compute_loss, opt, cfg, dev, None, graph)
        losses = []
        for step, nb in enumerate(batches):
            losses.append(float(train_step(step, nb)["loss"].detach()))
            sched.step()
        if graph:
            assert train_step._captured is not None, train_step.graph_error
        runs[graph] = losses, _state(model, ema)
    np.testing.assert_allclose(runs[True][0], runs[False][0], rtol=1e-3)
    # Adam moves a weight whose gradient is near zero by about its sign, which rounding can flip: compare the
    # updates as a whole (direction and size) rather than weight by weight
    initial = torch.cat([p.flatten() for p in _state(*_setup(tiny_batch, overrides, model_name, "cuda")[1:3])])
    graph, eager = (torch.cat([p.flatten() for p in runs[g][1]]) - initial for g in (True, False))
    assert eager.abs().max() > 1e-4  # the steps moved the weights
    assert torch.nn.functional.cosine_similarity(graph, eager, dim=0) > 0.999
    assert (graph - eager).norm() < 0.03 * eager.norm()


def test_ema_update_with_a_tensor_weight_is_the_lerp():
    """The captured step's EMA update (a device-tensor weight) against the eager one (a float): float rounding."""
    torch.manual_seed(0)
    model, ema = nn.Linear(4, 3), nn.Linear(4, 3)
    other = copy.deepcopy(ema)
    EmaUpdate(ema, model)(0.9)
    EmaUpdate(other, model).lerp(torch.tensor(0.1))
    assert all(torch.allclose(a, b, rtol=1e-6, atol=1e-7) for a, b in zip(ema.parameters(), other.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(ema.parameters(), nn.Linear(4, 3).parameters()))
