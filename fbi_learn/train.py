"""One trainer for every model and objective: ``fit`` writes a self-contained run directory.

Run directory layout::

    fbi-learn-run.json  the marker that tells a run of this toolkit from a folder that holds a config.json
    config.json       RunConfig (JSON)
    normalizer.json   min/max statistics of the training split
    meta.json         network dims, data path, train / val episodes
    checkpoint.pt     state_dicts of model, EMA, optimiser, scheduler + step (for --resume)
    model.pt          EMA weights (state_dict) used by eval and bench
    calibration.json  Flow2Tactile (``flow2tactile.calibrate``): contact thresholds chosen on the training episodes
    log.csv           step, split, name, value
    tb/               TensorBoard events

Under torchrun the run is data-parallel (``fbi_learn.distributed``); rank 0 alone writes the directory.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import json
import math
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from . import distributed
from .checkpoint import load_state, load_weights
from .config import RunConfig, TrainConfig
from .dataset import WindowDataset, fit_normalizer, open_store, required_keys, split_episodes
from .flow2tactile import Flow2Tactile, cache_neighbours, calibrate_thresholds, flow2tactile_dims
from .generative import make_targets
from .normalize import MinMaxNormalizer
from .policy import VisuotactilePolicy, cache_object_goal, policy_dims
from .step import GRAPH_WARMUP, SEED_STRIDE, TrainStep, graphs, make_optimizer, set_graph_mode

#: written into every run directory: only a folder holding it is taken for a run (resumed, written into)
RUN_MARKER = "fbi-learn-run.json"
#: the train.* fields a resumed run may change: how long it runs and how often it logs, validates and saves.
#: The others shape the optimisation from the checkpoint on, and the checkpoint's optimiser and scheduler
#: state carries the learning rate and schedule: a change there would be recorded but not take effect.
RESUMABLE_TRAIN_FIELDS = ("steps", "log_every", "val_every", "val_batches", "ckpt_every", "prefetch", "compile")
#: meta.json fields that a resumed run's --data must give again
_RESUMED_META = ("data", "train_episodes", "val_episodes", "shapes", "dims")


def is_run(run: Path) -> bool:
    """Whether the directory ``run`` holds this toolkit's run marker."""
    try:
        return json.loads((run / RUN_MARKER).read_text()).get("format") == "fbi-learn-run"
    except (OSError, ValueError, AttributeError):
        return False


def require_run(run: Path) -> None:
    """ValueError unless ``run`` is a run directory of ``fit`` (its marker, not merely a config.json)."""
    if not is_run(run):
        held = ", ".join(sorted(p.name for p in run.iterdir())[:5]) if run.is_dir() else "nothing"
        raise ValueError(f"{run}: is not an fbi-learn run (it has no {RUN_MARKER}, it holds {held or 'nothing'}); "
                         "--resume takes the --out of an earlier fit")


def resolve_device(device: str) -> torch.device:
    """``cpu`` or ``cuda``; ValueError when CUDA is asked for but absent."""
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but CUDA is not available on this machine")
    return torch.device(device)


def build_model(cfg: RunConfig, dims: dict[str, int], normalizer: MinMaxNormalizer) -> nn.Module:
    """The network of ``cfg.model`` with the given dims (initialised from torch's global RNG)."""
    if cfg.model == "flow2tactile":
        return Flow2Tactile(cfg.flow2tactile, cfg.gen, dims, normalizer)
    return VisuotactilePolicy(cfg.policy, cfg.gen, dims, normalizer)


def model_dims(cfg: RunConfig, arrays: dict[str, np.ndarray]) -> dict[str, int]:
    if cfg.model == "flow2tactile":
        return flow2tactile_dims(arrays)
    return policy_dims(arrays, cfg.policy, cfg.data.horizon, cfg.data.n_action_steps)


def load_run(run_dir: str | Path, device: str | torch.device = "cpu", weights: str = "ema"
             ) -> tuple[nn.Module, RunConfig, dict[str, Any]]:
    """(model, config, meta) of a run directory; ``weights`` = ``ema`` (model.pt) or ``online``."""
    run = Path(run_dir)
    if not (run / "config.json").exists() or not (run / "model.pt").exists():
        raise ValueError(f"{run} is not a finished fbi-learn run (config.json / model.pt missing)")
    cfg = RunConfig.load(run / "config.json")
    meta = json.loads((run / "meta.json").read_text())
    norm = MinMaxNormalizer.load(run / "normalizer.json")
    model = build_model(cfg, meta["dims"], norm)
    file = run / ("model.pt" if weights == "ema" else "checkpoint.pt")
    state = load_weights(file) if weights == "ema" else load_weights(file, ("model",))["model"]
    load_state(model, state, file)
    if cfg.model == "flow2tactile" and (run / "calibration.json").exists():
        model.thresholds.update(json.loads((run / "calibration.json").read_text())["threshold"])
        model.calibrated = True
    return model.to(device).eval(), cfg, meta


