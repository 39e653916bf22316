"""In-hand manipulation tasks on the Shadow Hand, palm up: reorientation and push.

The scene comes from :func:`fbi_data.sim.scene.build_scene` (the same model that
``fbi-data replay`` compiles from ``model_xml``), so a recorded episode replays
in exactly the physics it was simulated in.

Actions are absolute joint targets. ``a`` in ``[-1, 1]`` maps piecewise linearly
onto each actuator's control range with ``a = 0`` at the resting base pose
(``ctrl = base + a (hi - base)`` for ``a > 0``, ``base + a (base - lo)`` below),
so an untrained Gaussian policy starts around a pose that holds the object.
With ``relative_actions`` the target moves instead by ``a * relative_step``
of the range per control step.

Two successes are reported. ``is_success`` (first touch, the paper's): the error fell below
the threshold at some step. ``is_success_held``: it stayed below for ``success_hold_steps``
consecutive control steps (or was below at the episode's last step), a task a user would call
solved; a policy that passes through the goal has the first and not the second. With
``terminate_on_success`` the episode ends once the success has held. The info dict also
reports, for every threshold in ``report_thresholds``, whether the error ever fell below it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import gymnasium as gym
import mujoco
import numpy as np

from fbi_data.hands import get_hand
from fbi_data.mjmodel.bodies import OBJECT_BODY
from fbi_data.objects import get_object
from fbi_data.sim.scene import Scene, SceneConfig, build_scene
from fbi_data.transforms import quat_angle_between, quat_conj, quat_from_axis_angle, quat_mul, quat_normalize

TASKS = ("reorient", "push")
GOAL_MODES = ("z", "arbitrary")
#: default success threshold per task: rad (reorient), m (push) -- the paper's
DEFAULT_THRESHOLD = {"reorient": 0.1, "push": 0.001}
DEFAULT_REPORT = {"reorient": (0.1, 0.2), "push": (0.001, 0.005, 0.01)}


@dataclass
class InHandConfig:
    """Settings of an in-hand task (defaults in one place)."""

    task: str = "reorient"
    """``reorient`` (reach a goal orientation) or ``push`` (reach a goal position on the palm)."""
    object: str = "cube"
    """Object registry name or mesh path."""
    object_scale: float = 1.0
    """Uniform object scale."""
    hand: str = "shadow"
    """Hand registry name or MJCF / URDF file."""
    control_hz: float = 25.0
    """Control rate (Hz); 1 / (control_hz * timestep) must be an integer number of physics steps."""
    timestep: float = 0.002
    """Physics step (s)."""
    max_steps: int = 100
    """Episode length in control steps (at 25 Hz, 100 steps = 4 s)."""
    settle_s: float = 0.4
    """Time (s) the object settles in the resting hand before an episode starts."""
    goal_mode: str = "z"
    """``z``: the goal is the start orientation rotated about the palm normal (world z) by an angle of magnitude
    in ``goal_angle`` and random sign; ``arbitrary``: a uniformly random orientation."""
    goal_angle: tuple[float, float] = (0.3, 0.75)
    """(min, max) magnitude (rad) of the goal rotation of goal_mode z.

    The maximum stays below 45 degrees, half the cube's 90-degree symmetry about the palm normal: a goal
    of +60 degrees looks like one of -30 in a point cloud but needs the opposite turn (docs/pipelines.md).
    The minimum goal distances exceed every report threshold, so no episode starts solved."""
    push_radius: tuple[float, float] = (0.012, 0.025)
    """(min, max) distance (m) of the push target from the settled object, sampled in the palm plane (world xy)."""
    success_threshold: float | None = None
    """Goal reached at this error: rad (reorient) or m (push, measured in the palm plane); None: the paper's
    0.1 rad / 1 mm."""
    report_thresholds: tuple[float, ...] | None = None
    """Errors for which the info dict reports whether the episode ever got below them (None: the task's)."""
    terminate_on_success: bool = True
    """End the episode when the success has held for ``success_hold_steps`` steps."""
    success_hold_steps: int = 5
    """Consecutive control steps within the threshold that make ``is_success_held`` (1: the first touch)."""
    relative_actions: bool = False
    """Actions move the joint targets by ``a * relative_step`` of the range per control step, instead of
    setting them."""
    relative_step: float = 0.05
    """Fraction of each actuator's range a relative action of 1 moves its target per control step."""
    base_flex: float = 0.4
    """Resting pose as a fraction of each finger actuator's range (wrist at 0)."""
    mass_range: tuple[float, float] | None = None
    """Multiplicative domain randomisation of the object's mass (and inertia) per episode; None: off."""
    friction_range: tuple[float, float] | None = None
    """Multiplicative domain randomisation of the object's sliding friction per episode; None: off."""
    drop_height: float = 0.04
    """The episode ends (dropped) when the object falls this far (m) below its settled height."""
    drop_radius: float = 0.08
    """The episode also ends (dropped) when the object moves this far (m) from its start in the palm plane."""
    reward_progress: float = 10.0
    """Weight of the dense reward on the decrease of the error per step (push errors in cm)."""
    reward_error: float = 0.0
    """Weight of a per-step penalty on the error; off by default: with termination on drop it pays the agent
    to drop the object early, which PPO finds within 50k steps on push."""
    reward_success: float = 10.0
    """Reward of a step at which the goal is reached."""
    reward_drop: float = 10.0
    """Penalty of a drop."""
    reward_action_rate: float = 0.01
    """Weight of the penalty on the squared change of the action per step."""
    reward_drift: float = 1.0
    """Weight of the penalty on the object's drift (m) in the palm plane from its start (reorient only)."""

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"InHandConfig.task must be one of {TASKS}, got {self.task!r}")
        if self.goal_mode not in GOAL_MODES:
            raise ValueError(f"InHandConfig.goal_mode must be one of {GOAL_MODES}, got {self.goal_mode!r}")
        if self.max_steps < 1:
            raise ValueError(f"InHandConfig.max_steps must be >= 1, got {self.max_steps}")
        if self.success_hold_steps < 1:
            raise ValueError(f"InHandConfig.success_hold_steps must be >= 1, got {self.success_hold_steps}")
        substeps = 1.0 / (self.control_hz * self.timestep)
        if abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(f"InHandConfig: 1/(control_hz*timestep) = {substeps:.4g} must be an integer")
        for name in ("goal_angle", "push_radius"):
            r = getattr(self, name)
            if len(r) != 2 or not 0 <= r[0] <= r[1]:
                raise ValueError(f"InHandConfig.{name} must be (min, max) with 0 <= min <= max, got {r}")
            setattr(self, name, (float(r[0]), float(r[1])))
        for name in ("mass_range", "friction_range"):
            r = getattr(self, name)
            if r is not None and not 0 < r[0] <= r[1]:
                raise ValueError(f"InHandConfig.{name} must be (lo, hi) with 0 < lo <= hi, got {r}")
        if self.success_threshold is None:
            self.success_threshold = DEFAULT_THRESHOLD[self.task]
        if self.success_threshold <= 0:
            raise ValueError(f"InHandConfig.success_threshold must be positive, got {self.success_threshold}")
        if self.report_thresholds is None:
            self.report_thresholds = DEFAULT_REPORT[self.task]
        self.report_thresholds = tuple(self.report_thresholds)

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * self.timestep)))


