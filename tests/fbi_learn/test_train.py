import csv
import json

import numpy as np
import pytest
import torch

from fbi_learn.config import make_config
from fbi_learn.generative import make_targets
from fbi_learn.train import batch_indices, build_model, load_run, model_dims, save_model


def _train_losses(run):
    rows = list(csv.DictReader(open(run / "log.csv")))
    return [float(r["value"]) for r in rows if r["split"] == "train" and r["name"] == "loss"]


@pytest.mark.parametrize("fixture", ["policy_run", "f2t_run"])
def test_loss_decreases_over_a_few_dozen_steps(request, fixture, tiny_batch):
    run = request.getfixturevalue(fixture)
    assert len(_train_losses(run)) == 8  # 40 steps, logged every 5
    trained, cfg, meta = load_run(run, weights="online")
    torch.manual_seed(cfg.seed)  # fit initialises from this seed: the weights at step 0
    initial = build_model(cfg, meta["dims"], trained.normalizer)
    batch = tiny_batch[1].batch(np.arange(0, 150, 2))  # fixed windows, fixed noise

    def loss(model):
        nb = model.preprocess(batch)
        return float(np.mean([model.compute_loss(nb, make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(s)))
                              ["loss"] for s in range(3)]))

    with torch.no_grad():
        assert loss(trained) < 0.9 * loss(initial)  # fixed windows and noise: the drop is real


