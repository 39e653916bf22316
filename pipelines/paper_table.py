"""The paper's closed-loop table, measured with the toolkit's own data (issue 19, part 2).

    python pipelines/paper_table.py --config smoke --work /tmp/table      # CI: the same code path, ~2 min
    python pipelines/paper_table.py --config medium --work runs/table     # ~90 min on a 2-core CPU

For each task (in-hand reorientation, in-hand push) with its shipped PPO agent:

1. ``collect``: successful demonstrations (``pipelines/collect.py``), each at least the policy's
   horizon long (an early success holds its last target: ``collect(min_frames=...)``);
2. ``replay``: ``fbi-data replay`` with the default layout and camera;
3. ``fit f2t``: Flow2Tactile on the same demos, and its held-out report (``fbi-learn eval``'s table);
4. ``fit``: one policy per method, same data, same steps, same seed (:data:`METHODS`);
5. ``closed loop``: the paper's protocol (seeds 0, 1, 2 x ``eval_episodes``, the same smoothing for
   every method), success at 0.1 rad / 1 mm, mean +- std over seeds; uniform random actions under
   the same protocol are the reference row.

Then the tactile-input ablation on reorientation (:data:`ABLATION`), Flow2Tactile's held-out F1
retrained on fewer demos per task, and a data-scale row for the method with the best mean success
over both tasks. Every stage writes ``WORK/stages/NAME.json``
(atomically) when it has finished; a rerun skips those and resumes the unfinished one from its
complete parts (the store's complete episodes, the fit's last checkpoint). At the end the table is
printed, written to ``WORK/table.md`` / ``table.json`` and drawn to ``WORK/table.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: task -> shipped PPO agent (its ``env_options`` are used for collection and closed loop)
TASKS = {"inhand-reorient": ROOT / "pipelines" / "checkpoints" / "inhand-reorient",
         "inhand-push": ROOT / "pipelines" / "checkpoints" / "inhand-push"}

#: policy runs of the main table: run name -> config overrides. The ``fbi`` run gives two methods:
#: visuotactile (contact engine on the live state) and vision-only (its linked Flow2Tactile run).
METHODS: dict[str, dict[str, Any]] = {
    "fbi": {"policy.tactile": "tactile", "policy.fusion": "transformer"},
    "dp3": {"policy.tactile": "none", "policy.fusion": "none", "gen.objective": "ddim", "gen.ddim_inference_steps": 10},
    "fbi-no-tactile": {"policy.tactile": "none", "policy.fusion": "none"},
}
#: table label -> (run name, closed-loop mode of ``fbi_learn.closed_loop``)
METHOD_ROWS = {"FBI visuotactile": ("fbi", "visuotactile"), "FBI vision-only": ("fbi", "vision-only"),
               "DP3-like": ("dp3", "visuotactile"), "FBI w/o tactile": ("fbi-no-tactile", "visuotactile")}
#: the reference row of uniform random actions (same protocol and execution, :func:`random_run`)
RANDOM_ROW = "random actions (reference)"
#: tactile-input ablation (reorientation): label -> (run name, overrides); dense binary and none reuse
#: the main table's runs
ABLATION: dict[str, tuple[str, dict[str, Any]]] = {
    "dense binary": ("fbi", METHODS["fbi"]),
    "dense continuous": ("fbi-force", {"policy.tactile": "tactile_force", "policy.fusion": "transformer"}),
    "sparse link-wise": ("fbi-link", {"policy.tactile": "tactile_link", "policy.fusion": "transformer"}),
    "none": ("fbi-no-tactile", METHODS["fbi-no-tactile"]),
}
ABLATION_TASK = "inhand-reorient"
SHORT = {"inhand-reorient": "reorient", "inhand-push": "push"}


@dataclass
class TableConfig:
    """Sizes of one table run (defaults in one place; :data:`CONFIGS` names the two sizes)."""

    tasks: tuple[str, ...] = ("inhand-reorient", "inhand-push")
    demos: int = 100
    """successful demonstrations per task (a share ``data.val_fraction`` is held out)"""
    points: int = 512
    """points per cloud (``fbi-data replay --points``)"""
    preset: str = "tiny"
    """``fbi-learn`` preset of both models, then ``learner`` overrides"""
    policy_preset: str | None = None
    """the policies' preset where it differs from ``preset`` (Flow2Tactile keeps ``preset``)"""
    learner: dict[str, Any] = field(default_factory=dict)
    f2t_steps: int = 1000
    policy_steps: int = 1000
    eval_episodes: int = 20
    seeds: tuple[int, ...] = (0, 1, 2)
    data_scale: tuple[int, ...] = (20, 40)
    """training-episode counts of the data-scale row (the full count comes from the main table)"""
    eval_env_options: dict[str, Any] = field(default_factory=dict)
    """over the checkpoint's env options in closed loop (smoke: shorter episodes)"""
    max_attempts: int | None = None
    demo_action_ema: float = 1.0
    """demonstrations run and record a moving average of the agent's actions (``collect(action_ema=)``; 1: off)"""
    device: str = "cpu"
    """torch device of the fits (closed loops and reports run on the CPU)"""


