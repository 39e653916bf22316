"""In-hand reorientation and push as one batched environment on MuJoCo Warp (N worlds, one device).

The physics is the CPU environment's own model: :class:`InHandWarpEnv` builds an
:class:`~fbi_data.envs.inhand.InHandEnv` (same scene builder, options, action mapping and
indices) and puts its ``MjModel`` on a Warp device with ``mujoco_warp`` (``nworld = N``).
Observations, rewards, success, drops and resets are torch ops on zero-copy ``wp.to_torch``
views of the Warp state: no per-world Python.

Differences from the CPU environment, all about resets:

* a reset does not settle the object for ``settle_s``: it copies a state drawn from a bank
  of settled states, made once at construction by dropping the object at uniform random
  yaws in all worlds at once and stepping ``settle_s`` (the CPU reset, batched);
* goals are drawn fresh per reset from the drawn settled pose, as the CPU env does;
* domain randomisation (``mass_range``, ``friction_range``) is redrawn per episode in
  per-world copies of ``body_mass``, ``body_inertia`` and ``geom_friction``.

Autoreset is SAME_STEP, as the trainer's Gymnasium vector env: the step that ends an
episode returns the new episode's observation; the final one is ``info["final_obs"]``.
Warp runs float32: observations and errors here are float32, the CPU env's float64.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from fbi_data.envs.inhand import InHandConfig, InHandEnv

#: registry names that have a batched twin here, and their task
WARP_ENVS = {"inhand-reorient": "reorient", "inhand-push": "push"}


@dataclass
class WarpConfig:
    """Settings of the batched simulation (the task settings are :class:`InHandConfig`)."""

    num_envs: int = 4096
    """Worlds simulated at once (``nworld``)."""
    device: str = "cuda"
    """Warp device, cpu or cuda[:i]; the torch tensors live on the same device."""
    seed: int = 0
    """Seeds the settled-state bank, goals and domain randomisation (``reset(seed=)`` reseeds)."""
    bank_size: int = 1024
    """Settled start states made at construction, at least one per world: the bank holds
    ``ceil(bank_size / num_envs) * num_envs`` states, one settle of ``settle_s`` per ``num_envs`` of them."""
    nconmax: int = 48
    """Contacts allocated per world.

    A settled object on the palm has up to ~12 contacts and ~80 constraint rows on the CPU (limits +
    pyramidal condim-4 contacts); the defaults leave room for more."""
    njmax: int = 256
    """Constraint rows allocated per world."""
    cuda_graph: bool = True
    """On CUDA, capture the ``substeps`` physics steps of a control period in one CUDA graph (one launch per
    env step instead of hundreds of kernels)."""

    def __post_init__(self):
        for name in ("num_envs", "bank_size", "nconmax", "njmax"):
            if getattr(self, name) < 1:
                raise ValueError(f"WarpConfig.{name} must be >= 1, got {getattr(self, name)}")


# --- quaternion ops on (..., 4) w-x-y-z tensors: torch twins of fbi_data.transforms ---------


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of w-x-y-z quaternions ``(..., 4)``."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (inverse of a unit quaternion), w-x-y-z ``(..., 4)``."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_about_z(angle: torch.Tensor) -> torch.Tensor:
    """Quaternions ``(..., 4)`` rotating by ``angle (...)`` rad about world z."""
    half = 0.5 * angle
    zero = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zero, zero, torch.sin(half)], dim=-1)


def quat_angle_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation angle (rad, in [0, pi]) from ``a`` to ``b`` ``(..., 4)``: ``2 acos(|<a, b>|)``."""
    dot = (torch.nn.functional.normalize(a, dim=-1) * torch.nn.functional.normalize(b, dim=-1)).sum(-1).abs()
    return 2.0 * torch.acos(dot.clamp(-1.0, 1.0))


def task_error(task: str, obj_pose: torch.Tensor, goal_pose: torch.Tensor) -> torch.Tensor:
    """Goal errors ``(N,)`` of object poses ``(N, 7)``: rotation angle (rad) for ``reorient``,
    palm-plane (world xy) distance (m) for ``push``; batched :func:`fbi_data.envs.inhand.task_error`."""
    if task == "reorient":
        return quat_angle_between(obj_pose[:, 3:7], goal_pose[:, 3:7])
    return torch.linalg.vector_norm(obj_pose[:, :2] - goal_pose[:, :2], dim=-1)