def _config_diff(a: InHandConfig, b: InHandConfig) -> str:
    """The fields in which two configs differ, ``name: a != b``."""
    da, db = asdict(a), asdict(b)
    return ", ".join(f"{k}: {da[k]!r} != {db[k]!r}" for k in da if da[k] != db[k])


def task_error(task: str, obj_pose: np.ndarray, goal_pose: np.ndarray) -> float:
    """Goal error of an object pose: rotation angle (rad) for ``reorient``, palm-plane
    (world xy) distance (m) for ``push``."""
    if task == "reorient":
        return float(quat_angle_between(obj_pose[3:7], goal_pose[3:7]))
    return float(np.linalg.norm(obj_pose[:2] - goal_pose[:2]))


class InHandEnv(gym.Env):
    """Shadow Hand palm up with a free object; Gymnasium API, MuJoCo physics.

    Observation (float32): hand joint positions (J) and velocities (J), object
    position relative to its settled start (3), quaternion (4), linear and angular
    velocity (6), goal position relative to the object (3), goal quaternion (4),
    relative rotation goal * conj(object) with w >= 0 (4), task error (1),
    previous action (A).
    """

    metadata = {"render_modes": []}

    def __init__(self, config: InHandConfig | None = None, **options):
        self.config = config or InHandConfig(**options)
        cfg = self.config
        hand = get_hand(cfg.hand)
        obj = get_object(cfg.object, scale=cfg.object_scale)
        self.scene: Scene = build_scene(hand, obj, SceneConfig(timestep=cfg.timestep, table=False))
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        m = self.model
        lo, hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
        wrist = np.array(["WRJ" in m.actuator(i).name for i in range(m.nu)])
        self.ctrl_lo, self.ctrl_hi = lo, hi
        self.ctrl_base = np.where(wrist, np.clip(0.0, lo, hi), lo + cfg.base_flex * (hi - lo))
        self._obj_body = m.body(OBJECT_BODY).id
        geoms = range(m.body_geomadr[self._obj_body], m.body_geomadr[self._obj_body] + m.body_geomnum[self._obj_body])
        self._obj_geoms = np.array([g for g in geoms if m.geom_contype[g] or m.geom_conaffinity[g]])
        self._nominal_mass = float(m.body_mass[self._obj_body])
        self._nominal_inertia = m.body_inertia[self._obj_body].copy()
        self._nominal_friction = m.geom_friction[self._obj_geoms, 0].copy()
        self.hand_qpos_adr, self.hand_dof_adr = self.scene.hand_qpos_adr, self.scene.hand_dof_adr
        self._oq, self._ov = self.scene.object_qpos_adr, self.scene.object_dof_adr
        nj, nu = len(self.hand_qpos_adr), m.nu
        self.obs_dim = 2 * nj + 3 + 4 + 6 + 3 + 4 + 4 + 1 + nu
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.obs_dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(nu,), dtype=np.float32)
        self.goal_pose = np.zeros(7)
        self.start_pos = np.zeros(3)
        self.prev_action = np.zeros(nu)
        self.steps = 0
        self.min_error = np.inf
        self.within_steps = 0
        self.held = False
        self._prev_error = 0.0

    # --- actions ----------------------------------------------------------------

    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        """Actuator targets (nu,) for an action in [-1, 1] (see the module docstring)."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        if self.config.relative_actions:
            return np.clip(self.data.ctrl + a * self.config.relative_step * (self.ctrl_hi - self.ctrl_lo), self.ctrl_lo, self.ctrl_hi)
        b = self.ctrl_base
        return np.where(a >= 0, b + a * (self.ctrl_hi - b), b + a * (b - self.ctrl_lo))

    def ctrl_to_action(self, ctrl: np.ndarray) -> np.ndarray:
        """Inverse of the absolute mapping: the action whose target is ``ctrl``."""
        b = self.ctrl_base
        up = (ctrl - b) / np.maximum(self.ctrl_hi - b, 1e-9)
        down = (ctrl - b) / np.maximum(b - self.ctrl_lo, 1e-9)
        return np.clip(np.where(ctrl >= b, up, down), -1.0, 1.0)

    # --- state ------------------------------------------------------------------

    @property
    def object_pose(self) -> np.ndarray:
        """(7,) world pose of the object, m + w-x-y-z."""
        return self.data.qpos[self._oq : self._oq + 7].copy()

    @property
    def hand_qpos(self) -> np.ndarray:
        """(J,) hand joint positions in ``hand.joint_names`` order, rad."""
        return self.data.qpos[self.hand_qpos_adr].copy()

    @property
    def object_mass(self) -> float:
        """Current object mass (kg), after domain randomisation."""
        return float(self.model.body_mass[self._obj_body])

    def error(self) -> float:
        return task_error(self.config.task, self.object_pose, self.goal_pose)

    def observation(self) -> np.ndarray:
        """The current observation vector (O,) float32 (layout in the class docstring)."""
        d = self.data
        pose = self.object_pose
        rel = quat_mul(self.goal_pose[3:7], quat_conj(pose[3:7]))
        rel = rel if rel[0] >= 0 else -rel
        return np.concatenate(
            [
                d.qpos[self.hand_qpos_adr],
                d.qvel[self.hand_dof_adr],
                pose[:3] - self.start_pos,
                pose[3:7],
                d.qvel[self._ov : self._ov + 6],
                self.goal_pose[:3] - pose[:3],
                self.goal_pose[3:7],
                rel,
                [self.error()],
                self.prev_action,
            ]
        ).astype(np.float32)

    def _randomise(self) -> None:
        cfg, m = self.config, self.model
        k = self.np_random.uniform(*cfg.mass_range) if cfg.mass_range else 1.0
        m.body_mass[self._obj_body] = self._nominal_mass * k
        m.body_inertia[self._obj_body] = self._nominal_inertia * k
        f = self.np_random.uniform(*cfg.friction_range) if cfg.friction_range else 1.0
        m.geom_friction[self._obj_geoms, 0] = self._nominal_friction * f

    def _sample_goal(self, pose: np.ndarray) -> np.ndarray:
        cfg, rng = self.config, self.np_random
        goal = pose.copy()
        if cfg.task == "reorient":
            if cfg.goal_mode == "z":
                angle = rng.uniform(*cfg.goal_angle) * rng.choice([-1.0, 1.0])
                goal[3:7] = quat_mul(quat_from_axis_angle([0, 0, 1], angle), pose[3:7])
            else:
                goal[3:7] = quat_normalize(rng.normal(size=4))
        else:
            r = rng.uniform(*cfg.push_radius)
            phi = rng.uniform(-np.pi, np.pi)
            goal[:2] += r * np.array([np.cos(phi), np.sin(phi)])
        return goal

    # --- Gymnasium API ------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        m, d = self.model, self.data
        self._randomise()
        mujoco.mj_resetData(m, d)
        oq = self._oq
        d.qpos[oq + 3 : oq + 7] = quat_from_axis_angle([0, 0, 1], self.np_random.uniform(-np.pi, np.pi))
        d.ctrl[:] = self.ctrl_base
        for _ in range(int(round(self.config.settle_s / self.config.timestep))):
            mujoco.mj_step(m, d)
        pose = self.object_pose
        self.start_pos = pose[:3].copy()
        self.goal_pose = self._sample_goal(pose)
        self.prev_action = np.zeros(m.nu)
        self.steps = 0
        self._prev_error = self.error()
        self.min_error = self._prev_error
        self.within_steps, self.held = 0, False
        return self.observation(), self._info(dropped=False)

    def step(self, action):
        cfg, m, d = self.config, self.model, self.data
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        d.ctrl[:] = self.action_to_ctrl(action)
        for _ in range(cfg.substeps):
            mujoco.mj_step(m, d)
        self.steps += 1
        err = self.error()
        self.min_error = min(self.min_error, err)
        pos = self.object_pose[:3]
        drift = float(np.linalg.norm(pos[:2] - self.start_pos[:2]))
        dropped = bool(pos[2] < self.start_pos[2] - cfg.drop_height or drift > cfg.drop_radius)
        success = err <= cfg.success_threshold
        self.within_steps = self.within_steps + 1 if success else 0
        self.held = self.held or self.within_steps >= cfg.success_hold_steps
        # scale push errors (m) to the order of rotation errors (rad)
        unit = 1.0 if cfg.task == "reorient" else 100.0
        reward = cfg.reward_progress * unit * (self._prev_error - err) - cfg.reward_error * unit * err
        reward -= cfg.reward_action_rate * float(np.sum((action - self.prev_action) ** 2))
        if cfg.task == "reorient":
            reward -= cfg.reward_drift * drift
        reward += cfg.reward_success * success - cfg.reward_drop * dropped
        self._prev_error = err
        self.prev_action = action
        terminated = dropped or (self.held and cfg.terminate_on_success)
        truncated = self.steps >= cfg.max_steps and not terminated
        if truncated and success:  # within the threshold at the episode's end: held as far as it could be
            self.held = True
        return self.observation(), float(reward), terminated, truncated, self._info(dropped=dropped)

    def _info(self, dropped: bool) -> dict:
        cfg = self.config
        info = {
            "error": self._prev_error,
            "min_error": self.min_error,
            "is_success": bool(self.min_error <= cfg.success_threshold),
            "is_success_held": bool(self.held),
            "dropped": dropped,
        }
        for t in cfg.report_thresholds:
            info[f"success@{t:g}"] = bool(self.min_error <= t)
        return info

    def copy_state(self, src: InHandEnv) -> None:
        """Make this env a twin of ``src`` (same config): its physics state, its episode's
        randomised object and its goal and counters, so that a planner can step it ahead."""
        if self.config != src.config:  # another object or scale is another model: its state does not fit
            raise ValueError(f"copy_state: the source env's config differs ({_config_diff(self.config, src.config)})")
        m, sm = self.model, src.model
        m.body_mass[:], m.body_inertia[:], m.geom_friction[:] = sm.body_mass, sm.body_inertia, sm.geom_friction
        mujoco.mj_copyData(self.data, m, src.data)
        self.goal_pose, self.start_pos, self.prev_action = src.goal_pose.copy(), src.start_pos.copy(), src.prev_action.copy()
        self.steps, self.min_error, self._prev_error = src.steps, src.min_error, src._prev_error
        self.within_steps, self.held = src.within_steps, src.held

    def options(self) -> dict:
        """The config as a plain dict (stored with checkpoints and trajectory files)."""
        return asdict(self.config)