def test_run_dir_holds_json_config_state_dicts_and_logs(policy_run):
    for name in ("config.json", "normalizer.json", "meta.json", "checkpoint.pt", "model.pt", "log.csv"):
        assert (policy_run / name).is_file(), name
    assert list((policy_run / "tb").iterdir())  # TensorBoard events
    state = torch.load(policy_run / "model.pt", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    meta = json.loads((policy_run / "meta.json").read_text())
    assert not set(meta["train_episodes"]) & set(meta["val_episodes"])
    rows = list(csv.DictReader(open(policy_run / "log.csv")))
    assert any(r["split"] == "val" and r["name"] == "action_mse" for r in rows)


def test_save_load_gives_identical_predictions(tiny_batch, tiny_overrides, tmp_path):
    store, _, norm, batch = tiny_batch
    for model_name in ("policy", "flow2tactile"):
        cfg = make_config(None, tiny_overrides, model=model_name)
        torch.manual_seed(1)
        model = build_model(cfg, model_dims(cfg, store.arrays), norm).eval()
        meta = {"dims": model.dims, "data": str(store.path), "train_episodes": [], "val_episodes": []}
        save_model(tmp_path / model_name, model, cfg, meta)
        loaded, cfg2, _ = load_run(tmp_path / model_name)
        assert cfg2 == cfg
        if model_name == "policy":
            a = model.predict_action(batch, torch.Generator().manual_seed(3))["action_pred"]
            b = loaded.predict_action(batch, torch.Generator().manual_seed(3))["action_pred"]
        else:
            a = model.predict_tactile(batch, torch.Generator().manual_seed(3))
            b = loaded.predict_tactile(batch, torch.Generator().manual_seed(3))
        assert torch.equal(a, b)


def test_resume_continues_exactly_and_same_seed_is_deterministic(tiny_store, tmp_path, fit_tiny):
    from fbi_learn.train import fit

    extra = ["train.ckpt_every=6"]
    full = fit_tiny(tiny_store, tmp_path / "full", "policy", 12, extra)
    half = fit_tiny(tiny_store, tmp_path / "half", "policy", 6, extra)
    cfg = make_config(half / "config.json", ["train.steps=12"])
    fit(tiny_store, half, cfg, resume=True, progress=False)
    a = torch.load(full / "model.pt", weights_only=True)
    b = torch.load(half / "model.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="already holds a run"):
        fit(tiny_store, full, cfg, progress=False)
    with pytest.raises(ValueError, match="section 'policy'"):
        fit(tiny_store, half, make_config(half / "config.json", ["policy.fusion=mlp"]), resume=True, progress=False)


def test_episodes_limit_and_batch_stream():
    idx = np.concatenate([batch_indices(10, 4, seed=0, step=s) for s in range(5)])
    assert len(idx) == 20
    assert sorted(idx[:10]) == list(range(10)) and sorted(idx[10:20]) == list(range(10))  # epoch permutations
    assert np.array_equal(batch_indices(10, 4, 0, 3), batch_indices(10, 4, 0, 3))


def test_episodes_flag_limits_training_episodes(tiny_store, tmp_path, fit_tiny):
    run = fit_tiny(tiny_store, tmp_path / "two", "policy", 2, ["data.episodes=2"])
    meta = json.loads((run / "meta.json").read_text())
    assert len(meta["train_episodes"]) == 2 and meta["n_train_windows"] == 2 * 29
    with pytest.raises(ValueError, match="only 6 training episodes"):
        fit_tiny(tiny_store, tmp_path / "many", "policy", 2, ["data.episodes=50"])


def test_fits_fused_optimiser_is_the_per_tensor_loop_and_its_ema_update_bitwise(tiny_batch, tiny_overrides):
    import copy

    from fbi_learn.step import EmaUpdate, make_optimizer

    store, _, norm, _ = tiny_batch
    cfg = make_config(None, tiny_overrides, model="flow2tactile")
    torch.manual_seed(0)
    fast = build_model(cfg, model_dims(cfg, store.arrays), norm)
    loop, ema_fast = copy.deepcopy(fast), copy.deepcopy(fast).requires_grad_(False)
    ema_loop = copy.deepcopy(ema_fast)
    ema_update = EmaUpdate(ema_fast, fast)
    opt_fast = make_optimizer(fast, cfg.train)
    opt_loop = torch.optim.AdamW(loop.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay, foreach=False)
    gen = torch.Generator().manual_seed(1)
    for step in range(4):
        for p, q in zip(fast.parameters(), loop.parameters()):
            p.grad = torch.randn(p.shape, generator=gen)
            q.grad = p.grad.clone()
        opt_fast.step()
        opt_loop.step()
        decay = min(cfg.train.ema_decay, (1 + step) / (10 + step))
        ema_update(decay)
        with torch.no_grad():
            for pe, p in zip(ema_loop.parameters(), loop.parameters()):
                pe.lerp_(p, 1.0 - decay)
    # the fused kernel's arithmetic is AdamW's in another order: the same to float rounding, not bitwise
    assert all(torch.allclose(p, q, rtol=1e-6, atol=1e-9) for p, q in zip(fast.parameters(), loop.parameters()))
    assert not all(torch.equal(p, q) for p, q in zip(loop.parameters(), build_model(
        cfg, model_dims(cfg, store.arrays), norm).parameters()))  # it did step
    with torch.no_grad():  # the EMA update from the same weights: bitwise the loop's
        for p, q in zip(loop.parameters(), fast.parameters()):
            p.copy_(q)
        for pe, p in zip(ema_loop.parameters(), ema_fast.parameters()):
            pe.copy_(p)
        ema_update(0.9)
        for pe, p in zip(ema_loop.parameters(), loop.parameters()):
            pe.lerp_(p, 0.1)
    assert all(torch.equal(p, q) for p, q in zip(ema_fast.parameters(), ema_loop.parameters()))
    assert not all(torch.equal(p, q) for p, q in zip(ema_fast.parameters(), fast.parameters()))  # it did average


def test_prefetched_makes_the_next_batch_in_a_thread_while_this_one_trains():
    import threading

    from fbi_learn.train import prefetched

    made, next_started = [], threading.Event()

    def make(step):
        made.append((step, threading.current_thread().name))
        if step == 1:
            next_started.set()
        return {"x": torch.full((2,), float(step))}

    batches = prefetched(make, range(4), torch.device("cpu"))
    first = next(batches)
    assert next_started.wait(10)  # step 1 is being made while the caller holds step 0
    rest = list(batches)
    assert [float(b["x"][0]) for b in [first, *rest]] == [0.0, 1.0, 2.0, 3.0]
    assert [s for s, _ in made] == [0, 1, 2, 3]  # in order, each once, none past the end
    assert all(name.startswith("fbi-batch") for _, name in made)
    inline = []
    assert [float(b["x"][0]) for b in prefetched(lambda s: inline.append(s) or {"x": torch.full((2,), float(s))},
                                                 range(3), torch.device("cpu"), ahead=False)] == [0.0, 1.0, 2.0]
    assert inline == [0, 1, 2]


def test_prefetched_raises_the_threads_error_and_stops_when_closed():
    from fbi_learn.train import prefetched

    def make(step):
        if step == 2:
            raise ValueError("dataset x.zarr: 'data/point_cloud' is not finite at frame 7")
        return {"x": torch.zeros(1)}

    batches = prefetched(make, range(5), torch.device("cpu"))
    next(batches), next(batches)
    with pytest.raises(ValueError, match="not finite at frame 7"):
        next(batches)
    made = []
    batches = prefetched(lambda s: made.append(s) or {"x": torch.zeros(1)}, range(100), torch.device("cpu"))
    next(batches)
    batches.close()  # waits for the batch being made, starts no other
    assert made == [0, 1]


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="the side stream needs a GPU"))])
def test_prefetched_real_batches_with_the_neighbour_cache_are_the_inline_ones(tiny_batch, tiny_overrides, device):
    from fbi_learn.config import TrainConfig
    from fbi_learn.dataset import WindowDataset
    from fbi_learn.flow2tactile import cache_neighbours
    from fbi_learn.train import prefetched, prefetches

    store, _, norm, _ = tiny_batch
    ds = WindowDataset(store, np.arange(6), horizon=16)  # its own: the session's dataset keeps no cache
    cfg = make_config(None, tiny_overrides, model="flow2tactile")
    dev = torch.device(device)
    model = build_model(cfg, model_dims(cfg, store.arrays), norm).to(dev)
    batches = {}
    for ahead in (True, False):
        cache_neighbours(model, ds)  # filled afresh, by the thread in the first pass
        make = lambda s: model.preprocess(ds.batch(batch_indices(len(ds), 8, 0, s)), dev)  # noqa: E731
        # on a GPU each batch is used on the training stream as it will be: a kernel that reads it
        batches[ahead] = [{k: v * 1 for k, v in nb.items()} for nb in prefetched(make, range(5), dev, ahead)]
    assert "nn_flow" in batches[True][0]
    for a, b in zip(batches[True], batches[False]):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert prefetches(TrainConfig(), torch.device("cuda")) and not prefetches(TrainConfig(), torch.device("cpu"))
    assert not prefetches(TrainConfig(prefetch=False), torch.device("cuda"))


