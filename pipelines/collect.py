"""Roll out a trained PPO agent and write its episodes as an ``fbi-rl`` file.

    python pipelines/collect.py --checkpoint pipelines/checkpoints/inhand-reorient \\
        --episodes 50 --only-success --out rl.h5
    fbi-data replay rl.h5 ...        # consumes the file directly

Every episode carries the full MuJoCo state (qpos/qvel/ctrl) of ``model_xml``
(the env's :class:`~fbi_data.sim.scene.Scene`), the policy actions, ``goal_pose``
and ``hand_qpos`` in ``hand.joint_names`` order. Frame t holds the state before
action t; the last frame is the terminal state and repeats the last action.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from fbi_data.envs import make_env  # noqa: E402
from fbi_data.envs.inhand import InHandEnv  # noqa: E402
from fbi_data.envs.seeds import DEMO_SEED, check_training_seeds  # noqa: E402
from fbi_data.trajectory import Episode, TrajectoryHeader, TrajectoryWriter  # noqa: E402

#: policy(obs (O,) float32) -> action (A,) in [-1, 1]
Policy = Callable[[np.ndarray], np.ndarray]
#: second word of the execution noise's seed ([episode seed, this]): its own stream, apart from the env's
NOISE_STREAM = 0x0DA27


def record_episode(env: InHandEnv, policy: Policy, seed: int, name: str, min_frames: int = 0,
                   action_ema: float = 1.0, execution_noise: float = 0.0) -> tuple[Episode, dict]:
    """Run one episode of ``policy`` in ``env`` and record it with its full state.

    An episode that ends early on success (not on a drop) is followed by a hold phase: the last
    action (the joint target that reached the goal) is held, the physics runs on and every step is
    recorded, until the episode has ``min_frames`` frames (a policy's action horizon: a push reaches
    1 mm in a few steps). The returned stats are those at the end of the task, before the hold.

    ``action_ema`` < 1: the env runs (and the file records) an exponential moving average of the
    policy's actions, ``a_t = ema * policy(obs_t) + (1 - ema) * a_{t-1}``, from the first action of
    the episode: smoother demonstrations than a bang-bang agent's (docs/results.md says why).

    ``execution_noise`` > 0: the env runs the action plus Gaussian noise of that std (action units,
    clipped to [-1, 1], drawn from the episode's seed) while the file records the noise-free action
    as the label: the demos visit states off the expert's own path, each labelled with the expert's
    correction (DART, Laskey et al. 2017). The hold phase runs the label itself.
    """
    noise = np.random.default_rng([seed, NOISE_STREAM]) if execution_noise > 0 else None
    obs, info = env.reset(seed=seed)
    d = env.data
    rec = {k: [] for k in ("qpos", "qvel", "ctrl", "actions", "rewards", "success")}
    action = np.zeros(env.action_space.shape)
    holding, hold_steps = False, 0
    while True:
        if not holding:
            new = np.asarray(policy(obs), dtype=np.float64)
            action = new if not rec["actions"] else action_ema * new + (1 - action_ema) * action
        executed = action
        if noise is not None and not holding:
            executed = np.clip(action + execution_noise * noise.standard_normal(action.shape), -1.0, 1.0)
        ctrl = env.action_to_ctrl(executed)
        rec["qpos"].append(d.qpos.copy())
        rec["qvel"].append(d.qvel.copy())
        rec["ctrl"].append(ctrl)
        rec["actions"].append(action)
        obs, reward, term, trunc, step_info = env.step(executed)
        info = info if holding else step_info
        hold_steps += holding
        rec["rewards"].append(reward)
        rec["success"].append(step_info["error"] <= env.config.success_threshold)
        if not holding and (term or trunc):  # the task ended: hold on after an early success
            holding = term and not info["dropped"]
            if not holding:
                break
        if holding and len(rec["qpos"]) + 1 >= min_frames:  # the recorded states plus the terminal one
            break
    # terminal state, holding the last target
    rec["qpos"].append(d.qpos.copy())
    rec["qvel"].append(d.qvel.copy())
    rec["ctrl"].append(d.ctrl.copy())
    rec["actions"].append(action)
    rec["rewards"].append(0.0)
    rec["success"].append(rec["success"][-1])
    ep = episode_from_frames(env, name, rec["qpos"], rec["qvel"], rec["ctrl"], rec["actions"], success_of(info),
                             rewards=np.asarray(rec["rewards"], dtype=np.float32),
                             step_success=np.asarray(rec["success"], dtype=bool))
    stats = {k: v for k, v in info.items()
             if k.startswith("success@") or k in ("min_error", "error", "dropped", "is_success", "is_success_held")}
    ep.extra_attrs.update(seed=int(seed), min_error=float(info["min_error"]), final_error=float(info["error"]),
                          dropped=bool(info["dropped"]), object_mass=env.object_mass, hold_steps=hold_steps,
                          first_touch=bool(info["is_success"]))
    return ep, stats


def success_of(info: dict) -> bool:
    """An episode's success as demonstrations count it: the goal reached and held (``is_success_held``),
    not a pass through it."""
    return bool(info.get("is_success_held", info["is_success"]))


def episode_from_frames(env: InHandEnv, name: str, qpos, qvel, ctrl, actions, success: bool, **fields) -> Episode:
    """An ``fbi-rl`` episode of ``env``'s task from per-frame full states ``qpos (T, nq)``, ``qvel (T, nv)``,
    ``ctrl (T, nu)`` and ``actions (T, A)`` (frame t: the state before action t); ``fields``: optional
    Episode arrays (rewards, step_success)."""
    qpos = np.asarray(qpos)
    oq = env.scene.object_qpos_adr
    cfg = env.config
    return Episode(
        name=name,
        object=cfg.object,
        object_scale=cfg.object_scale,
        success=bool(success),
        hand_qpos=qpos[:, env.hand_qpos_adr],
        object_pose=qpos[:, oq : oq + 7],
        actions=np.asarray(actions, dtype=np.float32),
        goal_pose=env.goal_pose.copy(),
        qpos=qpos,
        qvel=np.asarray(qvel),
        ctrl=np.asarray(ctrl),
        **fields,
    )


def collect(policy: Policy, env_name: str, out: str | Path, episodes: int, env_options: dict | None = None,
            only_success: bool = False, seed: int = 0, max_attempts: int | None = None, progress: bool = True,
            generator: str = "pipelines/collect.py", min_frames: int = 0, action_ema: float = 1.0,
            execution_noise: float = 0.0) -> dict:
    """Write ``episodes`` episodes (successful ones only with ``only_success``) to ``out``.

    Seeds run ``seed, seed+1, ...`` up to ``max_attempts`` (default 10 x episodes) tries.
    ``min_frames``: episodes that end early on success hold their last target until they have this
    many frames (:func:`record_episode`). ``action_ema``: the recorded actions are a moving average
    of the policy's; ``execution_noise``: the env runs the actions with Gaussian noise of this std and
    the file records them without it (:func:`record_episode`).
    Returns a summary: attempts, kept, success rates over all attempts.
    """
    if not 0 < action_ema <= 1:
        raise ValueError(f"collect: action_ema must be in (0, 1], got {action_ema}")
    if not 0 <= execution_noise < float("inf"):
        raise ValueError(f"collect: execution_noise must be a finite std >= 0, got {execution_noise}")
    max_attempts = max_attempts or 10 * episodes
    check_training_seeds(seed, max_attempts, "collect")
    env = make_env(env_name, **(env_options or {}))
    if not isinstance(env, InHandEnv):
        raise ValueError(f"collect: {env_name!r} is not an in-hand environment on a toolkit scene")
    header = TrajectoryHeader(hand=env.config.hand, control_hz=env.config.control_hz,
                              joint_names=list(env.scene.hand.joint_names), model_xml=env.scene.xml)
    kept, attempts, all_stats = 0, 0, []
    bar = tqdm(total=episodes, desc="collect", unit="ep", disable=not progress)
    with TrajectoryWriter(out, header) as w:
        while kept < episodes and attempts < max_attempts:
            ep, st = record_episode(env, policy, seed + attempts, f"episode_{kept:05d}", min_frames, action_ema,
                                    execution_noise)
            attempts += 1
            all_stats.append(st)
            if only_success and not ep.success:
                continue
            ep.extra_attrs.update(generator=generator, env=env_name, env_options=json.dumps(env.options()),
                                  action_ema=float(action_ema), execution_noise=float(execution_noise))
            w.write_episode(ep)
            kept += 1
            bar.update(1)
    bar.close()
    if only_success and kept < episodes:
        print(f"collect: only {kept}/{episodes} successful episodes in {attempts} attempts", file=sys.stderr)
    keys = [k for k in all_stats[0] if k.startswith("success@") or k.startswith("is_success")]
    return {"file": str(out), "episodes": kept, "attempts": attempts,
            **{k: float(np.mean([s[k] for s in all_stats])) for k in keys},
            "dropped": float(np.mean([s["dropped"] for s in all_stats]))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Collect PPO episodes into an fbi-rl file.")
    p.add_argument("--checkpoint", required=True, help="PPO run or checkpoint directory (config.json + agent.pt)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", required=True, help="output .h5")
    p.add_argument("--only-success", action="store_true", help="keep successful episodes only")
    p.add_argument("--env", default=None, help="environment (default: the checkpoint's)")
    p.add_argument("--env-options", type=json.loads, default=None, help="JSON env options (default: the checkpoint's)")
    p.add_argument("--seed", type=int, default=DEMO_SEED,
                   help="first episode seed (below the evaluation seeds, fbi_data.envs.seeds)")
    p.add_argument("--max-attempts", type=int, default=None)
    p.add_argument("--min-frames", type=int, default=0,
                   help="hold the last target after an early success until the episode has this many frames "
                        "(a policy's horizon, e.g. 16)")
    p.add_argument("--action-ema", type=float, default=1.0,
                   help="run and record a moving average of the agent's actions, weight of the newest (1: off)")
    p.add_argument("--stochastic", action="store_true", help="sample the policy's Gaussian (default: its mean)")
    p.add_argument("--execution-noise", type=float, default=0.0,
                   help="run each action with Gaussian noise of this std and record it without (DART labels: the "
                        "expert's correction in states off its path); the shipped agents' own std is about 0.27")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.exit(2, "collect: error: --episodes must be >= 1\n")
    from pipelines.ppo_train import load_agent

    try:
        agent, cfg = load_agent(a.checkpoint)
    except FileNotFoundError as exc:
        p.exit(1, f"collect: error: {exc}\n")
    env_name = a.env or cfg["args"]["env"]
    options = a.env_options if a.env_options is not None else cfg["args"]["env_options"]
    rng = np.random.default_rng(a.seed) if a.stochastic else None
    summary = collect(lambda o: agent.act(o[None], rng)[0], env_name, a.out, a.episodes, options, a.only_success,
                      a.seed, a.max_attempts, progress=not a.no_progress, min_frames=a.min_frames,
                      action_ema=a.action_ema, execution_noise=a.execution_noise)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
