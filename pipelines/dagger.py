"""Corrective data (DAgger): the learner drives, the PPO expert labels, replay adds the episodes.

    python pipelines/dagger.py --store runs/table/push/dataset.zarr --run runs/table/push/run_fbi \\
        --expert pipelines/checkpoints/inhand-push --work runs/dagger_push --rounds 3 --episodes 40

A policy trained on demonstrations sees, in closed loop, states no demonstration visited and drifts
(Ross et al. 2011). Each round here runs the current learner in the task on corrective seeds of
their own (:func:`fbi_data.envs.seeds.dagger_seed`), records every state it visits with the expert's
action there as the label (the expert's mean action on the env's observation), writes those
episodes as an ``fbi-rl`` file, adds them to a copy of the store with ``fbi-data replay --append``
(the same layout, cameras and contact as the demos) and refits the learner from scratch on the
grown store with the first run's settings. The learner runs as its closed loop will run it
(``--action-steps``: the first K actions of each prediction; 1 re-plans at every control step).
Every stage is recorded in ``WORK/stages/`` (the table's :class:`~pipelines.paper_table.Stages`):
a rerun skips finished ones and resumes the cut-off one (the round's file is written whole, the
append continues, the fit resumes).

Learners: an ``fbi-learn`` policy run (observed as replay observes, :mod:`fbi_learn.closed_loop`)
or a state-MLP baseline run of :mod:`fbi_learn.state_bc`, with ``--demos`` (retrained on the
demos' file and every round's file).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import shutil
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from fbi_data.envs import make_env  # noqa: E402
from fbi_data.envs.closed_loop import SmoothingConfig, run_episode  # noqa: E402
from fbi_data.envs.seeds import dagger_seed  # noqa: E402
from fbi_data.trajectory import TrajectoryHeader, TrajectoryWriter  # noqa: E402
from pipelines.collect import episode_from_frames, success_of  # noqa: E402
from pipelines.stages import Stages  # noqa: E402

#: expert(obs (O,) float32) -> action (A,) in [-1, 1]
Expert = Callable[[np.ndarray], np.ndarray]


@dataclass
class DaggerConfig:
    """Sizes of a DAgger run (defaults in one place)."""

    rounds: int = 3
    """Corrective rounds after the first learner."""
    episodes: int = 40
    """Learner episodes per round."""
    action_steps: int | None = None
    """Actions the learner runs per prediction in its rounds (the first of each predicted chunk; 1 re-plans at
    every control step), as its closed loop runs it. None: the run's own chunk."""
    device: str = "cpu"
    """Where the refits train."""
    workers: int = 1
    """Spawned processes collecting a round's learner episodes (one torch thread each); each episode depends
    on its seed alone, so the round's file is the one-process one's."""

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.episodes < 1:
            raise ValueError(f"DaggerConfig: rounds and episodes must be >= 1, got {self.rounds} / {self.episodes}")
        if self.workers < 1:
            raise ValueError(f"DaggerConfig: workers must be >= 1, got {self.workers}")
        if self.action_steps is not None and self.action_steps < 1:
            raise ValueError(f"DaggerConfig: action_steps must be >= 1, got {self.action_steps}")


class _Recorder:
    """``on_step`` of :func:`run_episode`: the full state before each action and the expert's label there."""

    def __init__(self, expert: Expert):
        self.expert = expert
        self.frames: dict[str, list] = {k: [] for k in ("qpos", "qvel", "ctrl", "labels")}

    def __call__(self, env, action: np.ndarray) -> None:
        f = self.frames
        f["qpos"].append(env.data.qpos.copy())
        f["qvel"].append(env.data.qvel.copy())
        f["ctrl"].append(env.action_to_ctrl(action))
        f["labels"].append(np.asarray(self.expert(env.observation()), np.float64))

    def episode(self, env, name: str, info: dict, seed: int):
        f = self.frames
        f["qpos"].append(env.data.qpos.copy())  # the terminal state, labelled like the last one
        f["qvel"].append(env.data.qvel.copy())
        f["ctrl"].append(env.data.ctrl.copy())
        f["labels"].append(np.asarray(self.expert(env.observation()), np.float64))
        ep = episode_from_frames(env, name, f["qpos"], f["qvel"], f["ctrl"], f["labels"], success_of(info))
        ep.extra_attrs.update(seed=int(seed), generator="pipelines/dagger.py", min_error=float(info["min_error"]),
                              first_touch=bool(info["is_success"]), dropped=bool(info["dropped"]))
        return ep


