"""Closed-loop evaluation of learned policies: success rate over seeds, as in the paper.

A policy sees ``obs_fn(env) -> dict`` (pluggable, so the learner can build
observations exactly as replay builds its dataset frames: point clouds, tactile)
and returns an action chunk ``(H, A)`` in the env's action space (for the in-hand
tasks: absolute joint targets normalised to [-1, 1]). The chunk's actions (its first
``execute_steps``, default all of them) run before the policy is asked again.

Smoothing is off by default: the paper smooths only on the real robot (its Sim-to-Real
paragraph), and EMA 0.5 takes the PPO expert from 87 to 32 % on reorientation
(docs/results.md). It stays an option for hardware-like execution:

1. exponential moving average over consecutive actions,
   ``a_s(t) = ema * a(t) + (1 - ema) * a_s(t-1)`` (``ema = 1``: off);
2. interpolation of the commanded joint target from the current actuated joint
   pose toward the target, ``ctrl = q + interp * (target - q)`` (``interp = 1``: off).

Protocol: ``episodes`` episodes for each seed in ``seeds``, on seeds of their own
(:func:`fbi_data.envs.seeds.eval_seed`, disjoint from every demonstration's); per-seed
success rates (first touch and held, see :mod:`fbi_data.envs.inhand`), then their mean and
standard deviation; optionally per object variant (zero-shot objects: :func:`zero_shot_objects`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fbi_data.envs.registry import make_env
from fbi_data.envs.seeds import eval_seed

#: ``obs_fn(env) -> dict`` of observation arrays for the policy
ObsFn = Callable[[object], dict]


class ChunkPolicy(Protocol):
    """``policy(obs: dict) -> (H, A)`` (or ``(A,)``) actions; an optional ``reset(seed)``
    is called at the start of every episode (policies with observation history).

    An ``obs_fn`` may have ``reset()`` (called after every env reset) and ``observe_step(env)``
    (called after every reset and step): observers that keep the previous frame."""

    def __call__(self, obs: dict) -> np.ndarray: ...


@dataclass
class SmoothingConfig:
    """How a policy's action chunks are executed."""

    ema: float = 1.0
    """Weight of the newest action in the moving average (1: off, the default in simulation)."""
    interp: float = 1.0
    """Fraction of the way from the current actuated pose to the target (1: off)."""
    execute_steps: int | None = None
    """Actions run from each chunk before re-planning (None: every action the policy returns)."""

    def __post_init__(self):
        for name in ("ema", "interp"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ValueError(f"SmoothingConfig.{name} must be in (0, 1], got {v}")
        if self.execute_steps is not None and self.execute_steps < 1:
            raise ValueError(f"SmoothingConfig.execute_steps must be >= 1, got {self.execute_steps}")


@dataclass
class ObjectVariant:
    """An object for evaluation: registry spec and scale, with a label for tables."""

    label: str
    object: str = "cube"
    scale: float = 1.0


def zero_shot_objects() -> list[ObjectVariant]:
    """The paper's generalisation set on the cube: scaled 0.75x to 1.1x, and chamfered cubes."""
    scaled = [ObjectVariant(f"cube x{s:g}", "cube", s) for s in (0.75, 0.8, 0.9, 1.1)]
    chamfered = [ObjectVariant(f"chamfered cube {c * 1000:g} mm", f"chamfered_cube(chamfer={c})") for c in (0.004, 0.008, 0.012)]
    return scaled + chamfered


class RandomPolicy:
    """Chunks of ``chunk`` uniform actions in [-1, 1], reseeded per episode: the reference row of a
    policy that learnt nothing (the same draws whatever the chunk length)."""

    def __init__(self, act_dim: int, chunk: int = 1):
        self.act_dim, self.chunk, self.rng = act_dim, chunk, np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: dict) -> np.ndarray:
        return self.rng.uniform(-1, 1, size=(self.chunk, self.act_dim))


def random_actions(act_dim: int, chunk: int = 1) -> tuple[RandomPolicy, ObsFn]:
    """The random reference row's policy and observer: ``partial(random_actions, A, chunk)`` is a maker for
    :func:`evaluate_in_processes`."""
    return RandomPolicy(act_dim, chunk), privileged_observation


def privileged_observation(env) -> dict:
    """Default ``obs_fn``: the env's state vector and the robot state.

    ``obs`` (O,) float32 is the vector PPO sees; ``state`` (J,) rad the hand joint
    positions (the dataset's ``state``); ``object_pose``/``goal_pose`` (7,) m + wxyz.
    """
    return {"obs": env.observation(), "state": env.hand_qpos.astype(np.float32),
            "object_pose": env.object_pose, "goal_pose": env.goal_pose.copy()}


