"""Success rates of a PPO checkpoint against the scripted generator and random actions.

    python pipelines/evaluate.py --checkpoint pipelines/checkpoints/inhand-reorient --episodes 20

Every policy runs through :func:`fbi_data.envs.closed_loop.evaluate` (3 seeds x
``--episodes``, mean and std over seeds) in the checkpoint's environment; the
table also gives the environment's own speed (env steps/s on one core, random actions).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from fbi_data.envs import make_env  # noqa: E402
from fbi_data.envs.closed_loop import RandomPolicy, SmoothingConfig, evaluate, format_table, zero_shot_objects  # noqa: E402
from fbi_data.sim.rollout import RolloutConfig, ScriptedPolicy  # noqa: E402

#: no smoothing, one action per call: the policy acts exactly as it was trained
RAW = SmoothingConfig(ema=1.0, interp=1.0, execute_steps=1)


class PPOPolicy:
    """A PPO :class:`~pipelines.ppo_train.Agent` as a chunk policy (chunk of one action);
    ``stochastic`` samples the Gaussian with a generator reseeded per episode."""

    def __init__(self, agent, stochastic: bool = False):
        self.agent, self.stochastic = agent, stochastic
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: dict) -> np.ndarray:
        return self.agent.act(obs["obs"][None], self.rng if self.stochastic else None)


def simulator_state(env) -> dict:
    """``obs_fn`` of :class:`ExpertPlanner`: the live env itself, which the planner copies and never steps."""
    return {"env": env}


class ExpertPlanner:
    """The PPO expert's own next ``chunk`` actions (mean action), planned open loop on a twin of
    the env whose state is copied from the live one at each call: the expert under the same
    chunked execution as a learned policy (``obs_fn``: :func:`simulator_state`)."""

    def __init__(self, agent, env_name: str, chunk: int, env_options: dict | None = None):
        if chunk < 1:
            raise ValueError(f"ExpertPlanner: chunk must be >= 1, got {chunk}")
        self.agent, self.chunk = agent, chunk
        self.twin = make_env(env_name, **(env_options or {}))

    def __call__(self, obs: dict) -> np.ndarray:
        live = obs["env"]
        if self.twin.config != live.config:  # a zero-shot object (or another option): a twin of that env
            self.twin = type(live)(live.config)
        twin = self.twin
        twin.copy_state(live)
        actions = []
        for _ in range(self.chunk):
            actions.append(self.agent.act(twin.observation()[None])[0])
            _, _, term, trunc, _ = twin.step(actions[-1])
            if term or trunc:
                break
        return np.asarray(actions)


class ScriptedChunkPolicy:
    """``fbi-data rollout``'s sum-of-sinusoids :class:`ScriptedPolicy`, as env actions."""

    def __init__(self, env):
        self.env, self.cfg = env, RolloutConfig()
        m = env.model
        self.wrist = np.array(["WRJ" in m.actuator(i).name for i in range(m.nu)])
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.policy = ScriptedPolicy(self.env.model.actuator_ctrlrange.copy(), self.cfg, np.random.default_rng(seed), self.wrist)
        self.t = 0

    def __call__(self, obs: dict) -> np.ndarray:
        ctrl = self.policy(self.t / self.cfg.control_hz)
        self.t += 1
        return self.env.ctrl_to_action(ctrl)[None]


def env_steps_per_second(env_name: str, steps: int = 500, env_options: dict | None = None) -> float:
    """Env steps/s of one env on one core (random actions, resets included)."""
    env = make_env(env_name, **(env_options or {}))
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def physics_control_rate(env_name: str, steps: int = 500, env_options: dict | None = None) -> float:
    """Upper bound on env steps/s: bare ``mj_step`` calls of the same model per control period."""
    import mujoco

    env = make_env(env_name, **(env_options or {}))
    env.reset(seed=0)
    substeps = env.config.substeps if hasattr(env.config, "substeps") else env.config.frame_skip
    t0 = time.perf_counter()
    for _ in range(steps * substeps):
        mujoco.mj_step(env.model, env.data)
    return steps / (time.perf_counter() - t0)


