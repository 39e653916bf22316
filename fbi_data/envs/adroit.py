"""Adroit Door, Hammer and Pen on the gymnasium-robotics MJCF assets.

gymnasium-robotics 1.4's environment classes fail under mujoco 4 (an assertion on
joint types), so the tasks are rebuilt here from its XML assets with the same
actuator gains, action mapping (``ctrl = mean + a * half_range``), frame skip
(5 x 2 ms = 100 Hz control), reset randomisation, observations, dense rewards and
per-step ``goal_achieved`` test as the originals:

- door: hinge angle >= 1.35 rad;
- hammer: nail within 1 cm of its goal;
- pen: pen within 7.5 cm of the target and orientation cosine > 0.95.

Episode success follows the original mj_envs ``evaluate_success``: the goal is
achieved on more than 25 (door, hammer) or 20 (pen) steps of the episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

TASKS = ("door", "hammer", "pen")
#: steps with goal_achieved needed for episode success (mj_envs evaluate_success)
SUCCESS_STEPS = {"door": 25, "hammer": 25, "pen": 20}


@dataclass
class AdroitConfig:
    """An Adroit task of gymnasium-robotics."""

    task: str = "door"
    """door, hammer or pen."""
    max_steps: int = 200
    """Episode length in control steps (200, as in gymnasium-robotics' registration)."""
    frame_skip: int = 5
    """Physics steps per control step."""
    sparse_reward: bool = False
    """gymnasium-robotics' sparse reward instead of its dense one."""

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"AdroitConfig.task must be one of {TASKS}, got {self.task!r}")
        if self.max_steps < 1 or self.frame_skip < 1:
            raise ValueError("AdroitConfig.max_steps and AdroitConfig.frame_skip must be >= 1")


def adroit_xml_path(task: str):
    from fbi_data.mjmodel.files import gymnasium_robotics_assets

    return gymnasium_robotics_assets() / "adroit_hand" / f"adroit_{task}.xml"


def _rotations():
    """gymnasium-robotics' ``utils/rotations.py`` (the originals' Euler convention), loaded
    from its file so the package ``__init__`` (env registration, version warnings) stays out."""
    global _ROTATIONS
    if _ROTATIONS is None:
        import importlib.util

        from fbi_data.mjmodel.files import gymnasium_robotics_assets

        path = gymnasium_robotics_assets().parent.parent / "utils" / "rotations.py"
        spec = importlib.util.spec_from_file_location("_gr_rotations", path)
        _ROTATIONS = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(_ROTATIONS)
    return _ROTATIONS


_ROTATIONS = None