class TwoFrameHistory:
    """The last two observed frames of an episode, ``(prev, cur)``: the base of observers whose
    policies see t-1 and t. ``reset()`` at every env reset, so no episode starts with the previous
    episode's last frame as its t-1; at an episode's first step t-1 is t (as replay's first frame)."""

    def __init__(self):
        self._history: list = []

    def reset(self, seed: int = 0) -> None:
        """A new episode, ``seed`` its env seed: an observer that draws noise draws it from this seed (see
        :func:`observation_seed`), so an episode's observations do not depend on the episodes before it."""
        self._history = []

    def frame(self, env) -> tuple[np.ndarray, np.ndarray]:
        """What one frame keeps of the env: hand joint positions (J,) rad, object pose (7,) m + wxyz."""
        return env.hand_qpos.copy(), env.object_pose.copy()

    def observe_step(self, env) -> None:
        self._history = (self._history + [self.frame(env)])[-2:]

    def frames(self, env) -> tuple:
        """(prev, cur); before any ``observe_step``, the env's current frame twice."""
        if not self._history:
            cur = self.frame(env)
            return cur, cur
        return self._history[0], self._history[-1]


def observation_seed(episode_seed: int, step: int) -> int:
    """A 31-bit seed for the noise of observation ``step`` of the episode of env seed ``episode_seed``
    (replay's ``index``, a noise generator's seed): each episode's stream its own, whatever ran before."""
    return int(np.random.SeedSequence([int(episode_seed), int(step)]).generate_state(1)[0] >> 1)


class ActionSmoother:
    """Turns a stream of chunks into smoothed per-step env actions."""

    def __init__(self, cfg: SmoothingConfig):
        self.cfg = cfg
        self.queue: list[np.ndarray] = []
        self.prev: np.ndarray | None = None

    def reset(self) -> None:
        self.queue, self.prev = [], None

    def needs_chunk(self) -> bool:
        return not self.queue

    def push(self, chunk: np.ndarray) -> None:
        chunk = np.atleast_2d(np.asarray(chunk, dtype=np.float64))
        self.queue = list(chunk[: self.cfg.execute_steps] if self.cfg.execute_steps else chunk)

    def next_action(self, env) -> np.ndarray:
        """The next action to send: EMA-smoothed, then interpolated from the current pose."""
        a = np.clip(self.queue.pop(0), -1.0, 1.0)
        a = a if self.prev is None else self.cfg.ema * a + (1 - self.cfg.ema) * self.prev
        self.prev = a
        if self.cfg.interp < 1.0:
            q = env.data.actuator_length.copy()  # actuated joint pose (ctrl units) at the last physics step
            target = env.action_to_ctrl(a)
            a = env.ctrl_to_action(q + self.cfg.interp * (target - q))
        return a


def run_episode(env, policy: ChunkPolicy, seed: int, obs_fn: ObsFn = privileged_observation,
                smoothing: SmoothingConfig | None = None, on_step: Callable[[object, np.ndarray], None] | None = None
                ) -> dict:
    """One closed-loop episode; returns the env's final info (``is_success``, thresholds...).
    ``on_step(env, action)`` sees every action just before it is sent (recorders: pipelines/dagger.py)."""
    smoother = ActionSmoother(smoothing or SmoothingConfig())
    # observers with history (two observation frames) see every state, not only those at re-planning
    observe_step = getattr(obs_fn, "observe_step", None)
    env.reset(seed=seed)
    if hasattr(obs_fn, "reset"):  # a new episode: no frame of the last one may stay its t-1
        obs_fn.reset(seed)
    if observe_step:
        observe_step(env)
    if hasattr(policy, "reset"):
        policy.reset(seed=seed)
    done, info = False, {}
    while not done:
        if smoother.needs_chunk():
            smoother.push(policy(obs_fn(env)))
        action = smoother.next_action(env)
        if on_step:
            on_step(env, action)
        _, _, term, trunc, info = env.step(action)
        if observe_step:
            observe_step(env)
        done = term or trunc
    return info


def evaluate(policy_fn: ChunkPolicy, env_name: str, episodes: int = 20, seeds=(0, 1, 2),
             objects: list[ObjectVariant] | None = None, obs_fn: ObsFn = privileged_observation,
             smoothing: SmoothingConfig | None = None, env_options: dict | None = None) -> dict:
    """Success rate of ``policy_fn`` in ``env_name``: ``episodes`` per seed, mean and std over seeds.

    objects: variants to evaluate (None: the env's default object). Returns
    ``{"env", "episodes", "seeds", "success_mean", "success_std", "objects": {label: {...}}}``
    where each object entry has ``per_seed`` rates, ``success_mean``/``success_std`` and the
    same for every report threshold (``success@0.2_mean``...); the top level averages the objects.
    """
    _check_protocol(episodes, seeds)
    rows: dict[str, list[list[dict]]] = {}  # object label -> per seed -> per episode: the env's final info
    for var in objects if objects is not None else [None]:
        env = _variant_env(env_name, env_options, var)
        rows[_label(env, env_name, var)] = [_seed_episodes(env, policy_fn, obs_fn, s, episodes, smoothing)
                                            for s in seeds]
    return summarise(env_name, episodes, seeds, rows)


