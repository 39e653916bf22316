"""``fbi-learn``: fit / eval / bench, a thin argparse layer over :mod:`fbi_learn`.

Exit status, as ``fbi-data``'s: 0 done, 1 bad input or a run that had to stop, 2 bad arguments,
130 interrupted (Ctrl-C), 141 output pipe closed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from fbi_data.config import add_config_arguments, config_from_arguments

from .config import BenchConfig, EvalConfig


class _Parser(argparse.ArgumentParser):
    """Bad arguments end with one line on stderr and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}")
    return v


POSITIVE = {"batch_size": _positive_int, "episodes": _positive_int, "action_steps": _positive_int,
            "workers": _positive_int, "warmup": _positive_int, "iters": _positive_int}
#: the EvalConfig / BenchConfig fields the command line sets (their defaults live in the dataclasses)
EVAL_OPTIONS = ["batch_size", "episodes", "seeds", "action_steps", "workers"]
BENCH_OPTIONS = {"warmup": "--warmup", "iters": "--iters", "preset": "--config"}


def _free_cores(threads: int) -> int:
    """Torch CPU threads for a run: its default ``threads`` (one per core) less the cores other jobs keep
    busy (the 1-minute load average), at least 1. Threads that wait for a core spin in torch's
    parallel regions: on the shared 2-core VM of docs/benchmarks.md two threads ran a step 2 to 5x
    slower than one."""
    busy = int(os.getloadavg()[0] + 0.5) if hasattr(os, "getloadavg") else 0
    return max(1, min(threads, threads - busy))


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("fbi-toolkit")
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="fbi-learn", description="Train, evaluate and benchmark Flow2Tactile and the shortcut policy.")
    p.add_argument("--version", action="version", version=f"fbi-learn {_version()}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    f = sub.add_parser("fit", help="train a model on an fbi-dataset store")
    f.add_argument("--data", required=True, help="Zarr store written by fbi-data replay")
    f.add_argument("--model", required=True, choices=["flow2tactile", "policy"])
    f.add_argument("--config", help="JSON file with (partial) RunConfig fields, or a preset: default, cpu, paper, "
                   "tiny (without it: default where a GPU is present, else cpu)")
    f.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config field, e.g. --set train.steps=500 (repeatable)")
    f.add_argument("--out", required=True, help="run directory to create (or continue with --resume)")
    f.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    f.add_argument("--episodes", type=_positive_int, help="use only the first N training episodes")
    f.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    f.add_argument("--seed", type=int, help="random seed (default: config seed)")
    f.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    f.add_argument("--threads", type=_positive_int, help="torch CPU threads (default: one per core that other "
                   "jobs leave free, at least 1)")

    e = sub.add_parser("eval", help="held-out metrics of a run")
    e.add_argument("run_dir")
    e.add_argument("--data", help="store to evaluate on (default: the run's store, validation episodes)")
    e.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    add_config_arguments(e, EvalConfig, ["batch_size"], types_=POSITIVE)
    e.add_argument("--env", help="closed-loop success rate in an environment (inhand-reorient, inhand-push, ...): "
                   "observations made as replay makes them (a state-BC run: the simulator's state), "
                   "3 seeds x --episodes")
    add_config_arguments(e, EvalConfig, ["episodes"], types_=POSITIVE)
    add_config_arguments(e, EvalConfig, ["seeds"])
    add_config_arguments(e, EvalConfig, ["action_steps"], types_=POSITIVE)
    add_config_arguments(e, EvalConfig, ["workers"], types_=POSITIVE)
    e.add_argument("--zero-shot", action="store_true", help="closed loop on the unseen objects (scaled and chamfered cubes)")

    b = sub.add_parser("bench", help="batch-1 latency per component and end to end")
    b.add_argument("run_dir")
    b.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    add_config_arguments(b, BenchConfig, ["warmup", "iters"], types_=POSITIVE)
    b.add_argument("--make-untrained", action="store_true",
                   help="first write untrained Shadow-sized runs into RUN_DIR (latency needs no data)")
    add_config_arguments(b, BenchConfig, {"preset": "--config"})
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fbi-learn`` console script."""
    args = build_parser().parse_args(argv)
    from fbi_data.cli import closed_pipe, os_error_line
    from fbi_data.warp_setup import init_warp

    init_warp()  # no banner, line per kernel module or CUDA-driver notice under progress bars and tables
    try:
        if args.command == "fit":
            import torch

            from .config import RunConfig, cpu_preset_note, default_preset, make_config
            from .train import fit

            threads = args.threads or _free_cores(torch.get_num_threads())
            if threads != torch.get_num_threads():
                if not args.threads:
                    print(f"other jobs keep {torch.get_num_threads() - threads} of {torch.get_num_threads()} cores busy: "
                          f"torch uses {threads} thread(s) (--threads to choose)", flush=True)
                torch.set_num_threads(threads)
            overrides = list(args.overrides)
            if args.episodes is not None:
                overrides.append(f"data.episodes={args.episodes}")
            if args.resume:  # the run's own config; only train.* may be overridden
                from .train import require_run

                require_run(Path(args.out))
                saved = RunConfig.load(Path(args.out) / "config.json")
                cfg = make_config(None, overrides, base=saved, model=args.model, seed=args.seed)
            else:
                config = args.config or default_preset(torch.cuda.is_available())
                cfg = make_config(config, overrides, model=args.model, seed=args.seed)
                if args.config is None and config is not None:
                    print(cpu_preset_note(cfg), flush=True)
            run = fit(args.data, args.out, cfg, resume=args.resume, device=args.device,
                      progress=not args.no_progress)
            if int(os.environ.get("RANK", "0")) == 0:  # under torchrun: once, by the rank that wrote it
                print(f"run written to {run}")
        elif args.command == "eval":
            from .evaluate import evaluate

            ev = config_from_arguments(EvalConfig, args, EVAL_OPTIONS)

            if args.env:
                from fbi_data.envs.closed_loop import format_table

                from .closed_loop import closed_loop

                try:
                    results = closed_loop(args.run_dir, args.env, episodes=ev.episodes, seeds=ev.seeds,
                                          device=args.device, zero_shot=args.zero_shot, reference=True,
                                          action_steps=ev.action_steps, workers=ev.workers)
                except KeyError as exc:
                    raise ValueError(exc.args[0]) from None
                for mode, res in results.items():
                    print(f"{mode}: success over {len(res['seeds'])} seeds x {res['episodes']} episodes in {args.env} "
                          "(first touch / held)")
                    for obj, e in res["objects"].items():
                        for seed, first, held in zip(res["seeds"], e["per_seed"], e["per_seed_held"]):
                            print(f"  {obj}, seed {seed}: {100 * first:.1f} / {100 * held:.1f} %")
                    print(f"  mean ± std: {100 * res['success_mean']:.1f} ± {100 * res['success_std']:.1f} / "
                          f"{100 * res['success_held_mean']:.1f} ± {100 * res['success_held_std']:.1f} %")
                    print(format_table(res))
                name = f"closed_loop_{args.env}{'_zero_shot' if args.zero_shot else ''}.json"  # one file per object set
                (Path(args.run_dir) / name).write_text(json.dumps(results, indent=1) + "\n")
                return 0
            from .state_bc import is_state_bc_run

            if is_state_bc_run(args.run_dir):
                raise ValueError(f"{args.run_dir}: a state-BC run has no held-out windows to evaluate; "
                                 "run it in closed loop with --env TASK")
            res = evaluate(args.run_dir, args.data, device=args.device, batch_size=ev.batch_size)
            print(f"{res['model']} on {res['n_windows']} held-out windows of {res['data']}")
            if "flow_epe_mm" in res:
                print(f"flow end-point error: {res['flow_epe_mm']:.3f} mm "
                      f"(predicting no motion: {res['flow_zero_epe_mm']:.3f} mm)")
            if "object_flow_epe_mm" in res:
                print(f"  on the object's points: {res['object_flow_epe_mm']:.3f} mm "
                      f"(predicting no motion: {res['object_flow_zero_epe_mm']:.3f} mm)")
            print(res["text"])
            for mode, sm in res.get("summary", {}).items():
                if sm.get("input_reliance"):
                    print(f"{mode}: executed-action error with one input taken from another window, over the "
                          "error with its own: " + ", ".join(f"{g} x{r:.2f}" for g, r in sm["input_reliance"].items()))
            print(f"written: {args.run_dir}/eval.json, eval.csv, eval.png")
        else:
            from .bench import bench, make_untrained_runs

            bc = config_from_arguments(BenchConfig, args, BENCH_OPTIONS)
            run_dir = make_untrained_runs(args.run_dir, bc.preset) if args.make_untrained else args.run_dir
            res = bench(run_dir, device=args.device, warmup=bc.warmup, iters=bc.iters)
            weights = ", untrained weights (timing only)" if res["untrained"] else ""
            print(f"batch 1 on {res['device']} ({res['iters']} iters after {res['warmup']} warmup{weights})")
            print(res["text"])
        sys.stdout.flush()
    except BrokenPipeError:
        return closed_pipe()
    except OSError as e:  # a read-only folder, a directory where a file is expected, a full disk
        sys.stderr.write(f"fbi-learn {args.command}: error: {os_error_line(e)}\n")
        return 1
    except ValueError as e:
        sys.stderr.write(f"fbi-learn {args.command}: error: {e}\n")
        return 1
    except KeyboardInterrupt as e:
        sys.stderr.write(f"fbi-learn {args.command}: {str(e) or 'interrupted'}\n")
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
