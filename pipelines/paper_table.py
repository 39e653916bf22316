"""The paper's closed-loop table, measured with the toolkit's own data (issue 19, part 2).

    python pipelines/paper_table.py --config smoke --work /tmp/table      # CI: the same code path, ~2 min
    python pipelines/paper_table.py --config quick --work runs/quick      # push only, 36 min on a quiet 2-core CPU
    python pipelines/paper_table.py --config medium --work runs/table     # both tasks, every row, ~2 h

For each task (in-hand reorientation, in-hand push) with its shipped PPO agent:

1. ``collect``: successful demonstrations (``pipelines/collect.py``), each at least the policy's
   horizon long (an early success holds its last target: ``collect(min_frames=...)``);
2. ``replay``: ``fbi-data replay`` with the default layout and camera;
3. ``fit f2t``: Flow2Tactile on the same demos, and its held-out report (``fbi-learn eval``'s table);
4. ``fit``: one policy per method, same data, same steps, same seed (:data:`METHODS`);
5. ``closed loop``: the paper's protocol (seeds 0, 1, 2 x ``eval_episodes`` on evaluation seeds
   disjoint from the demos', no smoothing as the paper in simulation, each prediction's
   ``data.n_action_steps`` actions run), success at 0.1 rad / 1 mm at first touch and held for
   ``success_hold_steps``, mean +- std over seeds. Reference rows run under the same execution: the
   expert (its own plan of the same chunk length, on a twin of the env), a state-MLP
   behaviour-cloning baseline on the same training demos, and uniform random actions;
6. ``dagger`` (``dagger_rounds`` > 0): corrective rounds of ``pipelines/dagger.py`` for the
   learners of ``dagger_rows``, each round's learner in closed loop.

Then (where the config asks) the tactile-input ablation on reorientation (:data:`ABLATION`),
Flow2Tactile's held-out F1 retrained on fewer demos per task, and a data-scale row for the method with
the best mean success over the tasks. Every stage writes ``WORK/stages/NAME.json``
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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from pipelines.stages import StageError, Stages, _write_json  # noqa: E402

#: task -> shipped PPO agent (its ``env_options`` are used for collection and closed loop)
TASKS = {"inhand-reorient": ROOT / "pipelines" / "checkpoints" / "inhand-reorient",
         "inhand-push": ROOT / "pipelines" / "checkpoints" / "inhand-push"}

#: policy runs of the main table: run name -> config overrides. The ``fbi`` run gives two methods:
#: visuotactile (contact engine on the live state) and vision-only (its linked Flow2Tactile run).
#: ``fbi-goal`` departs from the paper (docs/results.md): the clouds in the goal's frame, an object flag per point
#: and the object's ICP motion to the goal as inputs
GOAL_INPUTS = {"policy.goal_frame": True, "policy.object_tag": True, "policy.object_goal": True}
METHODS: dict[str, dict[str, Any]] = {
    "fbi": {"policy.tactile": "tactile", "policy.fusion": "transformer"},
    "fbi-goal": {"policy.tactile": "tactile", "policy.fusion": "transformer", **GOAL_INPUTS},
    # DP3's release: DDIM, 10 inference steps, the network predicting the clean action (prediction_type: sample)
    "dp3": {"policy.tactile": "none", "policy.fusion": "none", "gen.objective": "ddim", "gen.ddim_inference_steps": 10,
            "gen.ddim_prediction": "sample"},
    "fbi-no-tactile": {"policy.tactile": "none", "policy.fusion": "none"},
    # departs from the paper: FBI's network as a deterministic regression head (docs/results.md)
    "fbi-regression": {"policy.tactile": "tactile", "policy.fusion": "transformer", "gen.objective": "regression"},
}
#: table label -> (run name, closed-loop mode of ``fbi_learn.closed_loop``)
METHOD_ROWS = {"FBI visuotactile": ("fbi", "visuotactile"), "FBI vision-only": ("fbi", "vision-only"),
               "FBI visuotactile, object-goal inputs": ("fbi-goal", "visuotactile"),
               "FBI visuotactile, regression head": ("fbi-regression", "visuotactile"),
               "DP3-like": ("dp3", "visuotactile"), "FBI w/o tactile": ("fbi-no-tactile", "visuotactile")}
#: the reference rows, under the same protocol and execution as the policies
EXPERT_ROW = "expert (PPO, its own plan in chunks)"
STATE_BC_ROW = "state-MLP BC (privileged state)"
#: the same MLP trained on the exact relative pose and run on the clouds' ICP estimate of it: what the clouds
#: allow a learner that does not learn from their noise (docs/results.md, "How precisely push needs the object")
CLOUD_BC_ROW = "state-MLP BC on the clouds' rigid-fit estimate"
RANDOM_ROW = "random actions (reference)"
REFERENCE_ROWS = (EXPERT_ROW, STATE_BC_ROW, CLOUD_BC_ROW, RANDOM_ROW)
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
    policy_learner: dict[str, Any] = field(default_factory=dict)
    """overrides of the policies' fits only, over ``learner`` (Flow2Tactile keeps ``learner``)"""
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
    demo_execution_noise: float = 0.0
    """std (action units) of the Gaussian noise the demonstrations run their actions with, recorded without it:
    the expert's corrections in states off its own path (``collect(execution_noise=)``, DART); 0: off"""
    device: str = "cpu"
    """torch device of the fits (closed loops and reports run on the CPU)"""
    methods: tuple[str, ...] = tuple(METHOD_ROWS)
    """rows of :data:`METHOD_ROWS` to run"""
    ablation: bool = True
    """the tactile-input ablation on reorientation"""
    data_scale_rows: bool = True
    """the data-scale row of the best method and Flow2Tactile's F1 by demos"""
    state_bc_steps: int = 3000
    """training steps of the state-MLP baseline"""
    dagger_rounds: int = 0
    """corrective rounds (``pipelines/dagger.py``) of the learners of ``dagger_rows``; 0: none"""
    dagger_episodes: int = 40
    """learner episodes per corrective round"""
    dagger_rows: tuple[str, ...] = ("FBI visuotactile", STATE_BC_ROW)
    """learners given corrective rounds: rows of the table"""
    eval_workers: int = 1
    """processes of each learned row's closed loop (``fbi-learn eval --workers``) and of each corrective round's
    collection (``DaggerConfig.workers``): the same numbers with one torch thread (``--threads 1``), in a
    fraction of the time on a host with cores to spare"""
    action_steps: int | None = None
    """actions every row runs per prediction in closed loop (the policies: the first of each predicted chunk;
    the expert: its own plan of that length; the state baseline: trained to predict that many); None: the
    learner's ``data.n_action_steps``. The policies' fits do not depend on it, so tables that differ only here
    share them (their closed-loop stages are named apart)"""

    def __post_init__(self) -> None:
        unknown = [m for m in (*self.methods, *self.dagger_rows) if m not in METHOD_ROWS and m != STATE_BC_ROW]
        if unknown:
            raise ValueError(f"TableConfig: unknown rows {unknown}; rows: {[*METHOD_ROWS, STATE_BC_ROW]}")
        self.methods, self.dagger_rows, self.tasks = tuple(self.methods), tuple(self.dagger_rows), tuple(self.tasks)
        if self.action_steps is not None and self.action_steps < 1:
            raise ValueError(f"TableConfig.action_steps must be >= 1, got {self.action_steps}")

    @property
    def needs_flow2tactile(self) -> bool:
        """Whether a row reads Flow2Tactile (vision-only) or its F1 is reported."""
        return "FBI vision-only" in self.methods or self.data_scale_rows