@pytest.mark.parametrize("model_name", ["flow2tactile", "policy"])
def test_a_step_under_bfloat16_autocast_is_near_its_float32_step(tiny_batch, tiny_overrides, model_name):
    """``train.precision="bf16"`` autocasts the forward on a GPU; the CPU's autocast puts the same products
    in bfloat16, so every part of a step must take them (the solves and the rigid geometry stay float32)."""
    store, _, norm, raw = tiny_batch
    cfg = make_config(None, tiny_overrides, model=model_name)
    torch.manual_seed(0)
    model = build_model(cfg, model_dims(cfg, store.arrays), norm)
    loss, grads = {}, {}
    for bf16 in (False, True):
        nb = model.preprocess(raw)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            targets = make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(3))
            out = model.compute_loss(nb, targets)["loss"]
        model.zero_grad(set_to_none=True)
        out.backward()
        loss[bf16] = float(out.detach())
        grads[bf16] = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
    assert loss[True] != loss[False]  # bfloat16 products did run
    assert abs(loss[True] - loss[False]) < 0.05 * abs(loss[False])
    assert grads[True].dtype == torch.float32 and len(grads[True]) == len(grads[False])
    assert torch.nn.functional.cosine_similarity(grads[True], grads[False], dim=0) > 0.98


def test_precision_switches_act_on_a_gpu_only_and_put_torch_back():
    from fbi_learn.config import TrainConfig
    from fbi_learn.step import autocast
    from fbi_learn.train import matmul_precision

    assert torch.get_float32_matmul_precision() == "highest"
    with matmul_precision(TrainConfig(precision="tf32"), torch.device("cpu")):
        assert torch.get_float32_matmul_precision() == "highest"
    with matmul_precision(TrainConfig(precision="tf32"), torch.device("cuda")):  # the flag needs no GPU to be set
        assert torch.get_float32_matmul_precision() == "high"
    assert torch.get_float32_matmul_precision() == "highest"
    with matmul_precision(TrainConfig(precision="bf16"), torch.device("cuda")):
        assert torch.get_float32_matmul_precision() == "highest"
    assert not autocast(TrainConfig(precision="bf16"), torch.device("cpu"))._enabled
    assert not autocast(TrainConfig(), torch.device("cpu"))._enabled
    with pytest.raises(ValueError, match="train.precision"):
        TrainConfig(precision="fp16")