class _Collector:
    """One process's learner, its observer, the expert and the env of a round's episodes."""

    def __init__(self, make_learner: Callable[[], tuple], expert_dir: Path, task: str, env_options: dict):
        from pipelines.ppo_train import load_agent

        self.learner, self.obs_fn = make_learner()
        agent = load_agent(expert_dir)[0]
        self.expert: Expert = lambda o: agent.act(o[None])[0]
        self.env, self.task = make_env(task, **env_options), task

    def episode(self, round_: int, i: int, smoothing: SmoothingConfig | None):
        """Episode ``i`` of round ``round_`` (its seed: :func:`dagger_seed`) and the learner's final info."""
        seed = dagger_seed(round_, i)
        rec = _Recorder(self.expert)
        info = run_episode(self.env, self.learner, seed, self.obs_fn, smoothing, on_step=rec)
        ep = rec.episode(self.env, f"dagger_r{round_:02d}_{i:04d}", info, seed)
        ep.extra_attrs.update(env=self.task, env_options=json.dumps(self.env.options()), dagger_round=round_)
        return ep, info


_COLLECTOR: _Collector | None = None  # this collection process's


def _start_collector(*args) -> None:
    global _COLLECTOR
    import torch

    torch.set_num_threads(1)  # a process per core
    _COLLECTOR = _Collector(*args)


def _collect_episode(round_: int, i: int, smoothing: SmoothingConfig | None):
    return _COLLECTOR.episode(round_, i, smoothing)


def collect_corrections(make_learner: Callable[[], tuple], expert_dir: Path, task: str, env_options: dict, out: Path,
                        round_: int, episodes: int, smoothing: SmoothingConfig | None = None, workers: int = 1) -> dict:
    """``episodes`` learner episodes labelled by the PPO expert of ``expert_dir``, written whole to ``out``
    (names ``dagger_rRR_EEEE``), here or by ``workers`` spawned processes (the same file); returns the
    learner's success rates on them. ``make_learner()``: (chunk policy, obs_fn), a picklable maker (a
    ``functools.partial`` of :func:`learner_of`)."""
    from tqdm import tqdm

    env = make_env(task, **env_options)
    header = TrajectoryHeader(hand=env.config.hand, control_hz=env.config.control_hz,
                              joint_names=list(env.scene.hand.joint_names), model_xml=env.scene.xml)
    partial_file = out.with_name(out.stem + ".partial.h5")
    args = (make_learner, expert_dir, task, env_options)
    bar = tqdm(total=episodes, desc=f"dagger round {round_}", unit="ep")
    infos = []
    with TrajectoryWriter(partial_file, header) as w, contextlib.ExitStack() as stack:
        if workers > 1:
            pool = stack.enter_context(ProcessPoolExecutor(min(workers, episodes), mp_context=mp.get_context("spawn"),
                                                           initializer=_start_collector, initargs=args))
            done = (f.result() for f in [pool.submit(_collect_episode, round_, i, smoothing) for i in range(episodes)])
        else:
            collector = _Collector(*args)
            done = (collector.episode(round_, i, smoothing) for i in range(episodes))
        for ep, info in done:  # in the episodes' order
            w.write_episode(ep)
            infos.append(info)
            bar.update()
    bar.close()
    os.replace(partial_file, out)
    return {"file": str(out), "episodes": episodes,
            "learner_success": float(np.mean([i["is_success"] for i in infos])),
            "learner_success_held": float(np.mean([i["is_success_held"] for i in infos]))}


def append_to_store(rl: Path, store: Path) -> dict:
    """``fbi-data replay --append`` of a round's file into the store, with the store's own settings
    (continuing a cut-off append)."""
    from fbi_data.dataset import open_dataset
    from fbi_data.replay import ReplayConfig, replay

    cfg = ReplayConfig.from_store_attrs(dict(open_dataset(store).attrs), rl, store, append=True, progress=False)
    summary = replay(cfg)
    return {"store": str(store), "episodes": open_dataset(store).num_episodes, "frames_added": summary.frames}


def refit(store: Path, first_run: Path, run: Path, device: str = "cpu") -> dict:
    """The learner of ``first_run`` trained again from scratch on ``store`` (resuming a cut-off fit)."""
    from fbi_learn.config import RunConfig
    from fbi_learn.train import fit

    cfg = RunConfig.load(first_run / "config.json")
    fit(store, run, cfg, resume=(run / "checkpoint.pt").exists(), device=device, progress=True)
    return {"run": str(run)}


def refit_state_bc(files: list[str], first_run: Path, run: Path) -> dict:
    """The state-BC baseline of ``first_run`` trained again on the demos it was trained on (its episodes of
    the first file) and every round's file."""
    from fbi_learn.state_bc import StateBCConfig, fit_state_bc

    meta = json.loads((first_run / "config.json").read_text())
    fit_state_bc(files, run, StateBCConfig(**meta["config"]), meta.get("episodes"))
    return {"run": str(run)}