class InHandWarpEnv:
    """N in-hand worlds stepped together by MuJoCo Warp; tensors in, tensors out.

    ``reset(seed) -> (obs (N, O), info)`` and ``step(action (N, A) in [-1, 1]) ->
    (obs (N, O), reward (N,), terminated (N,), truncated (N,), info)``, float32 / bool tensors
    on ``self.device``. ``info`` holds the values of the step *before* any autoreset:
    ``final_obs (N, O)``, ``error``, ``min_error``, ``is_success``, ``dropped`` and
    ``success@T`` for every report threshold, each ``(N,)``. Observation layout, reward and
    termination are the CPU :class:`~fbi_data.envs.inhand.InHandEnv`'s.
    """

    def __init__(self, config: InHandConfig | None = None, warp: WarpConfig | None = None, **options):
        import mujoco_warp as mjw
        import warp as wp

        t0 = time.perf_counter()
        #: seconds of each part of the construction (benchmarks/env_throughput.py prints them)
        self.setup_s: dict[str, float] = {}
        self._wp, self._mjw = wp, mjw
        self.cpu_env = InHandEnv(config or InHandConfig(**options))
        self.config, self.warp_config = self.cpu_env.config, warp or WarpConfig()
        cfg, wcfg, env = self.config, self.warp_config, self.cpu_env
        self.model = env.model  # the CPU MjModel: what collection and replay use
        m, N = self.model, wcfg.num_envs
        self.num_envs, self.obs_dim, self.act_dim = N, env.obs_dim, m.nu
        self.observation_space, self.action_space = env.observation_space, env.action_space

        wp.config.log_level = wp.LOG_WARNING  # no line per compiled kernel module
        wp.init()
        self.wp_device = wp.get_device(wcfg.device)
        self.device = torch.device(wp.device_to_torch(self.wp_device))
        randomise = cfg.mass_range is not None or cfg.friction_range is not None
        batched = {"body_mass": N, "body_inertia": N, "geom_friction": N} if randomise else {}
        t0 = self._timed("scene", t0)  # the CPU env's model and Warp's start
        with wp.ScopedDevice(self.wp_device):
            self.wp_model = mjw.put_model(m, batch_sizes=batched)
            self.wp_data = mjw.make_data(m, nworld=N, nconmax=wcfg.nconmax, njmax=wcfg.njmax)
        t0 = self._timed("model", t0)
        d = self.wp_data
        # zero-copy views (N, .) of the Warp state; writes go straight to the simulation
        self.qpos, self.qvel, self.ctrl = wp.to_torch(d.qpos), wp.to_torch(d.qvel), wp.to_torch(d.ctrl)
        self._warmstart = wp.to_torch(d.qacc_warmstart)
        self._body_mass = wp.to_torch(self.wp_model.body_mass)  # (N or 1, nbody)
        self._body_inertia = wp.to_torch(self.wp_model.body_inertia)  # (N or 1, nbody, 3)
        self._geom_friction = wp.to_torch(self.wp_model.geom_friction)  # (N or 1, ngeom, 3)

        t = lambda x, **kw: torch.as_tensor(np.asarray(x), device=self.device, **kw)  # noqa: E731
        f32 = torch.float32
        self.ctrl_lo, self.ctrl_hi, self.ctrl_base = (t(x, dtype=f32) for x in (env.ctrl_lo, env.ctrl_hi, env.ctrl_base))
        self._hand_q, self._hand_v = t(env.hand_qpos_adr, dtype=torch.long), t(env.hand_dof_adr, dtype=torch.long)
        self._oq, self._ov, self._obj_body = env._oq, env._ov, env._obj_body
        self._obj_geoms = t(env._obj_geoms, dtype=torch.long)
        self._nominal_mass, self._nominal_inertia = env._nominal_mass, t(env._nominal_inertia, dtype=f32)
        self._nominal_friction = t(env._nominal_friction, dtype=f32)

        # per-world episode state
        self.goal_pose = torch.zeros((N, 7), device=self.device)
        self.start_pos = torch.zeros((N, 3), device=self.device)
        self.prev_action = torch.zeros((N, m.nu), device=self.device)
        self.prev_error = torch.zeros(N, device=self.device)
        self.min_error = torch.zeros(N, device=self.device)
        self.steps = torch.zeros(N, dtype=torch.long, device=self.device)
        self.within_steps = torch.zeros(N, dtype=torch.long, device=self.device)
        self.held = torch.zeros(N, dtype=torch.bool, device=self.device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(wcfg.seed)

        self._graph = None
        self._load_kernels()
        with wp.ScopedDevice(self.wp_device):
            mjw.step(self.wp_model, d)  # load every kernel (the per-model closures too) before any capture
        wp.synchronize_device(self.wp_device)
        t0 = self._timed("kernels", t0)
        if wcfg.cuda_graph and self.wp_device.is_cuda:
            with wp.ScopedCapture(device=self.wp_device) as capture:
                for _ in range(cfg.substeps):
                    mjw.step(self.wp_model, d)
            self._graph = capture.graph
            t0 = self._timed("capture", t0)
        self.bank_qpos, self.bank_qvel, self.bank_warmstart = self._settle_bank()
        self._timed("bank", t0)

    def _timed(self, part: str, t0: float) -> float:
        now = time.perf_counter()
        self.setup_s[part] = now - t0
        return now

    def _load_kernels(self) -> None:
        """Compile (or load from Warp's kernel cache) mujoco_warp's modules in parallel threads, one per core:
        compiled one after another at the first step they took minutes on an H200 (docs/benchmarks.md,
        "MuJoCo Warp env"). The per-model closures the first step makes are compiled then."""
        self._wp.load_module("mujoco_warp", self.wp_device, recursive=True, max_workers=os.cpu_count() or 1)

    # --- physics ------------------------------------------------------------------

    def _sync_torch(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.current_stream(self.device).synchronize()

    def simulate(self, substeps: int | None = None) -> None:
        """Advance every world by ``substeps`` physics steps (default: one control period),
        with the controls in ``self.ctrl``."""
        wp = self._wp
        n = self.config.substeps if substeps is None else substeps
        if n == 0:
            return
        self._sync_torch()  # torch's writes to ctrl/qpos happen before Warp's stream reads them
        if self._graph is not None and n == self.config.substeps:
            wp.capture_launch(self._graph)
        else:
            with wp.ScopedDevice(self.wp_device):
                for _ in range(n):
                    self._mjw.step(self.wp_model, self.wp_data)
        wp.synchronize_device(self.wp_device)

    def _settle_bank(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Settled start states ``qpos (B, nq)``, ``qvel (B, nv)``, solver warmstart ``(B, nv)``:
        the CPU reset (object dropped at a uniform yaw, hand at its base pose, ``settle_s``)
        run in all worlds at once, ``ceil(bank_size / N)`` times."""
        cfg, N, oq = self.config, self.num_envs, self._oq
        settle = int(round(cfg.settle_s / cfg.timestep))
        qpos0 = torch.as_tensor(self.model.qpos0, dtype=torch.float32, device=self.device)
        banks = []
        for _ in range(math.ceil(self.warp_config.bank_size / N)):
            self._mjw.reset_data(self.wp_model, self.wp_data)
            self._randomise(torch.ones(N, dtype=torch.bool, device=self.device))
            yaw = self._uniform(N, -math.pi, math.pi)
            qpos = qpos0.expand(N, -1).clone()
            qpos[:, oq + 3 : oq + 7] = quat_about_z(yaw)
            self.qpos.copy_(qpos)
            self.ctrl.copy_(self.ctrl_base.expand(N, -1))
            for _ in range(settle // cfg.substeps):  # whole control periods: the CUDA graph
                self.simulate()
            self.simulate(settle % cfg.substeps)
            banks.append((self.qpos.clone(), self.qvel.clone(), self._warmstart.clone()))
        return tuple(torch.cat(b) for b in zip(*banks))

    # --- actions ------------------------------------------------------------------

    def action_to_ctrl(self, action: torch.Tensor) -> torch.Tensor:
        """Actuator targets ``(N, nu)`` for actions ``(N, nu)`` in [-1, 1] (as the CPU env's)."""
        a = action.clamp(-1.0, 1.0)
        if self.config.relative_actions:
            step = self.config.relative_step * (self.ctrl_hi - self.ctrl_lo)
            return torch.minimum(torch.maximum(self.ctrl + a * step, self.ctrl_lo), self.ctrl_hi)
        b = self.ctrl_base
        return torch.where(a >= 0, b + a * (self.ctrl_hi - b), b + a * (b - self.ctrl_lo))

    # --- state ----------------------------------------------------------------------

    @property
    def object_pose(self) -> torch.Tensor:
        """``(N, 7)`` world poses of the objects, m + w-x-y-z."""
        return self.qpos[:, self._oq : self._oq + 7]

    def error(self) -> torch.Tensor:
        """Current goal errors ``(N,)``: rad (reorient) or m (push)."""
        return task_error(self.config.task, self.object_pose, self.goal_pose)

    def observation(self) -> torch.Tensor:
        """Observations ``(N, O)`` float32, the CPU env's layout."""
        pose = self.object_pose
        rel = quat_mul(self.goal_pose[:, 3:7], quat_conj(pose[:, 3:7]))
        rel = torch.where(rel[:, :1] >= 0, rel, -rel)
        return torch.cat(
            [
                self.qpos[:, self._hand_q],
                self.qvel[:, self._hand_v],
                pose[:, :3] - self.start_pos,
                pose[:, 3:7],
                self.qvel[:, self._ov : self._ov + 6],
                self.goal_pose[:, :3] - pose[:, :3],
                self.goal_pose[:, 3:7],
                rel,
                self.error()[:, None],
                self.prev_action,
            ],
            dim=1,
        )

    def _uniform(self, n: int, lo: float, hi: float) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=self.generator, device=self.device)

    def _randomise(self, mask: torch.Tensor) -> None:
        """Redraw object mass/inertia and friction scales in the worlds of ``mask (N,)``."""
        cfg, N, b = self.config, self.num_envs, self._obj_body
        if cfg.mass_range is None and cfg.friction_range is None:
            return
        k = self._uniform(N, *cfg.mass_range) if cfg.mass_range else torch.ones(N, device=self.device)
        self._body_mass[:, b] = torch.where(mask, self._nominal_mass * k, self._body_mass[:, b])
        self._body_inertia[:, b] = torch.where(mask[:, None], self._nominal_inertia * k[:, None], self._body_inertia[:, b])
        f = self._uniform(N, *cfg.friction_range) if cfg.friction_range else torch.ones(N, device=self.device)
        g = self._obj_geoms
        self._geom_friction[:, g, 0] = torch.where(mask[:, None], self._nominal_friction * f[:, None], self._geom_friction[:, g, 0])

    def _sample_goals(self, pose: torch.Tensor) -> torch.Tensor:
        """Goal poses ``(N, 7)`` for settled poses ``(N, 7)`` (the CPU env's ``_sample_goal``)."""
        cfg, N = self.config, pose.shape[0]
        goal = pose.clone()
        if cfg.task == "reorient":
            if cfg.goal_mode == "z":
                sign = torch.where(torch.rand(N, generator=self.generator, device=self.device) < 0.5, -1.0, 1.0)
                goal[:, 3:7] = quat_mul(quat_about_z(self._uniform(N, *cfg.goal_angle) * sign), pose[:, 3:7])
            else:
                q = torch.randn((N, 4), generator=self.generator, device=self.device)
                goal[:, 3:7] = torch.nn.functional.normalize(q, dim=-1)
        else:
            r, phi = self._uniform(N, *cfg.push_radius), self._uniform(N, -math.pi, math.pi)
            goal[:, :2] += r[:, None] * torch.stack([torch.cos(phi), torch.sin(phi)], dim=1)
        return goal

    def start_episodes(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor, goal_pose: torch.Tensor,
                       warmstart: torch.Tensor | None = None) -> None:
        """Start new episodes in the worlds of ``mask (N,)`` from settled states ``qpos (N, nq)``,
        ``qvel (N, nv)`` with goals ``goal_pose (N, 7)`` (rows of unmasked worlds are ignored);
        the hand targets its base pose. ``reset`` draws these from the bank; a test can pass
        the CPU env's own settled states."""
        m1 = mask[:, None]
        self.qpos.copy_(torch.where(m1, qpos, self.qpos))
        self.qvel.copy_(torch.where(m1, qvel, self.qvel))
        ws = torch.zeros_like(self._warmstart) if warmstart is None else warmstart
        self._warmstart.copy_(torch.where(m1, ws, self._warmstart))
        self.ctrl.copy_(torch.where(m1, self.ctrl_base, self.ctrl))
        self.start_pos = torch.where(m1, qpos[:, self._oq : self._oq + 3], self.start_pos)
        self.goal_pose = torch.where(m1, goal_pose, self.goal_pose)
        self.prev_action = torch.where(m1, 0.0, self.prev_action)
        self.steps = torch.where(mask, 0, self.steps)
        err = self.error()
        self.prev_error = torch.where(mask, err, self.prev_error)
        self.min_error = torch.where(mask, err, self.min_error)
        self.within_steps = torch.where(mask, 0, self.within_steps)
        self.held = self.held & ~mask

    def _reset_worlds(self, mask: torch.Tensor) -> None:
        k = torch.randint(self.bank_qpos.shape[0], (self.num_envs,), generator=self.generator, device=self.device)
        qpos = self.bank_qpos[k]
        self._randomise(mask)
        self.start_episodes(mask, qpos, self.bank_qvel[k], self._sample_goals(qpos[:, self._oq : self._oq + 7]),
                            self.bank_warmstart[k])

    def _info(self, dropped: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.config
        info = {"error": self.prev_error, "min_error": self.min_error,
                "is_success": self.min_error <= cfg.success_threshold, "is_success_held": self.held.clone(),
                "dropped": dropped}
        for thr in cfg.report_thresholds:
            info[f"success@{thr:g}"] = self.min_error <= thr
        return info

    # --- vector-env API ---------------------------------------------------------------

    def reset(self, seed: int | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """New episodes in every world (``seed`` reseeds the generator); ``(obs (N, O), info)``."""
        if seed is not None:
            self.generator.manual_seed(seed)
        self._reset_worlds(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        return self.observation(), self._info(torch.zeros(self.num_envs, dtype=torch.bool, device=self.device))

    def step(self, action: torch.Tensor):
        """One control step in every world, then autoreset of the worlds that ended (see the class
        docstring). ``action (N, A)`` in [-1, 1] on any device."""
        cfg = self.config
        action = action.to(self.device, torch.float32).clamp(-1.0, 1.0)
        self.ctrl.copy_(self.action_to_ctrl(action))
        self.simulate()
        self.steps += 1
        err = self.error()
        self.min_error = torch.minimum(self.min_error, err)
        pos = self.object_pose[:, :3]
        drift = torch.linalg.vector_norm(pos[:, :2] - self.start_pos[:, :2], dim=-1)
        dropped = (pos[:, 2] < self.start_pos[:, 2] - cfg.drop_height) | (drift > cfg.drop_radius)
        success = err <= cfg.success_threshold
        self.within_steps = torch.where(success, self.within_steps + 1, 0)
        self.held = self.held | (self.within_steps >= cfg.success_hold_steps)
        # scale push errors (m) to the order of rotation errors (rad), as the CPU env
        unit = 1.0 if cfg.task == "reorient" else 100.0
        reward = cfg.reward_progress * unit * (self.prev_error - err) - cfg.reward_error * unit * err
        reward = reward - cfg.reward_action_rate * ((action - self.prev_action) ** 2).sum(-1)
        if cfg.task == "reorient":
            reward = reward - cfg.reward_drift * drift
        reward = reward + cfg.reward_success * success - cfg.reward_drop * dropped
        self.prev_error, self.prev_action = err, action
        terminated = dropped | (self.held & cfg.terminate_on_success)
        truncated = (self.steps >= cfg.max_steps) & ~terminated
        self.held = self.held | (truncated & success)  # within the threshold at the end, as the CPU env
        info = self._info(dropped)
        info["final_obs"] = self.observation()
        self._reset_worlds(terminated | truncated)
        return self.observation(), reward, terminated, truncated, info

    def close(self) -> None:
        """Release the CUDA graph (the Warp arrays go with the object)."""
        self._graph = None


def make_warp_env(name: str, warp: WarpConfig | None = None, **options) -> InHandWarpEnv:
    """The batched twin of ``make_env(name, **options)`` (``inhand-reorient``, ``inhand-push``)."""
    if name not in WARP_ENVS:
        raise KeyError(f"no MuJoCo Warp version of {name!r}; batched: {', '.join(WARP_ENVS)}")
    try:
        config = InHandConfig(task=WARP_ENVS[name], **options)
    except TypeError as exc:
        raise ValueError(f"environment {name!r}: bad options {sorted(options)}: {exc}") from None
    return InHandWarpEnv(config, warp)