CONFIGS = {
    # CI: every stage, method, ablation and data-scale row on a few demos and steps
    "smoke": TableConfig(demos=4, points=64, f2t_steps=4, policy_steps=4, eval_episodes=1, data_scale=(1,),
                         learner={"train.batch_size": 4, "train.val_batches": 1, "flow2tactile.calibration_windows": 20},
                         eval_env_options={"max_steps": 12}),
    # about an hour on this 2-core CPU when other jobs leave it free (docs/results.md: unit costs, estimate).
    # Flow2Tactile's search also sees the raw P(t): its GT-flow oracle was below PC->Tactile without it
    # (held-out F1 0.308 / 0.457 against 0.355 / 0.511), 0.395 / 0.466 with it (docs/benchmarks.md). Its keypoint
    # mixing attends to every keypoint, as when the table was measured (tiny's stride 4 came out within one seed's
    # noise of it on these demos, docs/benchmarks.md)
    "medium": TableConfig(demos=100, points=256, f2t_steps=1500, policy_steps=2000, eval_episodes=20,
                          data_scale=(20, 40), learner={"train.batch_size": 16, "train.lr": 1e-3,
                                                        "train.warmup_steps": 50, "train.val_every": 500,
                                                        "train.ckpt_every": 250, "train.val_batches": 2,
                                                        "flow2tactile.calibration_windows": 300,
                                                        "flow2tactile.search_current_cloud": True,
                                                        "flow2tactile.search_mix_stride": 1}),
}
# medium with the policies' networks of the `cpu` preset (U-Net 64/128/256 instead of tiny's 16/32): held-out
# action error 0.26 / 0.57 (push / reorient) against tiny's 0.84 / 1.15 (docs/results.md); each policy fit ~330 s here
CONFIGS["medium-cpu"] = replace(CONFIGS["medium"], policy_preset="cpu")
# medium's sizes on 5 demos, 20 steps and one episode per seed: the unit costs of docs/results.md's estimate
CONFIGS["probe"] = replace(CONFIGS["medium"], demos=5, f2t_steps=20, policy_steps=20, eval_episodes=1, data_scale=(2,))


class StageError(RuntimeError):
    """A stage failed; the message names it."""