def batch_indices(n: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    """Indices of the batch at ``step``: a slice of an endless stream of seeded epoch permutations."""
    lo, hi = step * batch_size, (step + 1) * batch_size
    perms = [np.random.default_rng(seed * SEED_STRIDE + e).permutation(n) for e in range(lo // n, (hi - 1) // n + 1)]
    stream = np.concatenate(perms)
    return stream[lo - (lo // n) * n: hi - (lo // n) * n]


def prefetched(make: Callable[[int], dict[str, Any]], steps: Iterable[int], device: torch.device,
               ahead: bool = True) -> Iterator[dict[str, Any]]:
    """``make(step)`` (a preprocessed batch on ``device``) for each of ``steps``; with ``ahead``, the next one
    is made by one background thread while the caller trains on this one.

    Making a batch is numpy gathers and a host-to-device copy (on an H100, 23 ms of a 108 ms Flow2Tactile
    step at batch 128, which the GPU spent idle); numpy and the copy release the GIL. On a GPU the
    thread works on its own stream and the caller's stream waits for it, so the batch is complete
    before any kernel reads it, and its memory is not reused while the caller's stream may still.
    The batches are the same with or without the thread: a batch is a function of its step."""
    cuda = device.type == "cuda"
    side = torch.cuda.Stream(device) if cuda and ahead else None

    def made(step: int) -> tuple[dict[str, Any], Any]:
        if side is None:
            return make(step), None
        with torch.cuda.stream(side):
            nb = make(step)
            done = torch.cuda.Event()
            done.record(side)
        return nb, done

    def used(nb: dict[str, Any], done: Any) -> dict[str, Any]:
        if done is not None:
            main = torch.cuda.current_stream(device)
            main.wait_event(done)
            for v in nb.values():
                if isinstance(v, torch.Tensor) and v.device.type == "cuda":
                    v.record_stream(main)
        return nb

    it = iter(steps)
    if not ahead:
        for step in it:
            yield make(step)
        return
    with ThreadPoolExecutor(1, thread_name_prefix="fbi-batch") as pool:
        step = next(it, None)
        pending = pool.submit(made, step) if step is not None else None
        while pending is not None:
            nb, done = pending.result()
            step = next(it, None)
            pending = pool.submit(made, step) if step is not None else None
            yield used(nb, done)


def prefetches(tc: TrainConfig, device: torch.device) -> bool:
    """Whether ``fit`` makes its batches ahead in a thread (``train.prefetch``, on a GPU only)."""
    return tc.prefetch and device.type == "cuda"


@contextlib.contextmanager
def matmul_precision(tc: TrainConfig, device: torch.device) -> Iterator[None]:
    """TF32 float32 matrix products inside the block where ``train.precision`` is "tf32" on a GPU (torch's
    setting is process-wide, so the one before is put back after). Convolutions take TF32 on a GPU by
    torch's default whatever this says."""
    if tc.precision != "tf32" or device.type != "cuda":
        yield
        return
    before = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("high")
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(before)


def compile_parts(model: nn.Module, tc: TrainConfig) -> None:
    """With ``train.compile``, compile each of ``model.COMPILED_PARTS`` in place (``nn.Module.compile``:
    the parameters and the state_dict stay as they are). The parts that launch Warp kernels (rigid fit,
    ICP) are not among them."""
    if tc.compile:
        for name in model.COMPILED_PARTS:
            part = getattr(model, name)
            if part is not None:
                part.compile()


def _generator(device: torch.device, seed: int) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed)


def lr_factor(tc: TrainConfig, step: int) -> float:
    """The learning rate of ``step`` (0-based) over ``train.lr``: a linear warm-up, then ``train.lr_schedule``."""
    if step + 1 < tc.warmup_steps:
        return (step + 1) / tc.warmup_steps
    if tc.lr_schedule == "constant":
        return 1.0
    done = (step + 1 - tc.warmup_steps) / max(tc.steps - tc.warmup_steps, 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(done, 1.0)))


class _Logger:
    """Long-format CSV (step, split, name, value) plus TensorBoard scalars."""

    def __init__(self, run: Path, resume: bool):
        from torch.utils.tensorboard import SummaryWriter  # imported late: it is slow to load

        path = run / "log.csv"
        new = not (resume and path.exists())
        self.file = open(path, "w" if new else "a", newline="")
        self.csv = csv.writer(self.file)
        if new:
            self.csv.writerow(["step", "split", "name", "value"])
        self.tb = SummaryWriter(str(run / "tb"))

    def log(self, step: int, split: str, values: dict[str, float]) -> None:
        for k, v in values.items():
            self.csv.writerow([step, split, k, f"{v:.6g}"])
            self.tb.add_scalar(f"{split}/{k}", v, step)
        self.file.flush()

    def close(self) -> None:
        self.file.close()
        self.tb.close()


class NonFiniteLoss(ValueError):
    """The training loss became NaN or infinite; the run stopped with its last good checkpoint."""


class FitInterrupted(KeyboardInterrupt):
    """Ctrl-C during ``fit``; the message says which checkpoint was kept and how to resume."""


def _kept(run: Path, last_ckpt: int | None) -> str:
    if last_ckpt is None:
        return f"no checkpoint was written yet, {run} holds none"
    return f"kept {run}/checkpoint.pt of step {last_ckpt}"


def fit(data: str | Path, out: str | Path, cfg: RunConfig, resume: bool = False, device: str = "cpu",
        progress: bool = True) -> Path:
    """Train ``cfg.model`` on the store ``data``; write (or continue, with ``resume``) the run ``out``.

    Deterministic for ``cfg.seed`` on a given device: batches and noise are functions of
    (seed, step), so a resumed run continues exactly where it stopped. Under torchrun each process
    trains on its rows of every batch (``fbi_learn.distributed``), and the run is the same. A loss
    that turns non-finite stops the run (:class:`NonFiniteLoss`) before it is checkpointed, so the
    last checkpoint is good.
    """
    run = Path(out)
    if run.exists() and not run.is_dir():
        raise ValueError(f"{run}: exists and is not a directory; --out takes a run directory")
    if run.is_dir() and any(run.iterdir()) and not is_run(run):
        held = ", ".join(sorted(p.name for p in run.iterdir())[:5])
        raise ValueError(f"{run}: exists and is not an fbi-learn run (it holds {held}); choose another --out")
    ctx = distributed.setup(resolve_device(device))
    try:
        with matmul_precision(cfg.train, ctx.device):
            return _fit(data, run, cfg, resume, ctx, progress)
    finally:
        ctx.close()


def _fit(data: str | Path, run: Path, cfg: RunConfig, resume: bool, ctx: distributed.DistContext,
         progress: bool) -> Path:
    dev = ctx.device
    if resume:
        require_run(run)
        if not (run / "checkpoint.pt").exists():
            raise ValueError(f"--resume: {run} holds no checkpoint.pt")
        stored = RunConfig.load(run / "config.json").to_dict()
        changed = [k for k, v in cfg.to_dict().items() if k != "train" and v != stored[k]]
        if changed:
            raise ValueError(f"--resume: config section '{changed[0]}' differs from {run}/config.json; "
                             f"only train.{', train.'.join(RESUMABLE_TRAIN_FIELDS)} may change when resuming")
        new_train = cfg.to_dict()["train"]
        fixed = [k for k, v in stored["train"].items() if k not in RESUMABLE_TRAIN_FIELDS and new_train.get(k) != v]
        if fixed:
            raise ValueError(f"--resume: train.{fixed[0]} is {new_train.get(fixed[0])!r} here and {stored['train'][fixed[0]]!r} "
                             f"in {run}/config.json; the checkpoint's optimiser and schedule carry it, so it cannot "
                             f"change when resuming (only train.{', train.'.join(RESUMABLE_TRAIN_FIELDS)} may)")
    elif (run / "checkpoint.pt").exists():
        raise ValueError(f"{run} already holds a run; pass --resume or choose another --out")
    poses = cfg.model == "policy" and cfg.policy.object_goal_truth
    store = open_store(data, required_keys(cfg.model, cfg.policy.tactile, cfg.segment_needed, poses))
    train_eps, val_eps = split_episodes(store.n_episodes, cfg.data.val_fraction, cfg.seed)
    if cfg.data.episodes is not None:
        if cfg.data.episodes > len(train_eps):
            raise ValueError(f"--episodes {cfg.data.episodes}: dataset {data} has only {len(train_eps)} training episodes")
        train_eps = train_eps[: cfg.data.episodes]
    train_ds = WindowDataset(store, train_eps, cfg.data.horizon)
    val_ds = WindowDataset(store, val_eps, cfg.data.horizon)
    norm = MinMaxNormalizer.load(run / "normalizer.json") if resume else fit_normalizer(train_ds)
    dims = model_dims(cfg, store.arrays)
    meta = {"dims": dims, "data": str(Path(data).resolve()), "train_episodes": train_eps.tolist(),
            "val_episodes": val_eps.tolist(), "n_train_windows": len(train_ds), "n_val_windows": len(val_ds),
            "shapes": {k: list(v.shape[1:]) for k, v in store.arrays.items()},
            "layout_name": store.attrs.get("layout_name"), "link_names": store.attrs.get("link_names")}
    if resume:
        _check_same_data(run, meta)
    torch.manual_seed(cfg.seed)
    model = build_model(cfg, dims, norm).to(dev)
    if cfg.model == "flow2tactile" and cfg.flow2tactile.cache_neighbours:  # same indices, searched once per window
        for ds in (train_ds, val_ds):
            cache_neighbours(model, ds)
    # the same ICP fit of a window, made once; a fit on the true motion never reads it (its training and
    # validation preprocess in training mode)
    if cfg.model == "policy" and cfg.policy.object_goal and not cfg.policy.object_goal_truth:
        for ds in (train_ds, val_ds):
            cache_object_goal(ds, dev)
    tc = cfg.train
    rows = ctx.rows(tc.batch_size)
    if ctx.is_main:
        save_run_files(run, cfg, norm, meta)
        if not distributed.exactly_one_process(cfg, ctx.world_size):
            tqdm.write(f"fit: the loss shares of train.batch_size {tc.batch_size} do not split evenly over "
                       f"{ctx.world_size} processes: a correct data-parallel run, but not the one-process run")
        if tc.precision != "fp32" and dev.type != "cuda":
            tqdm.write(f"fit: train.precision={tc.precision} acts on a GPU only; this {dev.type} run computes in float32")
    ctx.barrier()  # the other ranks start once the run directory is there
    ema = copy.deepcopy(model).requires_grad_(False)
    for m in (model, ema):
        compile_parts(m, tc)
    loss_fn = ctx.loss_fn(model)
    opt = make_optimizer(model, tc)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(tc, s))
    start, last_ckpt = 0, None
    if resume:
        file = run / "checkpoint.pt"
        ck = load_weights(file, ("model", "ema", "optim", "sched", "step"), map_location=dev)
        load_state(model, ck["model"], file)
        load_state(ema, ck["ema"], file, "EMA weights")
        load_state(opt, ck["optim"], file, "optimiser state")
        load_state(sched, ck["sched"], file, "scheduler state")
        start = last_ckpt = int(ck["step"])
    set_graph_mode(opt, graphs(tc, dev))
    train_step = TrainStep(model, ema, loss_fn, opt, cfg, dev, rows, graphs(tc, dev))
    logger = _Logger(run, resume) if ctx.is_main else None
    val_idx = np.linspace(0, len(val_ds) - 1, min(len(val_ds), tc.val_batches * tc.batch_size)).astype(np.int64)
    bar = tqdm(range(start, tc.steps), initial=start, total=tc.steps, disable=not (progress and ctx.is_main),
               desc=f"fit {cfg.model}")
    checked = done = start

    def make_batch(step: int) -> dict[str, Any]:
        idx = batch_indices(len(train_ds), tc.batch_size, cfg.seed, step)
        return model.preprocess(train_ds.batch(idx if rows is None else idx[rows]), dev)

    batches = prefetched(make_batch, range(start, tc.steps), dev, prefetches(tc, dev))
    try:
        for step, nb in zip(bar, batches):
            losses = train_step(step, nb)
            sched.step()
            if train_step.graph_error and ctx.is_main and step == start + GRAPH_WARMUP:
                tqdm.write(f"fit: train.cuda_graph: {cfg.model}'s step runs eagerly: {train_step.graph_error}")
            done = step + 1
            if done % tc.log_every == 0 or done % tc.ckpt_every == 0 or done == tc.steps:
                if not ctx.all_true(train_step.finite):  # every rank stops together
                    raise NonFiniteLoss(
                        f"{run}: the training loss became non-finite between steps {checked + 1} and {done}; stopped, "
                        f"{_kept(run, last_ckpt)} (lower train.lr, or check the data with fbi-data verify)")
                checked = done
            if done % tc.log_every == 0 or done == tc.steps:
                vals = ctx.mean({k: float(v.detach()) for k, v in losses.items()})
                vals["lr"] = sched.get_last_lr()[0]
                if ctx.is_main:
                    logger.log(done, "train", vals)
                bar.set_postfix(loss=f"{vals['loss']:.4f}")
            if not ctx.is_main:  # validation, checkpoints and calibration: rank 0's EMA is every rank's
                continue
            if done % tc.val_every == 0 or done == tc.steps:
                logger.log(done, "val", validate(ema, val_ds, val_idx, cfg, dev, tc.batch_size))
            if done % tc.ckpt_every == 0 or done == tc.steps:
                _save(run, model, ema, opt, sched, done)
                last_ckpt = done
        if cfg.model == "flow2tactile" and cfg.flow2tactile.calibrate and ctx.is_main:
            cal = calibrate_thresholds(ema.eval(), train_ds, tc.batch_size, _generator(dev, cfg.seed))
            cal["episodes"] = train_eps.tolist()
            (run / "calibration.json").write_text(json.dumps(cal, indent=1) + "\n")
            logger.log(tc.steps, "calibration", {f"{name}_{src}": v for name in ("threshold", "f1")
                                                 for src, v in cal[name].items()})
    except KeyboardInterrupt:
        if (run / "checkpoint.pt").exists():  # the interrupt may have come inside _save: ask the file
            last_ckpt = int(load_weights(run / "checkpoint.pt", ("step",))["step"])
        how = (f"continue with: fbi-learn fit --data {data} --model {cfg.model} --out {run} --resume"
               if last_ckpt is not None else "rerun without --resume to start again")
        raise FitInterrupted(f"interrupted after step {done}; {_kept(run, last_ckpt)}; {how}") from None
    finally:
        batches.close()  # waits for a batch the thread may still be making
        if logger is not None:
            logger.close()
    ctx.barrier()  # the run is complete when every rank returns
    return run


@torch.no_grad()
def validate(model: nn.Module, ds: WindowDataset, idx: np.ndarray, cfg: RunConfig, dev: torch.device,
             batch_size: int) -> dict[str, float]:
    """Mean loss terms and model metrics over fixed validation windows (fixed noise)."""
    sums: dict[str, float] = {}
    chunks = [idx[i:i + batch_size] for i in range(0, len(idx), batch_size)]
    for i, chunk in enumerate(chunks):
        batch = ds.batch(chunk)
        nb = model.preprocess(batch, dev)
        gen = _generator(dev, cfg.seed + i)
        vals = {k: float(v) for k, v in model.compute_loss(nb, make_targets(model, nb, cfg.gen, gen)).items()}
        vals.update(model.validate(batch, _generator(dev, cfg.seed + i)))
        for k, v in vals.items():
            sums[k] = sums.get(k, 0.0) + v / len(chunks)
    return sums


def _check_same_data(run: Path, meta: dict[str, Any]) -> None:
    """ValueError naming the first meta.json field that this run's --data gives otherwise than the run's own."""
    try:
        stored = json.loads((run / "meta.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"--resume: {run}/meta.json cannot be read ({exc})") from None
    for key in _RESUMED_META:
        if json.loads(json.dumps(meta[key])) != stored.get(key):
            raise ValueError(f"--resume: {key} of --data {meta['data']} differs from the run's ({run}/meta.json: "
                             f"{str(stored.get(key))[:80]}); resume with the data the run trained on")


def save_run_files(run: Path, cfg: RunConfig, norm: MinMaxNormalizer, meta: dict[str, Any]) -> None:
    """The run marker, config.json, normalizer.json and meta.json of a run directory."""
    from fbi_data import __version__

    run.mkdir(parents=True, exist_ok=True)
    (run / RUN_MARKER).write_text(json.dumps({"format": "fbi-learn-run", "toolkit_version": __version__}) + "\n")
    cfg.save(run / "config.json")
    norm.save(run / "normalizer.json")
    (run / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")


def save_model(run: str | Path, model: nn.Module, cfg: RunConfig, meta: dict[str, Any]) -> None:
    """Write a loadable run directory (weights as a state_dict + JSON files) for ``model``."""
    run = Path(run)
    save_run_files(run, cfg, model.normalizer, meta)
    torch.save(model.state_dict(), run / "model.pt")


def _save(run: Path, model: nn.Module, ema: nn.Module, opt: torch.optim.Optimizer, sched: Any, step: int) -> None:
    ck = {"model": model.state_dict(), "ema": ema.state_dict(), "optim": opt.state_dict(),
          "sched": sched.state_dict(), "step": step}
    torch.save(ck, run / "checkpoint.tmp")
    (run / "checkpoint.tmp").replace(run / "checkpoint.pt")
    torch.save(ema.state_dict(), run / "model.tmp")  # as the checkpoint: a kill never leaves half a file
    (run / "model.tmp").replace(run / "model.pt")