def evaluate_in_processes(make: Callable[[], tuple[ChunkPolicy, ObsFn]], env_name: str, workers: int,
                          episodes: int = 20, seeds=(0, 1, 2), objects: list[ObjectVariant] | None = None,
                          smoothing: SmoothingConfig | None = None, env_options: dict | None = None) -> dict:
    """:func:`evaluate`'s result, its (object, seed) blocks run by ``workers`` spawned processes: the same
    episodes and, with observers seeded per episode, the same numbers. ``make()`` builds the policy and its
    ``obs_fn`` once per process; it must pickle (a top-level function, or a ``functools.partial`` of one)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    _check_protocol(episodes, seeds)
    variants = objects if objects is not None else [None]
    blocks = [(var, s) for var in variants for s in seeds]
    with ProcessPoolExecutor(min(workers, len(blocks)), mp_context=mp.get_context("spawn"),
                             initializer=_start_evaluator, initargs=(make,)) as pool:
        futures = [pool.submit(_evaluate_block, env_name, env_options, var, s, episodes, smoothing) for var, s in blocks]
        done = [f.result() for f in futures]
    rows: dict[str, list[list[dict]]] = {}
    for label, infos in done:  # in the blocks' order: objects, then seeds
        rows.setdefault(label, []).append(infos)
    return summarise(env_name, episodes, seeds, rows)


_EVALUATOR: tuple[ChunkPolicy, ObsFn] | None = None  # this evaluation process's policy and observer


def _start_evaluator(make: Callable[[], tuple[ChunkPolicy, ObsFn]]) -> None:
    global _EVALUATOR
    import torch

    torch.set_num_threads(1)  # a process per core
    _EVALUATOR = make()


def _evaluate_block(env_name: str, env_options: dict | None, var: ObjectVariant | None, seed: int, episodes: int,
                    smoothing: SmoothingConfig | None) -> tuple[str, list[dict]]:
    policy_fn, obs_fn = _EVALUATOR
    env = _variant_env(env_name, env_options, var)
    return _label(env, env_name, var), _seed_episodes(env, policy_fn, obs_fn, seed, episodes, smoothing)


def _check_protocol(episodes: int, seeds) -> None:
    if episodes < 1 or not seeds:
        raise ValueError("evaluate: episodes must be >= 1 and seeds non-empty")


def _variant_env(env_name: str, env_options: dict | None, var: ObjectVariant | None):
    opts = dict(env_options or {})
    if var is not None:
        opts.update(object=var.object, object_scale=var.scale)
    return make_env(env_name, **opts)


def _label(env, env_name: str, var: ObjectVariant | None) -> str:
    return var.label if var is not None else getattr(getattr(env, "config", None), "object", env_name)


def _seed_episodes(env, policy_fn: ChunkPolicy, obs_fn: ObsFn, seed: int, episodes: int,
                   smoothing: SmoothingConfig | None) -> list[dict]:
    """The final infos of evaluation seed ``seed``'s episodes."""
    return [run_episode(env, policy_fn, eval_seed(seed, i), obs_fn, smoothing) for i in range(episodes)]


def summarise(env_name: str, episodes: int, seeds, rows: dict[str, list[list[dict]]]) -> dict:
    """:func:`evaluate`'s result from ``rows``: object label -> per seed -> per episode, the env's final info."""
    per_object = {}
    for label, per_seed in rows.items():
        first = per_seed[0][0]
        keys = ["is_success"] + [k for k in ("is_success_held",) if k in first]
        keys += sorted(k for k in first if k.startswith("success@"))
        entry = {}
        for k in keys:
            rates = np.array([np.mean([info[k] for info in seed_rows]) for seed_rows in per_seed])
            name = k.removeprefix("is_")
            entry[f"{name}_mean"], entry[f"{name}_std"] = float(rates.mean()), float(rates.std())
            if k in ("is_success", "is_success_held"):
                entry["per_seed" + k.removeprefix("is_success")] = rates.tolist()
        entry["dropped"] = float(np.mean([info.get("dropped", False) for r in per_seed for info in r]))
        per_object[label] = entry
    first = next(iter(per_object.values()))
    out = {"env": env_name, "episodes": episodes, "seeds": list(seeds), "objects": per_object}
    for k in first:
        if k.endswith("_mean") or k.endswith("_std"):
            out[k] = float(np.mean([e[k] for e in per_object.values()]))
    return out


def format_table(result: dict) -> str:
    """Markdown table of an :func:`evaluate` result, one row per object."""
    thr = [k[: -len("_mean")] for k in next(iter(result["objects"].values())) if k.startswith("success@") and k.endswith("_mean")]
    held = ["success_held"] if "success_held_mean" in next(iter(result["objects"].values())) else []
    head = "| object | success (first touch) | " + "".join(f"{h} | " for h in held) + " | ".join(thr) + " | dropped |"
    lines = [head, "|" + "---|" * (len(thr) + len(held) + 3)]
    for label, e in result["objects"].items():
        cells = [f"{e[k + '_mean'] * 100:.1f} ± {e[k + '_std'] * 100:.1f} %" for k in ["success", *held]]
        cells += [f"{e[t + '_mean'] * 100:.1f} ± {e[t + '_std'] * 100:.1f} %" for t in thr]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {e['dropped'] * 100:.0f} % |")
    return "\n".join(lines)