CONFIGS = {
    # CI: every stage, method, reference, ablation, DAgger and data-scale row on a few demos and steps
    "smoke": TableConfig(demos=4, points=64, f2t_steps=4, policy_steps=4, eval_episodes=1, data_scale=(1,),
                         learner={"train.batch_size": 4, "train.val_batches": 1, "flow2tactile.calibration_windows": 20},
                         eval_env_options={"max_steps": 12}, state_bc_steps=20, dagger_rounds=1, dagger_episodes=1,
                         dagger_rows=("FBI visuotactile, object-goal inputs", STATE_BC_ROW)),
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
CONFIGS["medium-cpu"] = replace(CONFIGS["medium-cpu"], dagger_rounds=3,
                                dagger_rows=("FBI visuotactile", "FBI visuotactile, object-goal inputs", STATE_BC_ROW))
# The policies of medium-cpu and quick train on 6,000 x 64 windows (cosine rate): at 2,000 x 16 FBI's held-out
# action error was 4x higher and still falling, and it reached 16.7 % in closed loop against 25.0 % (docs/results.md,
# "The training budget and the objective"). About 10 min a policy fit on this CPU: medium-cpu takes hours now
CPU_POLICY_LEARNER = {"train.batch_size": 64, "train.lr_schedule": "cosine", "train.val_every": 1000,
                      "train.ckpt_every": 500}
CONFIGS["medium-cpu"] = replace(CONFIGS["medium-cpu"], policy_steps=6000, policy_learner=CPU_POLICY_LEARNER)
# push only, on demos of the noise-free expert: the quick table until the twenty-fifth session (docs/results.md)
CONFIGS["quick-clean"] = replace(CONFIGS["medium-cpu"], tasks=("inhand-push",), demos=80,
                                 methods=("FBI visuotactile", "FBI visuotactile, regression head", "DP3-like"),
                                 ablation=False, data_scale_rows=False, dagger_rounds=0)
# quick-clean with DP3's execution (horizon 4, 3 actions run per prediction) instead of diffusion_policy's 16 / 8
CONFIGS["quick-h4"] = replace(CONFIGS["quick-clean"], policy_learner={**CPU_POLICY_LEARNER, "data.horizon": 4,
                                                                      "data.n_action_steps": 3})
# quick-clean with every row re-planning at every control step (1 action per prediction); the same policy fits
# (one work folder serves both), plus the object-goal row: the policies that read the goal gain from the feedback
CONFIGS["quick-1step"] = replace(CONFIGS["quick-clean"], action_steps=1,
                                 methods=("FBI visuotactile", "FBI visuotactile, object-goal inputs", "DP3-like"))
# quick-1step with 2 corrective rounds (40 episodes each) of the object-goal row and of the state baseline, both
# rolled out at one action per prediction (the same work folder: the first fits are quick-1step's); about 1.5 h here
CONFIGS["quick-1step-dagger"] = replace(CONFIGS["quick-1step"], dagger_rounds=2,
                                        dagger_rows=("FBI visuotactile, object-goal inputs", STATE_BC_ROW))
#: execution noise of the DART demos: the shipped agents' own PPO std (push and reorientation both 0.27), chosen
#: before any run and the only value measured
AGENT_STD = 0.27
# push, the rows a first look needs, on demos collected with execution noise of the shipped agent's own std
# (DART): every row trains on the expert's corrections in states off its path, at collection cost only
# (docs/results.md: FBI 25 -> 47 to 57 %). 36 min on this 2-core CPU, quiet: the quick table of the 25th session
CONFIGS["quick-6k"] = replace(CONFIGS["quick-clean"], demo_execution_noise=AGENT_STD,
                              methods=("FBI visuotactile", "DP3-like"))
# The quick table: quick-6k within the 25 minutes the quick table is given on this CPU. Its two policy fits were
# 30.8 of quick-6k's 35.9 min at 0.15 s a step: 3,500 steps (the cosine rate over 3,500), and the learned rows'
# closed loops in 2 processes, set from the time budget before the run: 24.8 min here, FBI 35.0 % (docs/results.md)
CONFIGS["quick"] = replace(CONFIGS["quick-6k"], policy_steps=3500, eval_workers=2)
# quick-1step's FBI rows on quick-6k's demos and fits (one work folder serves both). No DP3-like row: at one step
# it ran 13 min of closed loop for 8.3 % on quick-clean's demos (it has its 8-step row in quick-6k)
CONFIGS["quick-1step-dart"] = replace(CONFIGS["quick-1step"], demo_execution_noise=AGENT_STD,
                                      methods=("FBI visuotactile", "FBI visuotactile, object-goal inputs"))
# reorientation's FBI and DP3-like rows of medium-cpu, every row at one step, on demos collected with execution
# noise of the reorientation agent's own std: what DART does where the medium goals ask FBI to lead DP3-like
CONFIGS["reorient-dart-1step"] = replace(CONFIGS["medium-cpu"], tasks=("inhand-reorient",),
                                         methods=("FBI visuotactile", "DP3-like"), ablation=False,
                                         data_scale_rows=False, dagger_rounds=0, action_steps=1,
                                         demo_execution_noise=AGENT_STD)
# the paper's scale on one GPU (docs/results.md: the command, the steps and the time at the measured steps/s):
# 1,000 demos per task, 1,024 points, the `paper` preset's DP3-sized networks, 50k steps of batch 128 per fit
CONFIGS["paper-gpu"] = TableConfig(demos=1000, points=1024, preset="paper", f2t_steps=50_000, policy_steps=50_000,
                                   eval_episodes=20, data_scale=(100, 300), device="cuda", dagger_rounds=3,
                                   dagger_episodes=200, state_bc_steps=10_000,
                                   learner={"train.val_every": 5000, "train.ckpt_every": 2000, "train.cuda_graph": True})
# medium's sizes on 5 demos, 20 steps and one episode per seed: the unit costs of docs/results.md's estimate
CONFIGS["probe"] = replace(CONFIGS["medium"], demos=5, f2t_steps=20, policy_steps=20, eval_episodes=1, data_scale=(2,))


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
                      generator="pipelines/paper_table.py", min_frames=horizon, action_ema=cfg.demo_action_ema,
                      execution_noise=cfg.demo_execution_noise)
    if summary["episodes"] < cfg.demos:
        raise RuntimeError(f"{task}: only {summary['episodes']}/{cfg.demos} successful demos in "
                           f"{summary['attempts']} attempts")
    os.replace(partial, out)
    return summary | {"file": str(out)}


