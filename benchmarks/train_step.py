"""Seconds per training step of ``fbi-learn fit``, per model and preset, against named peers.

A step is what ``fbi_learn.train.fit`` does per step (batch, preprocess, self-consistency targets
from the EMA copy, loss, backward, clip, AdamW, EMA update), on a store replayed from
``examples/shadow_cube.h5`` (made once in ``--work``) or ``--data``. Each (source tree, model,
preset) runs in its own process: warm-up steps (with ``flow2tactile.cache_neighbours`` this fills
the per-window cache, timed apart as "cache fill"), then ``--repeats`` timings of ``--steps`` steps
each; the median is reported. ``--peer NAME=DIR`` times the same steps with the ``fbi_learn`` of
another source tree (e.g. ``git archive <commit> fbi_learn fbi_data | tar -x -C DIR``) in the same
run, and the table gives each peer's time over this tree's; ``--rounds N`` runs each tree N times,
interleaved (every other round in reverse order), and reports the median round. The process CPU time
per step is printed beside the wall time: on a shared machine it moves less with the other jobs; so does
the fastest single timing of all rounds, printed below them (this 2-core VM's speed drifted by up to
60 % over minutes with nothing else running, docs/benchmarks.md). ``--side-by-side`` runs the trees'
workers of each round at the same time, one torch thread each, so that the drift reaches them alike and
their ratio holds.
``--trace DIR`` runs three more steps of this tree under ``torch.profiler`` and writes its operator tables;
on a GPU it prints the kernels' time per step beside the wall time (launch-bound or kernel-bound).
``--profile`` adds the step's breakdown (forward time of each part, backward, optimiser, waiting for the
batch); on a GPU it synchronises the device around each part, so its steps are slower than the unprofiled ones.

    python benchmarks/train_step.py                                   # tiny / cpu / default, both models
    python benchmarks/train_step.py --peer before=/tmp/base --presets tiny,cpu --rounds 2
    python benchmarks/train_step.py --peer before=/tmp/base --presets tiny --side-by-side --rounds 3
    python benchmarks/train_step.py --device cuda --presets paper     # H100 goal: >= 20 steps/s
    python benchmarks/train_step.py --presets tiny,benchmarks/presets/tiny_wide.json   # tiny's former widths
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: forward parts timed by --profile (module attribute names of each model; functions of flow2tactile)
PARTS = {"flow2tactile": ("flow.condition", "flow.forward", "segment.forward", "search.forward", "pc_search.forward",
                          "object_motion.forward"),
         "policy": ("state_enc.forward", "point_enc.forward", "tactile_enc.forward", "fusion.forward", "unet.forward")}
F2T_FUNCTIONS = ("rigid_icp", "rigid_fit", "chamfer", "knn")


def make_store(work: Path) -> Path:
    """The example cube rollout (6 episodes x 100 frames) replayed with the defaults, made once."""
    store = work / "shadow_cube.zarr"
    if not (store / "zarr.json").exists() and not (store / ".zgroup").exists():
        from fbi_data.replay import ReplayConfig, replay

        replay(ReplayConfig(traj=REPO / "examples" / "shadow_cube.h5", out=store, progress=False))
    return store


def worker(args: argparse.Namespace) -> dict:
    """Time ``args.steps`` x ``args.repeats`` training steps in this process (fbi_learn from sys.path)."""
    import contextlib
    import copy
    import itertools

    import numpy as np
    import torch
    import warp as wp
    from torch import nn

    import fbi_learn.flow2tactile as f2t_module
    import fbi_learn.train as train_module
    from fbi_learn.config import make_config
    from fbi_learn.dataset import WindowDataset, fit_normalizer, open_store, required_keys, split_episodes
    from fbi_learn.generative import make_targets
    from fbi_learn.train import _generator, batch_indices, build_model, model_dims, resolve_device

    wp.config.log_level = wp.LOG_WARNING
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = make_config(args.preset, args.overrides, model=args.model)
    dev = resolve_device(args.device)
    try:  # the step's machinery (a peer tree may predate the module: then train's, or none)
        import fbi_learn.step as step_module
    except ImportError:
        step_module = None
    lib = step_module or train_module
    amp = getattr(lib, "autocast", lambda tc, d: contextlib.nullcontext())
    if hasattr(train_module, "matmul_precision"):  # train.precision's products for the worker's life, as fit has
        contextlib.ExitStack().enter_context(train_module.matmul_precision(cfg.train, dev))
    store = open_store(args.data, required_keys(cfg.model, cfg.policy.tactile, cfg.flow2tactile.rigid_object_flow))
    train_eps, _ = split_episodes(store.n_episodes, cfg.data.val_fraction, cfg.seed)
    ds = WindowDataset(store, train_eps, cfg.data.horizon)
    norm = fit_normalizer(ds)
    torch.manual_seed(cfg.seed)
    model = build_model(cfg, model_dims(cfg, store.arrays), norm).to(dev)
    ema = copy.deepcopy(model).requires_grad_(False)
    if hasattr(train_module, "compile_parts"):  # train.compile, as fit does
        for m in (model, ema):
            train_module.compile_parts(m, cfg.train)
    if hasattr(lib, "make_optimizer"):  # fit's optimiser (a peer tree may predate the function)
        opt = lib.make_optimizer(model, cfg.train)
    else:
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    params = list(model.parameters())
    if hasattr(lib, "EmaUpdate"):
        ema_update = lib.EmaUpdate(ema, model)
    else:  # a peer tree before it
        def ema_update(decay: float) -> None:
            train_module._ema_update(ema, model, decay)
    bs = cfg.train.batch_size
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    timers: dict[str, float] = {}

    def timed(name: str, fn):
        if not args.profile:  # a device sync between the parts would stall the GPU's queue, as fit never does
            return fn

        def run(*a, **k):
            sync()
            t0 = time.perf_counter()
            out = fn(*a, **k)
            sync()
            timers[name] = timers.get(name, 0.0) + time.perf_counter() - t0
            return out
        return run

    def make_batch(s: int) -> dict:
        return model.preprocess(ds.batch(batch_indices(len(ds), bs, cfg.seed, s)), dev)

    if hasattr(train_module, "prefetched"):  # fit's batches, made ahead by a thread (a peer tree may predate it)
        batches = train_module.prefetched(make_batch, itertools.count(), dev, train_module.prefetches(cfg.train, dev))
    else:
        batches = map(make_batch, itertools.count())

    def step(s: int) -> None:
        nb = timed("data (wait for the batch)", lambda: next(batches))()
        with amp(cfg.train, dev):
            targets = timed("targets (EMA)", make_targets)(ema if cfg.gen.targets_from_ema else model, nb, cfg.gen,
                                                           _generator(dev, cfg.seed * 1_000_003 + s + (1 << 40)))
            losses = timed("loss (forward)", model.compute_loss)(nb, targets)

        def backward():
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
        timed("backward", backward)()

        def update():
            nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
            opt.step()
            ema_update(min(cfg.train.ema_decay, (1 + s) / (10 + s)))
        timed("optimiser + EMA", update)()

    fit_step = None
    if step_module is not None and not args.profile:  # fit's own step (train.cuda_graph: captured on a GPU)
        graph = step_module.graphs(cfg.train, dev)
        step_module.set_graph_mode(opt, graph)
        fit_step = step_module.TrainStep(model, ema, model.compute_loss, opt, cfg, dev, None, graph)

        def step(s: int) -> None:  # noqa: F811 - fit's step replaces the timed parts above
            fit_step(s, next(batches))

    cached = cfg.model == "flow2tactile" and getattr(cfg.flow2tactile, "cache_neighbours", False)
    if cached:
        f2t_module.cache_neighbours(model, ds)
    t0 = time.perf_counter()
    if cached:  # every window once, as the first epoch of a run does
        for s in range(0, len(ds), bs):
            ds.batch(np.arange(s, min(s + bs, len(ds))))
    fill = time.perf_counter() - t0
    for s in range(args.warmup):
        step(s)
    if args.profile:  # forward time of each part, on the model and the EMA copy alike
        for part in PARTS[cfg.model]:
            name, method = part.split(".")
            for m in (model, ema):
                sub = getattr(m, name, None)
                if sub is not None:
                    setattr(sub, method, timed(f"  {name if method == 'forward' else part}", getattr(sub, method)))
        if cfg.model == "flow2tactile":
            for fn in F2T_FUNCTIONS:
                if hasattr(f2t_module, fn):
                    setattr(f2t_module, fn, timed(f"  {fn}()", getattr(f2t_module, fn)))
    timers.clear()
    times, cpu_times, s = [], [], args.warmup
    for _ in range(args.repeats):
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(args.steps):
            step(s)
            s += 1
        sync()
        times.append((time.perf_counter() - t0) / args.steps)
        cpu_times.append((time.process_time() - c0) / args.steps)
    trace = None
    if args.trace:  # after the timings: the profiler's own cost stays out of them
        trace = profiled_steps(step, s, 3, dev, Path(args.trace) / f"{cfg.model}_{Path(args.preset).stem}", sync)
    if hasattr(batches, "close"):
        batches.close()
    n = args.repeats * args.steps
    return {"s_per_step": statistics.median(times), "all": times, "cpu_s_per_step": statistics.median(cpu_times),
            "cache_fill_s": fill if cached else None,
            "batch_size": bs, "threads": torch.get_num_threads(), "windows": len(ds),
            "profile": {k: v / n for k, v in timers.items()} if args.profile else None, "trace": trace,
            "cuda_graph": None if fit_step is None or not getattr(cfg.train, "cuda_graph", False) else
            ("captured" if fit_step._captured is not None else fit_step.graph_error)}


def profiled_steps(step, first: int, n: int, dev, out: Path, sync) -> dict:
    """``n`` steps under ``torch.profiler``; writes the operator tables (by device and by CPU time) to
    ``out``_device.txt / _cpu.txt and returns the kernels' time per step and the wall time per step: on a
    GPU, kernels well below the wall time mean the step waits on the host (launches, copies, Python)."""
    from torch.profiler import ProfilerActivity, profile

    cuda = dev.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    sync()
    t0 = time.perf_counter()
    with profile(activities=activities) as prof:
        for s in range(first, first + n):
            step(s)
        sync()
    wall = (time.perf_counter() - t0) / n
    table = prof.key_averages()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_name(out.name + "_cpu.txt").write_text(table.table(sort_by="self_cpu_time_total", row_limit=50))
    res = {"wall_s_per_step_profiled": wall, "tables": str(out) + "_*.txt"}
    if cuda:
        out.with_name(out.name + "_device.txt").write_text(table.table(sort_by="self_device_time_total", row_limit=50))
        res["kernel_s_per_step"] = sum(e.self_device_time_total for e in table) / n / 1e6
        res["kernels_per_step"] = sum(e.count for e in table if e.self_device_time_total > 0) / n
    return res


def machine_reference() -> dict[str, float]:
    """This CPU's speed at the moment, one torch thread: a 256 x 256 x 256 float32 matrix product (GFLOP/s)
    and a small elementwise op (microseconds each). Printed at the start and the end of a run, so that
    timings from the VM's fast and slow phases (up to 3x apart, docs/benchmarks.md) can be told apart."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    a, b, x = torch.randn(256, 256), torch.randn(256, 256), torch.randn(64)

    def each(fn, n: int) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t0) / n

    ref = {"matmul_gflops": 2 * 256**3 / each(lambda: a @ b, 300) / 1e9, "small_op_us": each(lambda: x.add(1.0), 5000) * 1e6}
    torch.set_num_threads(threads)
    return ref