def learner_of(run: Path, store: Path | None, action_steps: int | None = None):
    """(chunk policy, obs_fn) of a policy run or a state-BC run, running ``action_steps`` actions per
    prediction (None: the run's own chunk)."""
    from fbi_learn.state_bc import StateBCPolicy, StateObserver, is_state_bc_run

    if is_state_bc_run(run):
        policy = StateBCPolicy(run, action_steps)
        return policy, StateObserver(policy.config)
    from fbi_data.dataset import open_dataset
    from fbi_learn.closed_loop import FBIPolicy, ReplayObserver

    return FBIPolicy(run, "visuotactile", action_steps=action_steps), ReplayObserver(dict(open_dataset(store).attrs))


def run_dagger(expert_dir: Path, first_run: Path, work: Path, cfg: DaggerConfig, store: Path | None = None,
               demos: Path | None = None, stages=None, tag: str | None = None,
               after_round: Callable[[int, Path], Any] | None = None) -> dict:
    """Every round into ``work``; returns ``{"runs": [first, round 1, ...], "rounds": [...]}``. A policy
    learner needs ``store`` (copied to ``work/dataset.zarr`` once, then grown); a state-BC learner
    needs ``demos`` (the ``fbi-rl`` file it was trained on). ``stages``: a :class:`Stages` to record the
    rounds in (default: ``work/stages``), their names told apart by ``tag`` (default: the folder's name).
    ``after_round(r, run)`` runs after each round's refit, before the next round is collected (the table's
    closed loop of each round); the results are under ``"after_round"``."""
    from fbi_learn.state_bc import is_state_bc_run
    from pipelines.ppo_train import load_agent

    work.mkdir(parents=True, exist_ok=True)
    st = stages or Stages(work)
    acfg = load_agent(expert_dir)[1]
    task, options = acfg["args"]["env"], acfg["args"]["env_options"]
    state_bc = is_state_bc_run(first_run)
    if state_bc and demos is None or not state_bc and store is None:
        raise ValueError("run_dagger: a policy learner needs its store, a state-BC learner its demos file")
    grown = work / "dataset.zarr"
    if not state_bc and not grown.exists():
        tmp = work / "dataset.copying.zarr"
        shutil.rmtree(tmp, ignore_errors=True)  # this function's own half-made copy
        shutil.copytree(store, tmp)
        os.replace(tmp, grown)
    tag = tag or work.name
    runs, rounds, files, after = [first_run], [], [str(demos)] if state_bc else [], []
    for r in range(1, cfg.rounds + 1):
        learner = partial(learner_of, runs[-1], grown if not state_bc else None, cfg.action_steps)
        rl = work / f"round{r}.h5"
        rounds.append(st.run(f"dagger {tag} collect {r}", collect_corrections, learner, expert_dir, task, options, rl,
                             r, cfg.episodes, None, cfg.workers))
        run = work / f"run_round{r}"
        files.append(str(rl))
        if state_bc:
            st.run(f"dagger {tag} fit {r}", refit_state_bc, list(files), first_run, run)
        else:
            st.run(f"dagger {tag} append {r}", append_to_store, rl, grown)
            st.run(f"dagger {tag} fit {r}", refit, grown, first_run, run, cfg.device)
        runs.append(run)
        if after_round is not None:
            after.append(after_round(r, run))
    return {"task": task, "runs": [str(r) for r in runs], "rounds": rounds, "after_round": after}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--expert", required=True, help="PPO checkpoint directory of the task (labels the states)")
    p.add_argument("--run", required=True, help="the first learner: an fbi-learn policy run or a state-BC run")
    p.add_argument("--store", help="the store the policy run was trained on (copied into WORK, then grown)")
    p.add_argument("--demos", help="the fbi-rl file a state-BC run was trained on")
    p.add_argument("--work", required=True, help="working directory of every round (a rerun resumes it)")
    p.add_argument("--rounds", type=int, default=DaggerConfig.rounds)
    p.add_argument("--episodes", type=int, default=DaggerConfig.episodes)
    p.add_argument("--action-steps", type=int, default=None,
                   help="actions the learner runs per prediction in its rounds (default: the run's own chunk)")
    p.add_argument("--device", default=DaggerConfig.device, help="where the refits train (cpu, cuda)")
    p.add_argument("--workers", type=int, default=DaggerConfig.workers,
                   help="processes collecting a round's learner episodes (the same file as one)")
    a = p.parse_args(argv)
    try:
        res = run_dagger(Path(a.expert), Path(a.run), Path(a.work),
                         DaggerConfig(a.rounds, a.episodes, a.action_steps, a.device, a.workers),
                         Path(a.store) if a.store else None, Path(a.demos) if a.demos else None)
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        print(f"dagger: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