def compare(checkpoint: str | None, env_name: str, episodes: int, seeds=(0, 1, 2), env_options: dict | None = None,
            baselines: bool = True, objects=None) -> dict:
    """{policy name: evaluate() result} for PPO (if given), scripted and random (``baselines``),
    on the env's object or on each of ``objects`` (:class:`ObjectVariant` list)."""
    env = make_env(env_name, **(env_options or {}))
    policies = {}
    if checkpoint:
        from pipelines.ppo_train import load_agent

        agent = load_agent(checkpoint)[0]
        policies["PPO (mean action)"] = PPOPolicy(agent)
        policies["PPO (sampled)"] = PPOPolicy(agent, stochastic=True)
    if baselines:
        policies["scripted (fbi-data rollout)"] = ScriptedChunkPolicy(env)
        policies["random"] = RandomPolicy(env.action_space.shape[0])
    return {name: evaluate(p, env_name, episodes, seeds, smoothing=RAW, env_options=env_options, objects=objects)
            for name, p in policies.items()}


def format_comparison(results: dict) -> str:
    first = next(iter(results.values()))
    thr = sorted(k[: -len("_mean")] for k in first if k.startswith("success@") and k.endswith("_mean"))
    lines = ["| policy | " + " | ".join(thr) + " | dropped |", "|" + "---|" * (len(thr) + 2)]
    for name, r in results.items():
        e = next(iter(r["objects"].values()))
        cells = [f"{e[t + '_mean'] * 100:.1f} ± {e[t + '_std'] * 100:.1f} %" for t in thr]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {e['dropped'] * 100:.0f} % |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None, help="PPO checkpoint directory (omit: baselines only)")
    p.add_argument("--env", default=None, help="environment (default: the checkpoint's)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--no-baselines", action="store_true", help="evaluate the checkpoint only")
    p.add_argument("--zero-shot", action="store_true",
                   help="also run the PPO agent on the zero-shot objects (scaled and chamfered cubes), one table each")
    p.add_argument("--env-options", type=json.loads, default={},
                   help='JSON env options over the checkpoint\'s, e.g. \'{"goal_angle": [0.3, 1.5708]}\'')
    a = p.parse_args(argv)
    options = {}
    env_name = a.env
    if a.checkpoint:
        cfg = json.loads((Path(a.checkpoint) / "config.json").read_text())
        env_name = env_name or cfg["args"]["env"]
        options = cfg["args"]["env_options"]
    options = {**options, **a.env_options}
    if env_name is None:
        p.exit(2, "evaluate: error: give --checkpoint or --env\n")
    if (a.no_baselines or a.zero_shot) and not a.checkpoint:
        p.exit(2, "evaluate: error: --no-baselines and --zero-shot need --checkpoint\n")
    results = compare(a.checkpoint, env_name, a.episodes, tuple(a.seeds), options, baselines=not a.no_baselines)
    sps = env_steps_per_second(env_name, env_options=options)
    bare = physics_control_rate(env_name, env_options=options)
    print(f"{env_name}: {len(a.seeds)} seeds x {a.episodes} episodes; env {sps:.0f} steps/s on one core "
          f"(bare mj_step of the same model: {bare:.0f} control periods/s, env/bare = {sps / bare:.2f})")
    print(format_comparison(results))
    if a.zero_shot:
        shots = compare(a.checkpoint, env_name, a.episodes, tuple(a.seeds), options, baselines=False,
                        objects=zero_shot_objects())
        for name, res in shots.items():
            print(f"\n{name}, zero-shot objects ({len(a.seeds)} seeds x {a.episodes} episodes each):")
            print(format_table(res))
        results.update({f"{name}, zero-shot": res for name, res in shots.items()})
    if a.json:
        Path(a.json).write_text(json.dumps({"results": results, "env_steps_per_s": sps, "bare_physics_per_s": bare}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