def check_demos(rl: Path, cfg: TableConfig) -> None:
    """Refuse demos that another config collected: one work folder holds one set of demos, and a config that
    collects them otherwise (count, moving average, execution noise) would silently reuse them."""
    from fbi_data.trajectory import TrajectoryReader

    want = {"action_ema": (cfg.demo_action_ema, 1.0), "execution_noise": (cfg.demo_execution_noise, 0.0)}
    with TrajectoryReader(rl) as r:
        if len(r) != cfg.demos:
            raise StageError(f"{rl}: {len(r)} demos where this config collects {cfg.demos}: give it another --work")
        for name in r.episode_names:
            attrs = r.raw_group(name).attrs
            for key, (value, default) in want.items():
                if (have := float(attrs.get(key, default))) != value:
                    raise StageError(f"{rl}: episode '{name}': {key} is {have} where this config collects with "
                                     f"{value}: give it another --work")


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


def fit_sets(cfg: TableConfig, model: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The ``--set`` fields of a table's fit of ``model``: the table's learner settings, the policies' own
    (for a policy), the row's ``overrides`` and the step count."""
    policy = cfg.policy_learner if model != "flow2tactile" else {}
    steps = cfg.f2t_steps if model == "flow2tactile" else cfg.policy_steps
    return {**cfg.learner, **policy, **overrides, "train.steps": steps}


def fit_run(store: Path, run: Path, model: str, cfg: TableConfig, overrides: dict[str, Any]) -> dict:
    """``fbi-learn fit`` of one model, continuing from its last checkpoint when one is there."""
    from fbi_learn.config import make_config
    from fbi_learn.train import fit

    sets = fit_sets(cfg, model, overrides)
    rc = make_config(preset_of(cfg, model), [f"{k}={json.dumps(v)}" for k, v in sets.items()], model=model)
    fit(store, run, rc, resume=(run / "checkpoint.pt").exists(), device=cfg.device, progress=True)
    return {"run": str(run), "steps": sets["train.steps"], "overrides": sets}


def fit_stage(st: Stages, name: str, store: Path, run: Path, model: str, cfg: TableConfig,
              overrides: dict[str, Any]) -> dict:
    """The stage ``name`` of :func:`fit_run`, recorded with its preset and settings: a work folder whose fit
    was made with other settings refuses instead of serving it. The Flow2Tactile link is not a setting of the
    fit (it gives the run's evaluations their vision-only mode), so tables with and without that row share fits."""
    sets = {k: v for k, v in fit_sets(cfg, model, overrides).items() if k != "policy.flow2tactile_run"}
    inputs = {"preset": preset_of(cfg, model), **sets}
    result = st.run(name, fit_run, store, run, model, cfg, overrides, inputs=inputs)
    link = overrides.get("policy.flow2tactile_run")
    if link and json.loads((run / "config.json").read_text())["policy"]["flow2tactile_run"] != link:
        raise StageError(f"{run}: fitted without policy.flow2tactile_run={link}, which the vision-only row needs: "
                         "use another work folder")
    return result


def eval_inputs(cfg: TableConfig) -> dict[str, Any]:
    """What a closed-loop stage's numbers depend on besides its run: the protocol and the execution."""
    return {"episodes": cfg.eval_episodes, "seeds": cfg.seeds, "env_options": cfg.eval_env_options,
            "action_steps": cfg.action_steps}


def flow2tactile_report(run: Path) -> dict:
    """``fbi-learn eval``'s held-out contact table of a Flow2Tactile run."""
    from fbi_learn.evaluate import evaluate

    res = evaluate(run, plot=False)
    print(res["text"], flush=True)
    return {"n_windows": res["n_windows"], "episodes": res["episodes"], "table": res["table"]}


def closed_loop_run(run: Path, task: str, cfg: TableConfig) -> dict:
    """``fbi-learn eval RUN --env TASK``: every mode of the run, the paper's protocol."""
    from fbi_learn.closed_loop import closed_loop

    res = closed_loop(run, task, episodes=cfg.eval_episodes, seeds=cfg.seeds, env_options=_eval_options(task, cfg),
                      action_steps=cfg.action_steps, workers=cfg.eval_workers)
    return {mode: _rate(r) for mode, r in res.items()}


def _eval_options(task: str, cfg: TableConfig) -> dict:
    """The env options of the table's closed loops: the checkpoint's, then ``cfg.eval_env_options``."""
    return {**_checkpoint_options(task), **cfg.eval_env_options}


def _rate(r: dict) -> dict:
    """The table's record of one ``evaluate`` result on the task's own object: first-touch and held success."""
    (obj,) = r["objects"].values()
    keys = ("success_mean", "success_std", "success_held_mean", "success_held_std", "episodes", "seeds")
    return {k: r[k] for k in keys} | {"per_seed": obj["per_seed"], "per_seed_held": obj["per_seed_held"],
                                      "dropped": obj["dropped"]}


def _evaluate(policy, task: str, cfg: TableConfig, obs_fn=None) -> dict:
    from fbi_data.envs.closed_loop import evaluate

    kw = {"obs_fn": obs_fn} if obs_fn is not None else {}
    return _rate(evaluate(policy, task, cfg.eval_episodes, cfg.seeds, env_options=_eval_options(task, cfg), **kw))


def random_run(task: str, cfg: TableConfig) -> dict:
    """Uniform random actions under the same protocol and execution as the policies: the level a
    policy that learnt nothing reaches (the shipped reorientation agent turns the cube by shaking it)."""
    from fbi_data.envs import make_env
    from fbi_data.envs.closed_loop import RandomPolicy

    act_dim = make_env(task, **_eval_options(task, cfg)).action_space.shape[0]
    return _evaluate(RandomPolicy(act_dim, policy_chunk(cfg)), task, cfg)


def expert_run(task: str, cfg: TableConfig) -> dict:
    """The demos' PPO expert executing its own plan of the policies' chunk length (planned on a twin
    of the env): what the table's execution leaves of the demonstrator."""
    from pipelines.evaluate import ExpertPlanner, simulator_state
    from pipelines.ppo_train import load_agent

    agent = load_agent(TASKS[task])[0]
    return _evaluate(ExpertPlanner(agent, task, policy_chunk(cfg), _eval_options(task, cfg)), task, cfg, simulator_state)


def fit_state_bc_run(rl: Path, run: Path, policy_run: Path, cfg: TableConfig, object_features: str = "pose") -> dict:
    """The state-MLP baseline on the training demos of ``policy_run`` (the same split), the same chunk;
    ``object_features``: :class:`fbi_learn.state_bc.StateBCConfig`'s (``relative`` for :data:`CLOUD_BC_ROW`)."""
    from fbi_data.trajectory import TrajectoryReader
    from fbi_learn.state_bc import StateBCConfig, fit_state_bc

    with TrajectoryReader(rl) as r:
        names = [r.episode_names[i] for i in json.loads((policy_run / "meta.json").read_text())["train_episodes"]]
    fit_state_bc(rl, run, StateBCConfig(n_action_steps=policy_chunk(cfg), steps=cfg.state_bc_steps,
                                        object_features=object_features), names)
    return {"run": str(run), "episodes": len(names)}


def state_bc_closed_loop(run: Path, task: str, cfg: TableConfig) -> dict:
    """A state-BC run (fitted with :func:`policy_chunk` actions a prediction) as ``fbi-learn eval RUN --env``
    runs it, on the simulator's state."""
    return closed_loop_run(run, task, cfg)["state-bc"]


def cloud_bc_closed_loop(run: Path, task: str, cfg: TableConfig, store: Path) -> dict:
    """:data:`CLOUD_BC_ROW`: a ``relative`` state baseline observing the clouds rendered as ``store``'s, with
    the median palm-plane error (mm) of its estimate."""
    from statistics import median

    from fbi_data.dataset import open_dataset
    from fbi_learn.closed_loop import CloudStateObserver
    from fbi_learn.state_bc import StateBCPolicy

    policy = StateBCPolicy(run)
    obs_fn = CloudStateObserver(policy.config, dict(open_dataset(store).attrs))
    res = _evaluate(policy, task, cfg, obs_fn)
    return res | {"estimate_error_mm": float(median(obs_fn.position_errors_mm))}


def dagger_runs(task: str, tdir: Path, first: Path, cfg: TableConfig, st: Stages, name: str) -> dict:
    """Corrective rounds of ``pipelines/dagger.py`` for one learner, each round's learner in closed loop."""
    from fbi_learn.state_bc import is_state_bc_run
    from pipelines.dagger import DaggerConfig, run_dagger

    x = _execution(cfg)
    fn = state_bc_closed_loop if is_state_bc_run(first) else (lambda *a: closed_loop_run(*a)["visuotactile"])

    def closed_loop_of(r: int, run: Path) -> dict:  # each round's learner before the next round is collected
        return st.run(f"closed loop dagger {name} {task}{x} round {r}", fn, run, task, cfg, inputs=eval_inputs(cfg))

    res = run_dagger(TASKS[task], first, tdir / f"dagger_{name}{_execution(cfg, '_')}",
                     DaggerConfig(cfg.dagger_rounds, cfg.dagger_episodes, cfg.action_steps, cfg.device, cfg.eval_workers),
                     store=tdir / "dataset.zarr", demos=tdir / "rl.h5", stages=st, tag=f"{name} {task}{x}",
                     after_round=closed_loop_of)
    rows = {str(r): row for r, row in enumerate(res["after_round"], start=1)}
    return {"rounds": res["rounds"], "rows": rows, "episodes_per_round": cfg.dagger_episodes}


# --- the table ------------------------------------------------------------------------------


def _learner_config(cfg: TableConfig):
    from fbi_learn.config import make_config

    sets = fit_sets(cfg, "policy", {})
    return make_config(preset_of(cfg, "policy"), [f"{k}={json.dumps(v)}" for k, v in sets.items()])


def demo_horizon(cfg: TableConfig) -> int:
    """Frames a demo must have at least: the policy horizon of the table's learner settings."""
    return _learner_config(cfg).data.horizon


def policy_chunk(cfg: TableConfig) -> int:
    """Actions each prediction runs (``action_steps``, else ``data.n_action_steps``): the execution of every row."""
    return cfg.action_steps or _learner_config(cfg).data.n_action_steps


def _execution(cfg: TableConfig, sep: str = " ") -> str:
    """The suffix of the stage names (``sep`` " ") and of the run folders and table files (``sep`` "_") that
    depend on ``action_steps``; none for the learner's own execution."""
    return "" if cfg.action_steps is None else f"{sep}x{cfg.action_steps}"


def run_table(cfg: TableConfig, work: Path) -> dict:
    """Every stage into ``work`` (skipping finished ones); returns the table document."""
    work.mkdir(parents=True, exist_ok=True)
    st = Stages(work)
    horizon = demo_horizon(cfg)
    doc: dict[str, Any] = {"config": asdict(cfg), "horizon": horizon, "chunk": policy_chunk(cfg), "main": {},
                           "references": {}, "flow2tactile": {}, "dagger": {}}
    for task in cfg.tasks:
        tdir = work / SHORT[task]
        tdir.mkdir(exist_ok=True)
        rl, store = tdir / "rl.h5", tdir / "dataset.zarr"
        doc.setdefault("collect", {})[task] = st.run(f"collect {task}", collect_demos, task, rl, cfg, horizon)
        check_demos(rl, cfg)
        st.run(f"replay {task}", replay_demos, rl, store, cfg.points, inputs={"points": cfg.points})
        f2t = tdir / "run_flow2tactile"
        if cfg.needs_flow2tactile:
            fit_stage(st, f"fit f2t {task}", store, f2t, "flow2tactile", cfg, {})
            doc["flow2tactile"][task] = st.run(f"eval f2t {task}", flow2tactile_report, f2t)
        names = dict.fromkeys(METHOD_ROWS[m][0] for m in cfg.methods)
        names = {n: METHODS[n] for n in names}
        if cfg.ablation and task == ABLATION_TASK:
            names |= {n: o for n, o in ABLATION.values()}
        runs = {name: tdir / f"run_{name}" for name in names}
        for name, overrides in names.items():
            link = ({"policy.flow2tactile_run": str(f2t)}
                    if overrides["policy.tactile"] == "tactile" and "FBI vision-only" in cfg.methods else {})
            fit_stage(st, f"fit {name} {task}", store, runs[name], "policy", cfg, overrides | link)
        x = _execution(cfg)
        ev = eval_inputs(cfg)
        results = {name: st.run(f"closed loop {name} {task}{x}", closed_loop_run, runs[name], task, cfg, inputs=ev)
                   for name in names}
        doc["main"][task] = {label: results[METHOD_ROWS[label][0]][METHOD_ROWS[label][1]] for label in cfg.methods}
        suffix = _execution(cfg, "_")
        bc, cloud_bc = tdir / f"run_state_bc{suffix}", tdir / f"run_state_bc_cloud{suffix}"
        split = next(iter(runs.values()))
        bc_steps = {"steps": cfg.state_bc_steps, "chunk": policy_chunk(cfg)}
        st.run(f"fit state-bc {task}{x}", fit_state_bc_run, rl, bc, split, cfg, inputs=bc_steps)
        st.run(f"fit state-bc-cloud {task}{x}", fit_state_bc_run, rl, cloud_bc, split, cfg, "relative", inputs=bc_steps)
        doc["references"][task] = {
            EXPERT_ROW: st.run(f"closed loop expert {task}{x}", expert_run, task, cfg, inputs=ev),
            STATE_BC_ROW: st.run(f"closed loop state-bc {task}{x}", state_bc_closed_loop, bc, task, cfg, inputs=ev),
            CLOUD_BC_ROW: st.run(f"closed loop state-bc-cloud {task}{x}", cloud_bc_closed_loop, cloud_bc, task, cfg,
                                 store, inputs=ev),
            RANDOM_ROW: st.run(f"closed loop random {task}{x}", random_run, task, cfg, inputs=ev)}
        if cfg.ablation and task == ABLATION_TASK:
            doc["ablation"] = {label: results[run]["visuotactile"] for label, (run, _) in ABLATION.items()}
        if cfg.dagger_rounds:
            doc["dagger"][task] = {
                label: dagger_runs(task, tdir, bc if label == STATE_BC_ROW else runs[METHOD_ROWS[label][0]], cfg, st,
                                   "state-bc" if label == STATE_BC_ROW else METHOD_ROWS[label][0])
                for label in cfg.dagger_rows}
    if cfg.data_scale_rows:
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
            fit_stage(st, f"fit f2t {task} {n}ep", tdir / "dataset.zarr", run, "flow2tactile", cfg,
                      {"data.episodes": n})
            reports[n] = st.run(f"eval f2t {task} {n}ep", flow2tactile_report, run)
        reports[n_train] = doc["flow2tactile"][task]
        out[task] = {str(n): scale_f1(reports[n]) for n in sorted(reports)}
    return out


def _data_scale(cfg: TableConfig, work: Path, st: Stages, doc: dict) -> dict:
    """The best method of the main table (mean success over the tasks) retrained on fewer episodes."""
    task = ABLATION_TASK if ABLATION_TASK in cfg.tasks else cfg.tasks[0]
    best = max(cfg.methods, key=lambda m: sum(doc["main"][t][m]["success_mean"] for t in cfg.tasks))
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
        fit_stage(st, f"fit {run_name} {task} {n}ep", store, run, "policy", cfg, overrides)
        rows[str(n)] = st.run(f"closed loop {run_name} {task} {n}ep{_execution(cfg)}", closed_loop_run, run, task,
                              cfg, inputs=eval_inputs(cfg))[mode]
    rows[str(n_train)] = doc["main"][task][best]
    return {"method": best, "task": task, "rows": rows}


def _actions(doc: dict) -> str:
    return f"{doc['chunk']} action" + ("s" if doc["chunk"] != 1 else "")


def _pct(r: dict) -> str:
    return f"{100 * r['success_mean']:.1f} ± {100 * r['success_std']:.1f}"


def _cell(r: dict) -> str:
    """First-touch and held success of a row, ``first / held``."""
    return f"{_pct(r)} / {100 * r['success_held_mean']:.1f} ± {100 * r['success_held_std']:.1f}"


def table_rows(doc: dict) -> dict[str, dict[str, dict]]:
    """label -> task -> rate of the main table: the methods, then the reference rows."""
    tasks = list(doc["main"])
    rows = {m: {t: doc["main"][t][m] for t in tasks} for m in next(iter(doc["main"].values()))}
    return rows | {ref: {t: doc["references"][t][ref] for t in tasks} for ref in REFERENCE_ROWS}


def format_table(doc: dict) -> str:
    """Markdown: the main table, the ablation, the data-scale row and the Flow2Tactile report."""
    tasks = list(doc["main"])
    seeds, eps = doc["config"]["seeds"], doc["config"]["eval_episodes"]
    title = (f"Closed-loop success (%), mean ± std over {len(seeds)} seeds x {eps} episodes (0.1 rad / 1 mm): first touch / "
             f"held (within the threshold for 5 control steps); every row runs {_actions(doc)} per prediction, "
             "no smoothing")
    out = [title, "", "| method | " + " | ".join(SHORT[t] for t in tasks) + " | average (first touch) |",
           "|---" * (len(tasks) + 2) + "|"]
    for m, by_task in table_rows(doc).items():
        avg = sum(r["success_mean"] for r in by_task.values()) / len(tasks)
        out.append(f"| {m} | " + " | ".join(_cell(by_task[t]) for t in tasks) + f" | {100 * avg:.1f} |")
    for task, learners in doc.get("dagger", {}).items():
        out += ["", f"Corrective rounds (DAgger), {SHORT[task]}: each round adds "
                f"{doc['config']['dagger_episodes']} learner episodes labelled by the expert", "",
                "| learner | round 0 (demos only) | " + " | ".join(f"round {r}" for r in next(iter(learners.values()))["rows"])
                + " |", "|---" * (len(next(iter(learners.values()))["rows"]) + 2) + "|"]
        for label, d in learners.items():
            first = table_rows(doc)[label][task]
            out.append(f"| {label} | {_cell(first)} | " + " | ".join(_cell(r) for r in d["rows"].values()) + " |")
    if "ablation" in doc:
        out += ["", f"Tactile input ({SHORT[ABLATION_TASK]}), FBI visuotactile", "", "| tactile | success (%) |",
                "|---|---|"] + [f"| {k} | {_cell(r)} |" for k, r in doc["ablation"].items()]
    if "data_scale" in doc:
        ds = doc["data_scale"]
        out += ["", f"Data scale ({SHORT[ds['task']]}), {ds['method']}", "", "| training demos | success (%) |",
                "|---|---|"]
        out += [f"| {n} | {_cell(r)} |" for n, r in sorted(ds["rows"].items(), key=lambda kv: int(kv[0]))]
        dg = doc.get("dagger", {}).get(ds["task"], {}).get(ds["method"])
        if dg:
            n = max(int(k) for k in ds["rows"])
            out += [f"| {n} + {int(r) * dg['episodes_per_round']} corrective (DAgger round {r}) | {_cell(x)} |"
                    for r, x in dg["rows"].items()]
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
    """Bar charts with error bars (std over seeds): every row per task (first touch, and held as the
    darker inner bar), then the ablation, the data scale and Flow2Tactile's F1 where the table has them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(doc["main"])
    rows = table_rows(doc)
    scale = doc.get("flow2tactile_scale")
    dagger = {(task, label): d for task, learners in doc.get("dagger", {}).items() for label, d in learners.items()}
    panels = (["main"] + [k for k in ("ablation", "data_scale") if k in doc] + (["dagger"] if dagger else [])
              + (["f2t"] if scale else []))
    ratios = [1.2 + 0.25 * len(rows) * len(tasks) / 2] + [1.0] * (len(panels) - 1)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * sum(ratios) / 1.3 + 1.5, 4.6),
                             gridspec_kw={"width_ratios": ratios}, squeeze=False)
    axes = list(axes[0])
    ax = axes[0]
    width = 0.8 / len(rows)
    colours = {m: {EXPERT_ROW: "0.3", STATE_BC_ROW: "0.55", CLOUD_BC_ROW: "C9", RANDOM_ROW: "0.75"}.get(m, f"C{i}")
               for i, m in enumerate(rows)}
    for i, (m, by_task) in enumerate(rows.items()):
        x = np.arange(len(tasks)) + (i - (len(rows) - 1) / 2) * width
        colour = colours[m]
        b = ax.bar(x, [100 * by_task[t]["success_mean"] for t in tasks], width,
                   yerr=[100 * by_task[t]["success_std"] for t in tasks], capsize=2, label=m, color=colour,
                   alpha=0.45 if m in REFERENCE_ROWS else 0.6, hatch="//" if m == RANDOM_ROW else None)
        ax.bar_label(b, fmt="%.0f", fontsize=7)
        ax.bar(x, [100 * by_task[t]["success_held_mean"] for t in tasks], width * 0.45, color=colour)
    ax.set_xticks(range(len(tasks)), [SHORT[t] for t in tasks])
    ax.set_title("closed-loop success: first touch (bar), held (inner bar)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0) if len(panels) == 1 else None)

    def bars(ax, rows: dict, title: str, xlabel: str | None = None) -> None:
        b = ax.bar(range(len(rows)), [100 * r["success_mean"] for r in rows.values()],
                   yerr=[100 * r["success_std"] for r in rows.values()], capsize=3, color="tab:gray")
        ax.bar(range(len(rows)), [100 * r["success_held_mean"] for r in rows.values()], 0.35, color="0.25")
        ax.bar_label(b, fmt="%.0f", fontsize=8)
        ax.set_xticks(range(len(rows)), [k.replace(" ", "\n") for k in rows], fontsize=8)
        ax.set_title(title, fontsize=9)
        if xlabel:
            ax.set_xlabel(xlabel)

    k = 1
    if "ablation" in doc:
        bars(axes[k], doc["ablation"], f"tactile input ({SHORT[ABLATION_TASK]})")
        k += 1
    if "data_scale" in doc:
        ds = doc["data_scale"]
        series = dict(sorted(ds["rows"].items(), key=lambda kv: int(kv[0])))
        dg = doc.get("dagger", {}).get(ds["task"], {}).get(ds["method"])
        series |= {f"+DAgger {r}": x for r, x in (dg["rows"].items() if dg else [])}
        bars(axes[k], series, f"data scale ({SHORT[ds['task']]}, {ds['method']})", "training demos")
        k += 1
    if dagger:  # success by corrective round, round 0 being the learner of the main table
        ax = axes[k]
        for (task, label), d in dagger.items():
            series = [rows[label][task]] + list(d["rows"].values())
            r = np.arange(len(series))
            marker = "o" if tasks.index(task) == 0 else "s"
            ax.errorbar(r, [100 * x["success_mean"] for x in series], [100 * x["success_std"] for x in series],
                        fmt=f"-{marker}", color=colours[label], capsize=3, label=f"{SHORT[task]}: {label}")
            ax.plot(r, [100 * x["success_held_mean"] for x in series], "--", color=colours[label])
        ax.set_xticks(r, [str(x) for x in r])
        ax.set_xlabel(f"corrective rounds ({doc['config']['dagger_episodes']} learner episodes each)")
        ax.set_title("DAgger: first touch (solid), held (dashed)", fontsize=9)
        ax.legend(fontsize=6)
        k += 1
    seeds, eps = doc["config"]["seeds"], doc["config"]["eval_episodes"]
    for a in axes[:k]:
        a.set_ylim(0, 105)
        a.set_ylabel("success (%)")
    if scale:
        ax = axes[k]
        for i, (task, rows_f1) in enumerate(scale.items()):
            n = [int(key) for key in rows_f1]
            for label, style in zip(F2T_SCALE_ROWS, ("-o", ":^", "--s")):
                ax.plot(n, [rows_f1[key][label] for key in rows_f1], style, color=f"C{i}", label=f"{SHORT[task]}: {label}")
        ax.axhline(0.5, color="k", lw=0.8, ls=":")
        ax.text(ax.get_xlim()[0], 0.51, " goal (issue 19)", fontsize=7, va="bottom")
        ax.set_xscale("log")
        ticks = sorted({int(key) for rows_f1 in scale.values() for key in rows_f1})
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_ylim(0, 1)
        ax.set_xlabel("training demos")
        ax.set_ylabel("held-out contact F1 (calibrated)")
        ax.set_title("Flow2Tactile data scale", fontsize=9)
        ax.legend(fontsize=6)
    fig.suptitle(f"mean ± std over {len(seeds)} seeds x {eps} episodes (0.1 rad / 1 mm), "
                 f"{_actions(doc)} per prediction, no smoothing", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", required=True, help="working directory of every stage (a rerun resumes it)")
    p.add_argument("--config", choices=sorted(CONFIGS), default="smoke")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads of the fits and policies (default: torch's; 1 where other jobs keep the cores busy)")
    p.add_argument("--eval-workers", type=int, default=1,
                   help="processes of each learned row's closed loop (TableConfig.eval_workers; the numbers do not depend on it)")
    a = p.parse_args(argv)
    if a.eval_workers < 1:
        p.error(f"--eval-workers must be >= 1, got {a.eval_workers}")
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    work = Path(a.work)
    t0 = time.time()
    try:
        doc = run_table(replace(CONFIGS[a.config], eval_workers=a.eval_workers), work)
    except StageError as exc:
        print(f"paper_table: error: {exc}", file=sys.stderr)
        return 1
    doc["name"] = a.config
    text = format_table(doc)
    name = "table" + _execution(CONFIGS[a.config], "_")  # tables of one work folder's fits, apart
    _write_json(work / f"{name}.json", doc)
    (work / f"{name}.md").write_text(text + "\n")
    draw_table(doc, work / f"{name}.png")
    print("\n" + text)
    print("\n| stage | wall time (s) |\n|---|---|")
    for k, v in doc["times_s"].items():
        print(f"| {k} | {v:.1f} |")
    print(f"| total (this run, finished stages skipped) | {time.time() - t0:.1f} |")
    print(f"\nwritten: {work}/{name}.md, {name}.json, {name}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
