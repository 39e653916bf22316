"""The whole FBI chain end to end, small enough for this CPU, and the table it ends in.

    python pipelines/run_chain.py --work /tmp/chain                 # small: minutes on a CPU
    python pipelines/run_chain.py --work /data/chain --config large --device cuda   # GPU

Stages (each a command a user could type; the script stops at the first that fails,
naming what is missing):

1. PPO demonstrations: load the checkpoint (``--train-steps N`` trains one instead)
2. ``pipelines/collect.py``: successful episodes -> ``rl.h5`` (fbi-rl)
3. ``fbi-data replay``: tactile labels + point clouds -> ``dataset.zarr``
4. ``fbi-learn fit --model flow2tactile`` and ``--model policy``
5. ``fbi-learn eval RUN --env ...``: closed-loop success, 3 seeds x 20 episodes
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


@dataclass
class ChainConfig:
    """Sizes of one chain run (``small`` here, ``large`` documents the GPU run)."""

    env: str = "inhand-push"
    checkpoint: str = str(ROOT / "pipelines" / "checkpoints" / "inhand-push")
    episodes: int = 3
    points: int = 256
    fit_steps: int = 20
    batch_size: int = 8
    train_steps: int = 0
    """PPO steps to train first (0: load ``checkpoint``)"""
    eval_episodes: int = 5
    """closed-loop episodes per seed (3 seeds; the paper's protocol is 20)"""


CONFIGS = {
    "small": ChainConfig(),
    # what the paper-scale run needs: a GPU, about a day for the learners
    "large": ChainConfig(episodes=1000, points=1024, fit_steps=100_000, batch_size=128, eval_episodes=20),
}


class StageError(RuntimeError):
    """A stage could not run; the message names the missing piece."""


def _run(stage: str, cmd: list[str]) -> float:
    """Run one stage command; returns its wall time (s)."""
    print(f"\n[{stage}] $ {' '.join(cmd)}", flush=True)
    t0 = time.time()
    proc = subprocess.run(cmd, cwd=ROOT)
    if proc.returncode != 0:
        raise StageError(f"stage '{stage}' failed (exit {proc.returncode}): {' '.join(cmd)}")
    return time.time() - t0


def run_chain(cfg: ChainConfig, work: Path, device: str = "cpu", times: dict | None = None) -> dict:
    """Run every stage into ``work``; returns the config and per-stage wall times (s), which
    also fill ``times`` as stages finish (so a failed run still reports the stages before)."""
    work.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    times, ckpt = ({} if times is None else times), Path(cfg.checkpoint)
    if cfg.train_steps > 0:
        ckpt = work / "ppo"
        times["ppo"] = _run("ppo", [py, "pipelines/ppo_train.py", "--env", cfg.env, "--total-steps", str(cfg.train_steps),
                                    "--run-dir", str(ckpt), "--no-progress"])
    elif not (ckpt / "agent.pt").exists():
        raise StageError(f"stage 'ppo': no checkpoint at {ckpt} (train one with --train-steps N)")
    rl = work / "rl.h5"
    times["collect"] = _run("collect", [py, "pipelines/collect.py", "--checkpoint", str(ckpt), "--episodes",
                                        str(cfg.episodes), "--only-success", "--out", str(rl), "--no-progress"])
    store = work / "dataset.zarr"
    times["replay"] = _run("replay", [py, "-m", "fbi_data.cli", "replay", "--traj", str(rl), "--out", str(store),
                                      "--points", str(cfg.points), "--device", device, "--overwrite", "--quiet"])
    runs = {}
    for model in ("flow2tactile", "policy"):
        runs[model] = work / f"run_{model}"
        # the policy links the Flow2Tactile run, so eval covers vision-only and visuotactile
        link = ["--set", f"policy.flow2tactile_run={runs['flow2tactile']}"] if model == "policy" else []
        times[f"fit {model}"] = _run(
            f"fit {model}",
            [py, "-m", "fbi_learn.cli", "fit", "--data", str(store), "--model", model, "--out", str(runs[model]),
             "--set", f"train.steps={cfg.fit_steps}", "--set", f"train.batch_size={cfg.batch_size}", *link,
             "--device", device, "--no-progress"])
    # fbi-learn eval prints the closed-loop table (mean +- std over 3 seeds) itself
    times["eval"] = _run("eval", [py, "-m", "fbi_learn.cli", "eval", str(runs["policy"]), "--env", cfg.env,
                                  "--episodes", str(cfg.eval_episodes), "--device", device])
    return {"config": asdict(cfg), "times_s": times}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", required=True, help="working directory for every stage's output")
    p.add_argument("--config", choices=sorted(CONFIGS), default="small")
    p.add_argument("--env", choices=["inhand-reorient", "inhand-push"], default=None)
    p.add_argument("--checkpoint", default=None, help="PPO checkpoint directory (default: pipelines/checkpoints/ENV)")
    p.add_argument("--train-steps", type=int, default=None, help="train PPO for this many steps instead of loading")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    a = p.parse_args(argv)
    cfg = CONFIGS[a.config]
    if a.env:
        cfg.env = a.env
        cfg.checkpoint = str(ROOT / "pipelines" / "checkpoints" / a.env)
    if a.checkpoint:
        cfg.checkpoint = a.checkpoint
    if a.train_steps is not None:
        cfg.train_steps = a.train_steps
    times: dict[str, float] = {}
    status = 0
    try:
        run_chain(cfg, Path(a.work), a.device, times)
    except StageError as exc:
        print(f"run_chain: error: {exc}", file=sys.stderr)
        status = 1
    if times:
        print("\n| stage | wall time (s) |\n|---|---|")
        for k, v in times.items():
            print(f"| {k} | {v:.1f} |")
    return status


if __name__ == "__main__":
    sys.exit(main())