def _write_json(path: Path, doc: Any) -> None:
    """Write ``doc`` so that a reader sees the whole file or none (tmp + rename)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)


class Stages:
    """Runs named stages once: a finished stage's record ``stages/NAME.json`` is its complete output."""

    def __init__(self, work: Path):
        self.dir = work / "stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.times: dict[str, float] = {}

    def _path(self, name: str) -> Path:
        return self.dir / (name.replace(" ", "_").replace("/", "-") + ".json")

    def run(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` unless the stage finished before; returns its (recorded) result."""
        path = self._path(name)
        if path.exists():
            rec = json.loads(path.read_text())
            self.times[name] = rec["wall_s"]
            print(f"[{name}] done before ({rec['wall_s']:.1f} s): skipped", flush=True)
            return rec["result"]
        print(f"\n[{name}]", flush=True)
        t0 = time.time()
        try:
            result = fn(*args)
        except Exception as exc:
            raise StageError(f"stage '{name}' failed: {type(exc).__name__}: {exc}") from exc
        wall = time.time() - t0
        _write_json(path, {"stage": name, "wall_s": wall, "result": result})
        self.times[name] = wall
        print(f"[{name}] {wall:.1f} s", flush=True)
        return result


# --- stages ---------------------------------------------------------------------------------


def _checkpoint_options(task: str) -> dict:
    return json.loads((TASKS[task] / "config.json").read_text())["args"]["env_options"]


def collect_demos(task: str, out: Path, cfg: TableConfig, horizon: int) -> dict:
    """Successful demos of the shipped agent, each >= ``horizon`` frames, into ``out`` (written whole)."""
    from fbi_data.envs.seeds import DEMO_SEED
    from pipelines.collect import collect
    from pipelines.ppo_train import load_agent

    agent, acfg = load_agent(TASKS[task])
    partial = out.with_name(out.stem + ".partial.h5")
    summary = collect(lambda o: agent.act(o[None])[0], task, partial, cfg.demos, acfg["args"]["env_options"],
                      only_success=True, seed=DEMO_SEED, max_attempts=cfg.max_attempts, progress=True,
                      generator="pipelines/paper_table.py", min_frames=horizon, action_ema=cfg.demo_action_ema)
    if summary["episodes"] < cfg.demos:
        raise RuntimeError(f"{task}: only {summary['episodes']}/{cfg.demos} successful demos in "
                           f"{summary['attempts']} attempts")
    os.replace(partial, out)
    return summary | {"file": str(out)}


def replay_demos(rl: Path, store: Path, points: int) -> dict:
    """``fbi-data replay`` with the default layout and camera (resuming a store it left unfinished)."""
    cmd = [sys.executable, "-m", "fbi_data.cli", "replay", "--traj", str(rl), "--out", str(store),
           "--points", str(points), *(["--resume"] if store.exists() else [])]
    print("$ " + " ".join(cmd), flush=True)
    if subprocess.run(cmd, cwd=ROOT, check=False).returncode != 0:
        raise RuntimeError(f"fbi-data replay of {rl} failed")
    return {"store": str(store)}


def preset_of(cfg: TableConfig, model: str) -> str:
    """The ``fbi-learn`` preset a table fits ``model`` (``policy`` or ``flow2tactile``) with."""
    return cfg.policy_preset or cfg.preset if model == "policy" else cfg.preset


def fit_run(store: Path, run: Path, model: str, cfg: TableConfig, overrides: dict[str, Any]) -> dict:
    """``fbi-learn fit`` of one model, continuing from its last checkpoint when one is there."""
    from fbi_learn.config import make_config
    from fbi_learn.train import fit

    steps = cfg.f2t_steps if model == "flow2tactile" else cfg.policy_steps
    sets = {**cfg.learner, **overrides, "train.steps": steps}
    rc = make_config(preset_of(cfg, model), [f"{k}={json.dumps(v)}" for k, v in sets.items()], model=model)
    fit(store, run, rc, resume=(run / "checkpoint.pt").exists(), device=cfg.device, progress=True)
    return {"run": str(run), "steps": steps, "overrides": sets}


def flow2tactile_report(run: Path) -> dict:
    """``fbi-learn eval``'s held-out contact table of a Flow2Tactile run."""
    from fbi_learn.evaluate import evaluate

    res = evaluate(run, plot=False)
    print(res["text"], flush=True)
    return {"n_windows": res["n_windows"], "episodes": res["episodes"], "table": res["table"]}


def closed_loop_run(run: Path, task: str, cfg: TableConfig) -> dict:
    """``fbi-learn eval RUN --env TASK``: every mode of the run, the paper's protocol."""
    from fbi_learn.closed_loop import closed_loop

    res = closed_loop(run, task, episodes=cfg.eval_episodes, seeds=cfg.seeds, env_options=_eval_options(task, cfg))
    return {mode: _rate(r) for mode, r in res.items()}


def _eval_options(task: str, cfg: TableConfig) -> dict:
    """The env options of the table's closed loops: the checkpoint's, then ``cfg.eval_env_options``."""
    return {**_checkpoint_options(task), **cfg.eval_env_options}


def _rate(r: dict) -> dict:
    """The table's record of one ``evaluate`` result on the task's own object."""
    (obj,) = r["objects"].values()
    return {k: r[k] for k in ("success_mean", "success_std", "episodes", "seeds")} | {
        "per_seed": obj["per_seed"], "dropped": obj["dropped"]}


def random_run(task: str, cfg: TableConfig) -> dict:
    """Uniform random actions under the same protocol and execution as the policies: the level a
    policy that learnt nothing reaches (the shipped reorientation agent turns the cube by shaking it)."""
    from fbi_data.envs import make_env
    from fbi_data.envs.closed_loop import evaluate
    from pipelines.evaluate import RandomPolicy

    opts = _eval_options(task, cfg)
    act_dim = make_env(task, **opts).action_space.shape[0]
    return _rate(evaluate(RandomPolicy(act_dim), task, cfg.eval_episodes, cfg.seeds, env_options=opts))


# --- the table ------------------------------------------------------------------------------


def demo_horizon(cfg: TableConfig) -> int:
    """Frames a demo must have at least: the policy horizon of the table's learner settings."""
    from fbi_learn.config import make_config

    return make_config(cfg.preset, [f"{k}={json.dumps(v)}" for k, v in cfg.learner.items()]).data.horizon


def run_table(cfg: TableConfig, work: Path) -> dict:
    """Every stage into ``work`` (skipping finished ones); returns the table document."""
    work.mkdir(parents=True, exist_ok=True)
    st = Stages(work)
    horizon = demo_horizon(cfg)
    doc: dict[str, Any] = {"config": asdict(cfg), "horizon": horizon, "main": {}, "flow2tactile": {}}
    runs: dict[tuple[str, str], Path] = {}
    for task in cfg.tasks:
        tdir = work / SHORT[task]
        tdir.mkdir(exist_ok=True)
        rl, store = tdir / "rl.h5", tdir / "dataset.zarr"
        doc.setdefault("collect", {})[task] = st.run(f"collect {task}", collect_demos, task, rl, cfg, horizon)
        st.run(f"replay {task}", replay_demos, rl, store, cfg.points)
        f2t = tdir / "run_flow2tactile"
        st.run(f"fit f2t {task}", fit_run, store, f2t, "flow2tactile", cfg, {})
        doc["flow2tactile"][task] = st.run(f"eval f2t {task}", flow2tactile_report, f2t)
        names = dict(METHODS) | ({n: o for n, o in ABLATION.values()} if task == ABLATION_TASK else {})
        for name, overrides in names.items():
            runs[task, name] = tdir / f"run_{name}"
            link = {"policy.flow2tactile_run": str(f2t)} if overrides["policy.tactile"] == "tactile" else {}
            st.run(f"fit {name} {task}", fit_run, store, runs[task, name], "policy", cfg, overrides | link)
        results = {name: st.run(f"closed loop {name} {task}", closed_loop_run, runs[task, name], task, cfg)
                   for name in names}
        doc["main"][task] = {label: results[run][mode] for label, (run, mode) in METHOD_ROWS.items()}
        doc.setdefault("random", {})[task] = st.run(f"closed loop random {task}", random_run, task, cfg)
        if task == ABLATION_TASK:
            doc["ablation"] = {label: results[run]["visuotactile"] for label, (run, _) in ABLATION.items()}
    doc["flow2tactile_scale"] = _flow2tactile_scale(cfg, work, st, doc)
    doc["data_scale"] = _data_scale(cfg, work, st, doc)
    doc["times_s"] = st.times
    return doc


#: rows of ``fbi-learn eval``'s contact table in the Flow2Tactile data-scale report (thresholds calibrated on
#: each run's training episodes)
F2T_SCALE_ROWS = {"vision-only": "Flow2Tactile (vision-only), calibrated",
                  "GT-flow oracle": "Flow2Tactile (GT flow, oracle), calibrated",
                  "PC->Tactile": "PC->Tactile, calibrated"}


def _n_train(run: Path) -> int:
    return len(json.loads((run / "meta.json").read_text())["train_episodes"])


def scale_f1(report: dict) -> dict[str, float]:
    """Calibrated held-out F1 of each :data:`F2T_SCALE_ROWS` source in one :func:`flow2tactile_report`."""
    f1 = {r["method"]: r["f1"] for r in report["table"]}
    return {label: f1[name] for label, name in F2T_SCALE_ROWS.items()}


def _flow2tactile_scale(cfg: TableConfig, work: Path, st: Stages, doc: dict) -> dict:
    """Held-out contact F1 of Flow2Tactile (and its baselines) per task, retrained on the first
    ``cfg.data_scale`` training episodes: where F1 goes with more demos. The same held-out episodes."""
    out = {}
    for task in cfg.tasks:
        tdir = work / SHORT[task]
        n_train = _n_train(tdir / "run_flow2tactile")
        reports = {}
        for n in sorted(c for c in cfg.data_scale if c < n_train):
            run = tdir / f"run_flow2tactile_{n}ep"  # the run the vision-only data-scale policies link to
            st.run(f"fit f2t {task} {n}ep", fit_run, tdir / "dataset.zarr", run, "flow2tactile", cfg,
                   {"data.episodes": n})
            reports[n] = st.run(f"eval f2t {task} {n}ep", flow2tactile_report, run)
        reports[n_train] = doc["flow2tactile"][task]
        out[task] = {str(n): scale_f1(reports[n]) for n in sorted(reports)}
    return out


def _data_scale(cfg: TableConfig, work: Path, st: Stages, doc: dict) -> dict:
    """The best method of the main table (mean success over the tasks) retrained on fewer episodes."""
    task = ABLATION_TASK if ABLATION_TASK in cfg.tasks else cfg.tasks[0]
    best = max(METHOD_ROWS, key=lambda m: sum(doc["main"][t][m]["success_mean"] for t in cfg.tasks))
    run_name, mode = METHOD_ROWS[best]
    tdir = work / SHORT[task]
    store = tdir / "dataset.zarr"
    n_train = _n_train(tdir / f"run_{run_name}")
    rows = {}
    for n in sorted(c for c in cfg.data_scale if c < n_train):
        overrides = dict(METHODS[run_name]) | {"data.episodes": n}
        if overrides["policy.tactile"] == "tactile":  # vision-only: its Flow2Tactile from the same episodes
            f2t = tdir / (f"run_flow2tactile_{n}ep" if mode == "vision-only" else "run_flow2tactile")
            overrides["policy.flow2tactile_run"] = str(f2t)  # fitted by _flow2tactile_scale
        run = tdir / f"run_{run_name}_{n}ep"
        st.run(f"fit {run_name} {task} {n}ep", fit_run, store, run, "policy", cfg, overrides)
        rows[str(n)] = st.run(f"closed loop {run_name} {task} {n}ep", closed_loop_run, run, task, cfg)[mode]
    rows[str(n_train)] = doc["main"][task][best]
    return {"method": best, "task": task, "rows": rows}


def _pct(r: dict) -> str:
    return f"{100 * r['success_mean']:.1f} ± {100 * r['success_std']:.1f}"


def format_table(doc: dict) -> str:
    """Markdown: the main table, the ablation, the data-scale row and the Flow2Tactile report."""
    tasks = list(doc["main"])
    seeds, eps = doc["config"]["seeds"], doc["config"]["eval_episodes"]
    title = f"Closed-loop success (%), mean ± std over {len(seeds)} seeds x {eps} episodes (0.1 rad / 1 mm)"
    out = [title, "",
           "| method | " + " | ".join(SHORT[t] for t in tasks) + " | average |", "|---" * (len(tasks) + 2) + "|"]
    for m in METHOD_ROWS:
        avg = sum(doc["main"][t][m]["success_mean"] for t in tasks) / len(tasks)
        out.append(f"| {m} | " + " | ".join(_pct(doc["main"][t][m]) for t in tasks) + f" | {100 * avg:.1f} |")
    if doc.get("random"):
        avg = sum(doc["random"][t]["success_mean"] for t in tasks) / len(tasks)
        out.append(f"| {RANDOM_ROW} | " + " | ".join(_pct(doc["random"][t]) for t in tasks) + f" | {100 * avg:.1f} |")
    if "ablation" in doc:
        out += ["", f"Tactile input ({SHORT[ABLATION_TASK]}), FBI visuotactile", "", "| tactile | success (%) |",
                "|---|---|"] + [f"| {k} | {_pct(r)} |" for k, r in doc["ablation"].items()]
    ds = doc["data_scale"]
    out += ["", f"Data scale ({SHORT[ds['task']]}), {ds['method']}", "", "| training demos | success (%) |", "|---|---|"]
    out += [f"| {n} | {_pct(r)} |" for n, r in sorted(ds["rows"].items(), key=lambda kv: int(kv[0]))]
    if doc.get("flow2tactile_scale"):
        out += ["", "Flow2Tactile contact F1 (calibrated) on the held-out demos by training demos", "",
                "| task | training demos | " + " | ".join(F2T_SCALE_ROWS) + " |", "|---" * (len(F2T_SCALE_ROWS) + 2) + "|"]
        for task, rows in doc["flow2tactile_scale"].items():
            out += [f"| {SHORT[task]} | {n} | " + " | ".join(f"{r[k]:.3f}" for k in F2T_SCALE_ROWS) + " |"
                    for n, r in rows.items()]
    for task, rep in doc["flow2tactile"].items():
        out += ["", f"Flow2Tactile, {SHORT[task]}: {rep['n_windows']} held-out windows of {len(rep['episodes'])} demos",
                "", "| prediction | F1 | precision | recall | accuracy |", "|---|---|---|---|---|"]
        out += [f"| {r['method']} | {r['f1']:.3f} | {r['precision']:.3f} | {r['recall']:.3f} | {r['accuracy']:.3f} |"
                for r in rep["table"]]
    return "\n".join(out)


def draw_table(doc: dict, path: Path) -> None:
    """Bar charts with error bars (std over seeds): methods per task, the ablation, the data scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(doc["main"])
    scale = doc.get("flow2tactile_scale")
    ratios = [1.6, 1, 1] + ([1.1] if scale else [])
    fig, axes = plt.subplots(1, len(ratios), figsize=(4.7 * sum(ratios) / 1.3, 4.2), gridspec_kw={"width_ratios": ratios})
    ax = axes[0]
    width = 0.8 / len(METHOD_ROWS)
    for i, m in enumerate(METHOD_ROWS):
        mean = [100 * doc["main"][t][m]["success_mean"] for t in tasks]
        std = [100 * doc["main"][t][m]["success_std"] for t in tasks]
        b = ax.bar(np.arange(len(tasks)) + (i - (len(METHOD_ROWS) - 1) / 2) * width, mean, width, yerr=std,
                   capsize=3, label=m)
        ax.bar_label(b, fmt="%.0f", fontsize=8)
    for i, t in enumerate(tasks if doc.get("random") else []):
        ax.hlines(100 * doc["random"][t]["success_mean"], i - 0.45, i + 0.45, colors="k", linestyles="--",
                  label=RANDOM_ROW if i == 0 else None)
    ax.set_xticks(range(len(tasks)), [SHORT[t] for t in tasks])
    ax.set_title("closed-loop success")
    ax.legend(fontsize=8)

    def bars(ax, rows: dict, title: str, xlabel: str | None = None) -> None:
        b = ax.bar(range(len(rows)), [100 * r["success_mean"] for r in rows.values()],
                   yerr=[100 * r["success_std"] for r in rows.values()], capsize=3, color="tab:gray")
        ax.bar_label(b, fmt="%.0f", fontsize=8)
        ax.set_xticks(range(len(rows)), [k.replace(" ", "\n") for k in rows], fontsize=8)
        ax.set_title(title)
        if xlabel:
            ax.set_xlabel(xlabel)

    if "ablation" in doc:
        bars(axes[1], doc["ablation"], f"tactile input ({SHORT[ABLATION_TASK]})")
    ds = doc["data_scale"]
    bars(axes[2], dict(sorted(ds["rows"].items(), key=lambda kv: int(kv[0]))),
         f"data scale ({SHORT[ds['task']]}, {ds['method']})", "training demos")
    seeds, eps = doc["config"]["seeds"], doc["config"]["eval_episodes"]
    for a in axes[:3]:
        a.set_ylim(0, 105)
        a.set_ylabel("success (%)")
    if scale:
        ax = axes[3]
        for i, (task, rows) in enumerate(scale.items()):
            n = [int(k) for k in rows]
            for label, style in zip(F2T_SCALE_ROWS, ("-o", ":^", "--s")):
                ax.plot(n, [rows[k][label] for k in rows], style, color=f"C{i}", label=f"{SHORT[task]}: {label}")
        ax.axhline(0.5, color="k", lw=0.8, ls=":")
        ax.text(ax.get_xlim()[0], 0.51, " goal (issue 19)", fontsize=7, va="bottom")
        ax.set_xscale("log")
        ticks = sorted({int(k) for rows in scale.values() for k in rows})
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_ylim(0, 1)
        ax.set_xlabel("training demos")
        ax.set_ylabel("held-out contact F1 (calibrated)")
        ax.set_title("Flow2Tactile data scale")
        ax.legend(fontsize=6)
    fig.suptitle(f"mean ± std over {len(seeds)} seeds x {eps} episodes (0.1 rad / 1 mm)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", required=True, help="working directory of every stage (a rerun resumes it)")
    p.add_argument("--config", choices=sorted(CONFIGS), default="smoke")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads of the fits and policies (default: torch's; 1 where other jobs keep the cores busy)")
    a = p.parse_args(argv)
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    work = Path(a.work)
    t0 = time.time()
    try:
        doc = run_table(CONFIGS[a.config], work)
    except StageError as exc:
        print(f"paper_table: error: {exc}", file=sys.stderr)
        return 1
    doc["name"] = a.config
    text = format_table(doc)
    _write_json(work / "table.json", doc)
    (work / "table.md").write_text(text + "\n")
    draw_table(doc, work / "table.png")
    print("\n" + text)
    print("\n| stage | wall time (s) |\n|---|---|")
    for k, v in doc["times_s"].items():
        print(f"| {k} | {v:.1f} |")
    print(f"| total (this run, finished stages skipped) | {time.time() - t0:.1f} |")
    print(f"\nwritten: {work}/table.md, table.json, table.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