class AdroitEnv(gym.Env):
    """One Adroit task; ``info["goal_achieved"]`` per step, ``info["is_success"]`` per episode so far."""

    metadata = {"render_modes": []}

    def __init__(self, config: AdroitConfig | None = None, **options):
        self.config = config or AdroitConfig(**options)
        task = self.config.task
        path = adroit_xml_path(task)
        if not path.exists():
            raise FileNotFoundError(f"{path}: Adroit asset not found (is gymnasium-robotics installed?)")
        self.model = mujoco.MjModel.from_xml_path(str(path))
        self.data = mujoco.MjData(self.model)
        m = self.model
        act = lambda n: m.actuator(n).id  # noqa: E731
        # actuator sensitivity as in the originals
        m.actuator_gainprm[act("A_WRJ1") : act("A_WRJ0") + 1, :3] = [10, 0, 0]
        m.actuator_gainprm[act("A_FFJ3") : act("A_THJ0") + 1, :3] = [1, 0, 0]
        m.actuator_biasprm[act("A_WRJ1") : act("A_WRJ0") + 1, :3] = [0, -10, 0]
        m.actuator_biasprm[act("A_FFJ3") : act("A_THJ0") + 1, :3] = [0, -1, 0]
        self.act_mean = m.actuator_ctrlrange.mean(axis=1)
        self.act_rng = 0.5 * (m.actuator_ctrlrange[:, 1] - m.actuator_ctrlrange[:, 0])
        self.init_qpos, self.init_qvel = m.qpos0.copy(), np.zeros(m.nv)
        site, body = (lambda n: m.site(n).id), (lambda n: m.body(n).id)
        if task == "door":
            self.door_hinge = m.jnt_dofadr[m.joint("door_hinge").id]
            self.grasp, self.handle, self.door_body = site("S_grasp"), site("S_handle"), body("frame")
        elif task == "hammer":
            self.target_site, self.grasp, self.obj_body = site("S_target"), site("S_grasp"), body("Object")
            self.tool, self.goal_site, self.board = site("tool"), site("nail_goal"), body("nail_board")
            self.nail_sensor = m.sensor("S_nail").adr[0]
        else:
            self.target_body, self.obj_body, self.eps_ball = body("target"), body("Object"), site("eps_ball")
            self.obj_t, self.obj_b = site("object_top"), site("object_bottom")
            self.tar_t, self.tar_b = site("target_top"), site("target_bottom")
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(m.nu,), dtype=np.float32)
        mujoco.mj_forward(m, self.data)
        self._lengths()
        obs_dim = self._obs().shape[0]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float64)
        self.steps = 0
        self.achieved_steps = 0

    def _lengths(self) -> None:
        if self.config.task == "pen":
            x = self.data.site_xpos
            self.pen_length = np.linalg.norm(x[self.obj_t] - x[self.obj_b])
            self.tar_length = np.linalg.norm(x[self.tar_t] - x[self.tar_b])

    def _pen_state(self):
        x = self.data.site_xpos
        obj_pos = self.data.xpos[self.obj_body].copy()
        obj_orien = (x[self.obj_t] - x[self.obj_b]) / self.pen_length
        desired_orien = (x[self.tar_t] - x[self.tar_b]) / self.tar_length
        return obj_pos, x[self.eps_ball].copy(), obj_orien, desired_orien

    def _obs(self) -> np.ndarray:
        d, task = self.data, self.config.task
        qp = d.qpos.ravel()
        if task == "door":
            palm, handle = d.site_xpos[self.grasp], d.site_xpos[self.handle]
            door_pos = d.qpos[self.door_hinge]
            return np.concatenate([qp[1:-2], [qp[-1]], [door_pos], palm, handle, palm - handle, [1.0 if door_pos > 1.0 else -1.0]])
        if task == "hammer":
            qv = np.clip(d.qvel.ravel(), -1.0, 1.0)
            obj_rot = _rotations().quat2euler(d.xquat[self.obj_body].ravel()).ravel()
            nail_impact = np.clip(d.sensordata[self.nail_sensor], -1.0, 1.0)
            return np.concatenate([qp[:-6], qv[-6:], d.site_xpos[self.grasp], d.xpos[self.obj_body], obj_rot,
                                   d.site_xpos[self.target_site], [nail_impact]])
        obj_pos, desired_pos, obj_orien, desired_orien = self._pen_state()
        return np.concatenate([qp[:-6], obj_pos, d.qvel[-6:], obj_orien, desired_orien, obj_pos - desired_pos,
                               obj_orien - desired_orien])

    def _reward(self) -> tuple[float, bool]:
        d, task, sparse = self.data, self.config.task, self.config.sparse_reward
        if task == "door":
            gd = d.qpos[self.door_hinge]
            achieved = bool(gd >= 1.35)
            if sparse:
                return (10.0 if achieved else -0.1), achieved
            r = 0.1 * np.linalg.norm(d.site_xpos[self.grasp] - d.site_xpos[self.handle])
            r += -0.1 * (gd - 1.57) ** 2 - 1e-5 * np.sum(d.qvel**2)
            r += 2 * (gd > 0.2) + 8 * (gd > 1.0) + 10 * (gd > 1.35)
            return float(r), achieved
        if task == "hammer":
            hamm, palm = d.xpos[self.obj_body], d.site_xpos[self.grasp]
            head, nail, goal = d.site_xpos[self.tool], d.site_xpos[self.target_site], d.site_xpos[self.goal_site]
            gd = np.linalg.norm(nail - goal)
            achieved = bool(gd < 0.01)
            if sparse:
                return (10.0 if achieved else -0.1), achieved
            r = 0.1 * np.linalg.norm(palm - hamm) - np.linalg.norm(head - nail) - 10 * gd - 1e-2 * np.linalg.norm(d.qvel)
            r += 2 * (hamm[2] > 0.04 and head[2] > 0.04) + 25 * (gd < 0.02) + 75 * (gd < 0.01)
            return float(r), achieved
        obj_pos, desired_pos, obj_orien, desired_orien = self._pen_state()
        gd, sim = np.linalg.norm(obj_pos - desired_pos), float(np.dot(obj_orien, desired_orien))
        achieved = bool(gd < 0.075 and sim > 0.95)
        if sparse:
            return (10.0 if achieved else -0.1), achieved
        r = -gd + sim + 10 * (gd < 0.075 and sim > 0.9) + 50 * (gd < 0.075 and sim > 0.95) - 5 * (obj_pos[2] < 0.075)
        return float(r), achieved

    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        """Actuator targets (nu,) of an action in [-1, 1]: ``mean + a * half_range``."""
        return self.act_mean + np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0) * self.act_rng

    def ctrl_to_action(self, ctrl: np.ndarray) -> np.ndarray:
        return np.clip((np.asarray(ctrl) - self.act_mean) / self.act_rng, -1.0, 1.0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        m, rng = self.model, self.np_random
        if self.config.task == "door":
            m.body_pos[self.door_body] = [rng.uniform(-0.3, -0.2), rng.uniform(0.25, 0.35), rng.uniform(0.252, 0.35)]
        elif self.config.task == "hammer":
            m.body_pos[self.board, 2] = rng.uniform(0.1, 0.25)
        else:
            m.body_quat[self.target_body] = _rotations().euler2quat(np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0]))
        mujoco.mj_resetData(m, self.data)
        self.data.qpos[:], self.data.qvel[:] = self.init_qpos, self.init_qvel
        mujoco.mj_forward(m, self.data)
        self._lengths()
        self.steps, self.achieved_steps = 0, 0
        return self._obs(), {"goal_achieved": False, "is_success": False}

    def step(self, action):
        self.data.ctrl[:] = self.action_to_ctrl(action)
        for _ in range(self.config.frame_skip):
            mujoco.mj_step(self.model, self.data)
        self.steps += 1
        reward, achieved = self._reward()
        self.achieved_steps += achieved
        info = {"goal_achieved": achieved, "is_success": self.achieved_steps > SUCCESS_STEPS[self.config.task]}
        return self._obs(), reward, False, self.steps >= self.config.max_steps, info