@pytest.mark.parametrize("model_name,device", [("policy", "cpu"), pytest.param("flow2tactile", "cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="compiling Flow2Tactile takes a minute on a CPU; the GPU suite runs it"))])
def test_compiled_parts_give_the_eager_loss_and_gradients(tiny_batch, tiny_overrides, model_name, device):
    """``train.compile`` in place: the same state_dict keys, the same loss and gradients to float rounding."""
    import copy

    from fbi_learn.train import compile_parts

    store, _, norm, raw = tiny_batch
    cfg = make_config(None, tiny_overrides + ["train.compile=true"], model=model_name)
    torch.manual_seed(0)
    eager = build_model(cfg, model_dims(cfg, store.arrays), norm).to(device)
    compiled = copy.deepcopy(eager)
    compile_parts(compiled, cfg.train)
    compile_parts(eager, make_config(None, tiny_overrides, model=model_name).train)  # train.compile off: as it was
    parts = [getattr(compiled, n) for n in compiled.COMPILED_PARTS if getattr(compiled, n) is not None]
    assert parts and all(p._compiled_call_impl is not None for p in parts)
    assert eager.unet._compiled_call_impl is None if model_name == "policy" else eager.flow._compiled_call_impl is None
    assert list(compiled.state_dict()) == list(eager.state_dict())  # checkpoints load into an uncompiled model
    out = {}
    for name, m in (("eager", eager), ("compiled", compiled)):
        nb = m.preprocess(raw, torch.device(device))
        loss = m.compute_loss(nb, make_targets(m, nb, cfg.gen, torch.Generator(device).manual_seed(3)))["loss"]
        loss.backward()
        out[name] = loss.detach(), torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None])
    assert torch.allclose(out["eager"][0], out["compiled"][0], rtol=1e-5)
    assert torch.allclose(out["eager"][1], out["compiled"][1], rtol=1e-4, atol=1e-6)
    assert out["eager"][1].abs().max() > 1e-3


def test_lr_schedules_warm_up_then_hold_or_follow_half_a_cosine_to_zero():
    import math

    from fbi_learn.config import TrainConfig
    from fbi_learn.train import lr_factor

    for warmup in (0, 1, 5, 100):
        tc = TrainConfig(steps=300, warmup_steps=warmup)
        assert [lr_factor(tc, s) for s in range(300)] == [min(1.0, (s + 1) / max(warmup, 1)) for s in range(300)]
    tc = TrainConfig(steps=110, warmup_steps=10, lr_schedule="cosine")
    f = [lr_factor(tc, s) for s in range(110)]
    assert f[:9] == [(s + 1) / 10 for s in range(9)] and f[9] == 1.0
    assert all(a > b for a, b in zip(f[9:], f[10:])) and f[-1] == 0.0
    assert f[59] == 0.5 and math.isclose(f[34], 0.5 * (1 + math.cos(math.pi * 0.25)))
    with pytest.raises(ValueError, match="train.lr_schedule"):
        TrainConfig(lr_schedule="linear")


def test_a_cpu_fit_with_a_gpu_precision_says_so_and_trains_as_float32(tiny_store, tmp_path, fit_tiny, capsys):
    runs = {p: fit_tiny(tiny_store, tmp_path / p, "policy", 3, [f"train.precision={p}"]) for p in ("fp32", "bf16")}
    assert "train.precision=bf16 acts on a GPU only; this cpu run computes in float32" in capsys.readouterr().out
    a, b = (torch.load(runs[p] / "model.pt", weights_only=True) for p in ("fp32", "bf16"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