def _reference_line(ref: dict[str, float]) -> str:
    return f"machine reference (one thread): matmul {ref['matmul_gflops']:.1f} GFLOP/s, small op {ref['small_op_us']:.1f} us"


def _median_run(runs: list[dict]) -> dict:
    """The run with the median seconds per step (the first error if any run failed)."""
    errors = [r for r in runs if "error" in r]
    if errors:
        return errors[0]
    ranked = sorted(runs, key=lambda r: r["s_per_step"])
    return dict(ranked[(len(ranked) - 1) // 2], rounds=[r["s_per_step"] for r in runs])


def preset_file(work: Path, preset: str) -> Path:
    """This tree's preset as a JSON file: a peer tree runs the same configuration, also one it lacks.
    A ``preset`` that names a JSON file (a partial config, as ``fit --config`` takes) is that file."""
    if preset.endswith(".json"):
        return Path(preset).resolve()
    from fbi_learn.config import PRESETS

    path = work / f"preset_{preset}.json"
    path.write_text(json.dumps(PRESETS[preset]) + "\n")
    return path


def start_worker(src: Path, args: argparse.Namespace, model: str, preset: str) -> subprocess.Popen:
    config = preset_file(Path(args.work), preset)
    cmd = [sys.executable, __file__, "--worker", "--data", str(args.data), "--model", model, "--preset", str(config),
           "--device", args.device, "--steps", str(args.steps), "--repeats", str(args.repeats),
           "--warmup", str(args.warmup), "--threads", str(args.threads)]
    cmd += [a for o in args.overrides for a in ("--set", o)] + (["--profile"] if args.profile else [])
    if args.trace and src == REPO:  # this tree's workers only
        cmd += ["--trace", str(Path(args.trace).resolve())]
    # the tree first, then whatever the caller's PYTHONPATH holds (on the GPU machine: the dependencies)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(src), str(REPO), os.environ.get("PYTHONPATH")])))
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish_worker(proc: subprocess.Popen) -> dict:
    out, err = proc.communicate()
    if proc.returncode:
        return {"error": (err.strip().splitlines() or ["failed"])[-1]}
    return json.loads(out.strip().splitlines()[-1])


def run_round(trees: list[tuple[str, Path]], args: argparse.Namespace, model: str, preset: str) -> dict[str, dict]:
    """One worker per tree, in turn, or with ``--side-by-side`` all at once (one thread each)."""
    if args.side_by_side:
        procs = [(name, start_worker(src, args, model, preset)) for name, src in trees]
        return {name: finish_worker(proc) for name, proc in procs}
    return {name: finish_worker(start_worker(src, args, model, preset)) for name, src in trees}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="fbi-dataset store (default: examples/shadow_cube.h5 replayed into --work)")
    p.add_argument("--work", default="/tmp/fbi_train_step", help="folder for the replayed example store")
    p.add_argument("--models", default="flow2tactile,policy")
    p.add_argument("--presets", default="tiny,cpu,default", help="comma-separated: tiny, cpu, default, paper, or JSON config files")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--steps", type=int, default=3, help="steps per timing")
    p.add_argument("--repeats", type=int, default=3, help="timings per measurement (median reported)")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    p.add_argument("--rounds", type=int, default=1,
                   help="processes per tree and configuration, interleaved (every other round in reverse order); "
                        "the round with the median time is reported")
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: torch's default)")
    p.add_argument("--side-by-side", action="store_true",
                   help="run the trees' workers of a round at the same time, one torch thread each: their ratio "
                        "then holds while the machine's speed drifts")
    p.add_argument("--peer", action="append", default=[], metavar="NAME=DIR",
                   help="another source tree timed in the same run (repeatable)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--profile", action="store_true", help="also print each step's breakdown")
    p.add_argument("--trace", metavar="DIR", help="after the timings, 3 steps of this tree under torch.profiler: "
                   "operator tables into DIR, and on a GPU the kernels' time per step against the wall time")
    p.add_argument("--json", help="write all results to this file")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--model", help=argparse.SUPPRESS)
    p.add_argument("--preset", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.side_by_side:
        args.threads = 1
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    sys.path.insert(0, str(REPO))  # this tree's presets
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    args.data = Path(args.data) if args.data else make_store(work)
    trees = [("this tree", REPO)] + [(n, Path(d)) for n, d in (pe.split("=", 1) for pe in args.peer)]
    load = os.getloadavg()
    print(f"{args.device}, {os.cpu_count()} cores, load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}; "
          f"store {args.data}; median of {args.repeats} x {args.steps} steps after {args.warmup} warm-up, "
          f"{args.rounds} interleaved round(s)" + (", trees side by side (one thread each)" if args.side_by_side else ""))
    ref = machine_reference()
    print(_reference_line(ref))
    results = []
    header = f"{'model':<13} {'preset':<8} {'batch':>5} " + " ".join(f"{n + ' s/step':>18}" for n, _ in trees)
    header += "".join(f" {n + ' / this':>16}" for n, _ in trees[1:]) + f" {'cache fill s':>13}"
    print(header)
    for model in args.models.split(","):
        for preset in args.presets.split(","):
            label = Path(preset).stem if preset.endswith(".json") else preset
            row = {"model": model, "preset": label}
            runs: dict[str, list[dict]] = {name: [] for name, _ in trees}
            for r in range(args.rounds):  # interleaved, every other round in reverse order
                for name, res in run_round(trees if r % 2 == 0 else trees[::-1], args, model, preset).items():
                    runs[name].append(res)
            for name, _ in trees:
                row[name] = _median_run(runs[name])
                if "error" not in row[name]:  # the fastest timing of any round: the machine at its quietest
                    row[name]["best_s_per_step"] = min(t for run in runs[name] for t in run["all"])
            results.append(row)
            this = row["this tree"]
            cells = [f"{r['s_per_step']:18.3f}" if "error" not in r else f"{'error':>18}"
                     for r in (row[n] for n, _ in trees)]
            ratios = [f"{row[n]['s_per_step'] / this['s_per_step']:15.2f}x" if "error" not in row[n]
                      and "error" not in this else f"{'-':>16}" for n, _ in trees[1:]]
            fill = this.get("cache_fill_s")
            print(f"{model:<13} {label:<8} {this.get('batch_size', '-'):>5} " + " ".join(cells) + " " + " ".join(ratios)
                  + f" {fill if fill is None else round(fill, 1)!s:>13}")
            if "error" not in this:
                print("  process CPU time, s/step: " + ", ".join(
                    f"{n} {row[n]['cpu_s_per_step']:.3f}" for n, _ in trees if "error" not in row[n]))
                print(f"  fastest timing of {args.repeats * args.rounds}, s/step: " + ", ".join(
                    f"{n} {row[n]['best_s_per_step']:.3f}" for n, _ in trees if "error" not in row[n]))
            for name, _ in trees:
                if "error" in row[name]:
                    print(f"  {name}: {row[name]['error']}")
                elif row[name].get("profile"):
                    print(f"  breakdown, {name} (s per step):")
                    for k, v in row[name]["profile"].items():
                        print(f"    {k:<28} {v:8.3f}")
                if row[name].get("cuda_graph"):
                    print(f"  train.cuda_graph, {name}: {row[name]['cuda_graph']}")
                if row[name].get("trace"):
                    tr = row[name]["trace"]
                    kernels = (f"GPU kernels {tr['kernel_s_per_step']:.3f} s per step ({tr['kernels_per_step']:.0f} "
                               "kernels), " if "kernel_s_per_step" in tr else "")
                    print(f"  trace, {name}: {kernels}wall {tr['wall_s_per_step_profiled']:.3f} s per step under the "
                          f"profiler; tables {tr['tables']}")
    end, ref_end = os.getloadavg(), machine_reference()
    print(f"load average at the end {end[0]:.1f} / {end[1]:.1f} / {end[2]:.1f}; " + _reference_line(ref_end))
    if args.json:
        Path(args.json).write_text(json.dumps({"load": load, "load_end": end, "reference": ref, "reference_end": ref_end,
                                               "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
