"""Closed-loop evaluation of a trained FBI policy in an ``fbi_data`` environment.

Observations are made exactly as replay makes dataset frames: the environment's last two
states (t-1, t) become a two-frame episode that :class:`fbi_data.replay.EpisodeReplayer`
turns into point clouds (same cameras, crop, FPS), keypoints and contact readings (same
layout, contact model) with the settings stored in the training dataset's attributes.
Vision-only runs take their tactile from the linked Flow2Tactile run; visuotactile runs take
the contact engine's readings (the simulated sensor).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import torch

from fbi_data.dataset import open_dataset
from fbi_data.envs.closed_loop import SmoothingConfig, TwoFrameHistory, observation_seed, random_actions
from fbi_data.replay import EpisodeReplayer, ReplayConfig, make_plan
from fbi_data.trajectory import Episode
from fbi_data.transforms import matrix_to_quat, quat_to_matrix
from fbi_learn.config import EvalConfig
from fbi_learn.dataset import _WINDOW_KEY, PAIR_KEYS, PRIVILEGED_KEYS
from fbi_learn.object_goal import rigid_fit_to_goal
from fbi_learn.state_bc import (
    StateBCConfig,
    StateBCPolicy,
    StateObserver,
    degrade,
    is_state_bc_run,
    position_columns,
    state_features,
)
from fbi_learn.train import load_run


class ReplayObserver(TwoFrameHistory):
    """``obs_fn(env)`` of :func:`fbi_data.envs.closed_loop.evaluate` that observes like replay.

    ``observe_step(env)`` is called after every reset and step, so the observation at t holds
    the state of t-1 too (the policy's two observation frames); ``reset()`` at every episode's start.
    """

    def __init__(self, store_attrs: dict, device: str = "cpu"):
        super().__init__()
        self.attrs = store_attrs
        self.device = device
        self._replayer: EpisodeReplayer | None = None
        self._episode_seed, self._count = 0, 0  # the episode's env seed, and the observations made in it

    def reset(self, seed: int = 0) -> None:
        super().reset(seed)
        self._episode_seed, self._count = seed, 0

    def _build(self, env) -> EpisodeReplayer:
        a = self.attrs
        cfg = ReplayConfig.from_store_attrs(a, Path("closed-loop"), Path("closed-loop.zarr"), device=self.device,
                                            progress=False)
        hand = env.scene.hand
        plan = make_plan(cfg, hand, hand.name, list(hand.joint_names), float(a["control_hz"]), env.scene.xml, [])
        return EpisodeReplayer(plan)

    def __call__(self, env) -> dict[str, np.ndarray]:
        if self._replayer is None:
            self._replayer = self._build(env)
        prev, cur = self.frames(env)
        ep = Episode(
            name="live",
            object=env.config.object,
            object_scale=env.config.object_scale,
            hand_qpos=np.stack([prev[0], cur[0]]),
            object_pose=np.stack([prev[1], cur[1]]),
            goal_pose=env.goal_pose.copy(),
        )
        # replay's index seeds the depth noise and point sampling: from this episode's seed and step alone
        arrays = self._replayer.replay(ep, index=observation_seed(self._episode_seed, self._count))
        self._count += 1
        # the window of frame t = 1 of this two-frame episode, as fbi_learn.dataset builds it
        obs = {}
        for k, v in arrays.items():
            if k not in _WINDOW_KEY or k in PRIVILEGED_KEYS:  # actions and true poses are not observations
                continue
            obs[_WINDOW_KEY[k]] = v if k in PAIR_KEYS else v[0] if k == "point_flow" else v[-1]
        return obs


class CloudStateObserver(StateObserver):
    """``obs_fn`` of a state-BC run (``object_features="relative"``) whose object comes from the clouds:
    P(t) rendered as replay renders it (:class:`ReplayObserver`, the store's attributes), the object's
    visible points fitted onto the goal cloud (:func:`fbi_learn.object_goal.rigid_fit_to_goal`, ICP), and
    the object's pose estimated from that fit ``(R, t)`` and the goal pose (the task's command):
    ``p = R^T (p_goal - t)``, ``R_object = R^T R_goal``. The joints are as measured. A control trained on
    exact features and run on this estimate: docs/results.md ("How precisely push needs the object").
    ``position_errors_mm`` collects each observation's palm-plane error of the estimate."""

    def __init__(self, cfg: StateBCConfig, store_attrs: dict, device: str = "cpu", seed: int = 0):
        if cfg.object_features != "relative":
            raise ValueError("CloudStateObserver: the run must see object_features 'relative' (the clouds give "
                             f"no quaternion of the object's own), it has {cfg.object_features!r}")
        super().__init__(cfg, seed)
        self.cloud = ReplayObserver(store_attrs, device)
        self.position_errors_mm: list[float] = []

    def reset(self, seed: int = 0) -> None:
        super().reset(seed)
        self.cloud.reset(seed)

    def observe_step(self, env) -> None:
        super().observe_step(env)
        self.cloud.observe_step(env)

    def __call__(self, env) -> dict[str, np.ndarray]:
        (q0, _), (q1, pose) = self.frames(env)
        obs = self.cloud(env)
        _, rot, t, seen = rigid_fit_to_goal(torch.as_tensor(obs["point_cloud"][1:], dtype=torch.float32),
                                            torch.as_tensor(obs["segment"][1:]),
                                            torch.as_tensor(obs["goal"][None], dtype=torch.float32))
        goal = np.asarray(env.goal_pose, np.float64)
        rot, t = (rot[0].double().numpy(), t[0].double().numpy()) if seen[0, 0] else (np.eye(3), np.zeros(3))
        estimate = np.r_[rot.T @ (goal[:3] - t), matrix_to_quat(rot.T @ quat_to_matrix(goal[3:]))]
        features, exact = state_features(q0, q1, estimate, goal), state_features(q0, q1, pose, goal)
        pos = position_columns(len(features))
        self.position_errors_mm.append(float(10.0 * np.linalg.norm((features[pos] - exact[pos])[:2])))
        return {"features": degrade(features, self.cfg, self.rng)}


class FBIPolicy:
    """A trained policy run as ``policy(obs) -> (action_steps, A)`` env actions: the first ``action_steps``
    (default: the run's ``data.n_action_steps``) of each predicted chunk after t-1."""

    def __init__(self, run_dir: str | Path, mode: str, device: str = "cpu", seed: int = 0,
                 action_steps: int | None = None):
        self.model, self.cfg, self.meta = load_run(run_dir, device)
        self.action_steps = action_steps or self.cfg.data.n_action_steps
        if not 1 <= self.action_steps <= self.cfg.data.horizon - 1:
            raise ValueError(f"{run_dir}: action_steps must be in [1, data.horizon - 1 = {self.cfg.data.horizon - 1}], "
                             f"got {self.action_steps}")
        self.model.eval()
        self.device = torch.device(device)
        self.f2t = None
        if mode == "vision-only":
            if not self.cfg.policy.flow2tactile_run:
                raise ValueError(f"{run_dir}: vision-only mode needs a policy trained with policy.flow2tactile_run set")
            self.f2t, _, _ = load_run(self.cfg.policy.flow2tactile_run, device)
            self.f2t.eval()
        self.seed = seed
        self.gen = torch.Generator(device=self.device).manual_seed(seed)

    def reset(self, seed: int) -> None:
        self.gen.manual_seed(self.seed * 1000 + seed)

    @torch.no_grad()
    def __call__(self, obs: dict) -> np.ndarray:
        batch = {k: torch.as_tensor(np.asarray(v, np.float32), device=self.device)[None] for k, v in obs.items()}
        tactile = None
        if self.f2t is not None:
            tactile = (self.f2t.predict_tactile(batch, self.gen) > self.f2t.thresholds["flow"]).float()
        chunk = self.model.predict_action(batch, self.gen, tactile=tactile)["action_pred"][0]
        return chunk[1:1 + self.action_steps].cpu().numpy()


def closed_loop(run_dir: str | Path, env_name: str, episodes: int = EvalConfig.episodes, seeds=(0, 1, 2), device: str = "cpu",
                zero_shot: bool = False, env_options: dict | None = None, smoothing: SmoothingConfig | None = None,
                reference: bool = False, action_steps: int | None = None, workers: int = EvalConfig.workers) -> dict:
    """Success rates of a policy run in ``env_name`` in both modes (vision-only when it has a
    linked Flow2Tactile run, visuotactile otherwise too), mean and std over ``seeds``; of a state-BC run
    (:func:`fbi_learn.state_bc.fit_state_bc`) in one mode, ``state-bc``, observing the simulator's state. Each
    prediction's first ``action_steps`` actions (default ``data.n_action_steps``) run before the next;
    ``smoothing``: none by default.
    ``reference``: also uniform random actions in chunks of the same length (``random actions``).
    ``workers`` > 1: each mode's (object, seed) blocks run in that many spawned processes
    (:func:`fbi_data.envs.closed_loop.evaluate_in_processes`): the same episodes, observations and numbers."""
    from fbi_data.envs.closed_loop import zero_shot_objects

    protocol = {"episodes": episodes, "seeds": tuple(seeds), "objects": zero_shot_objects() if zero_shot else None,
                "smoothing": smoothing, "env_options": env_options}
    if is_state_bc_run(run_dir):  # the baseline, on the simulator's own state
        modes = {"state-bc": partial(_state_bc_pair, run_dir, action_steps)}
        chunk = StateBCPolicy(run_dir, action_steps=action_steps).action_steps
    else:
        modes, chunk = _policy_modes(run_dir, device, action_steps)
    if reference:
        from fbi_data.envs import make_env

        act_dim = make_env(env_name, **(env_options or {})).action_space.shape[0]
        modes["random actions"] = partial(random_actions, act_dim, chunk)
    return {mode: _evaluate(make, env_name, workers, protocol) for mode, make in modes.items()}


def _evaluate(make, env_name: str, workers: int, protocol: dict) -> dict:
    """One mode's closed loop: ``make()``'s policy and observer, here or in ``workers`` processes."""
    from fbi_data.envs.closed_loop import evaluate, evaluate_in_processes

    if workers > 1:
        return evaluate_in_processes(make, env_name, workers, **protocol)
    policy, obs_fn = make()
    return evaluate(policy, env_name, obs_fn=obs_fn, **protocol)


def _policy_modes(run_dir, device: str, action_steps: int | None) -> tuple[dict, int]:
    """:func:`closed_loop`'s modes of an ``fbi-learn fit`` policy run (name -> the maker of its policy and
    observer), and the actions it runs per prediction."""
    _, cfg, meta = load_run(run_dir, device)
    if cfg.policy is None or "dims" not in meta:
        raise ValueError(f"{run_dir}: closed-loop evaluation needs a policy run")
    attrs = dict(open_dataset(meta["data"]).attrs)
    names = ["visuotactile"] + (["vision-only"] if cfg.policy.flow2tactile_run else [])
    modes = {mode: partial(_fbi_pair, str(run_dir), mode, device, action_steps, attrs) for mode in names}
    return modes, action_steps or cfg.data.n_action_steps


# the makers of each mode's policy and observer: top-level functions, so that a partial of one pickles
def _fbi_pair(run_dir: str, mode: str, device: str, action_steps: int | None, attrs: dict):
    return FBIPolicy(run_dir, mode, device, action_steps=action_steps), ReplayObserver(attrs, device)


def _state_bc_pair(run_dir, action_steps: int | None):
    policy = StateBCPolicy(run_dir, action_steps=action_steps)
    return policy, StateObserver(policy.config)

