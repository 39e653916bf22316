"""Scripted trajectory generator: physically simulated hand-object episodes in MuJoCo.

The policy is smooth and exploratory: each actuator follows a sum of low-frequency
sinusoids (random phases and frequencies per episode) around a cupped base pose,
within its control range, so fingers press, roll and slide the object resting on
the palm. Deterministic for a seed.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import mujoco
import numpy as np
from tqdm import tqdm

from fbi_data.hands import get_hand
from fbi_data.objects import get_object
from fbi_data.output import atomic_output, check_output_file
from fbi_data.sim.config import RolloutConfig
from fbi_data.sim.scene import OBJECT_BODY, Scene, SceneConfig, build_scene
from fbi_data.trajectory import Episode, TrajectoryHeader, TrajectoryWriter
from fbi_data.transforms import quat_from_axis_angle, quat_mul


class ScriptedPolicy:
    """Sum-of-sinusoids actuator targets around a base pose; ``__call__(t) -> ctrl (nu,)``."""

    def __init__(self, ctrl_range: np.ndarray, cfg: RolloutConfig, rng: np.random.Generator, wrist: np.ndarray):
        lo, hi = ctrl_range[:, 0], ctrl_range[:, 1]
        self.lo, self.hi = lo, hi
        span = hi - lo
        self.base = lo + cfg.base_flex * span
        self.base[wrist] = np.clip(0.0, lo[wrist], hi[wrist])  # keep the palm level
        amp = cfg.amplitude * span * rng.uniform(0.5, 1.0, size=len(lo))
        amp[wrist] *= 0.15
        k = 3  # sinusoids per actuator
        self.amp = amp[:, None] * rng.dirichlet(np.ones(k), size=len(lo))
        self.freq = rng.uniform(*cfg.freq_range, size=(len(lo), k))
        self.phase = rng.uniform(0, 2 * np.pi, size=(len(lo), k))

    def __call__(self, t: float) -> np.ndarray:
        wave = np.sum(self.amp * np.sin(2 * np.pi * self.freq * t + self.phase), axis=1)
        return np.clip(self.base + wave, self.lo, self.hi)


def make_scene(cfg: RolloutConfig) -> Scene:
    hand = get_hand(cfg.hand)
    obj = get_object(cfg.object, scale=cfg.object_scale)
    return build_scene(hand, obj, SceneConfig(timestep=cfg.timestep, table=cfg.table, palm_normal=cfg.palm_normal))


def wrist_actuators(scene: Scene) -> np.ndarray:
    """(nu,) bool, actuators whose joint moves the palm itself (a wrist): they stay near neutral so
    the palm keeps holding the object up. Found from the tree: the joint's body is the palm link or
    one of its ancestors."""
    from fbi_data.hands.geometry import palm_link

    m = scene.model
    palm = m.body(palm_link(scene.hand)).id
    above = set()
    b = palm
    while b > 0:
        above.add(b)
        b = int(m.body_parentid[b])
    out = np.zeros(m.nu, dtype=bool)
    for i in range(m.nu):
        if m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT:
            out[i] = int(m.jnt_bodyid[m.actuator_trnid[i, 0]]) in above
    return out


def hand_object_contacts(model: mujoco.MjModel, data: mujoco.MjData, object_body: int) -> set[int]:
    """Bodies (ids) of the hand in contact with the object in the current MuJoCo contact list."""
    touching = set()
    for c in data.contact[: data.ncon]:
        b1, b2 = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
        if b1 == object_body and b2 != 0:
            touching.add(int(b2))
        elif b2 == object_body and b1 != 0:
            touching.add(int(b1))
    return touching


def simulate_episode(scene: Scene, cfg: RolloutConfig, rng: np.random.Generator, name: str) -> tuple[Episode, dict]:
    """One episode of T = cfg.steps frames; returns it with contact statistics."""
    m = scene.model
    d = mujoco.MjData(m)
    wrist = wrist_actuators(scene)
    policy = ScriptedPolicy(m.actuator_ctrlrange.copy(), cfg, rng, wrist)
    oq = scene.object_qpos_adr
    yaw = rng.uniform(-np.pi, np.pi)
    d.qpos[oq + 3 : oq + 7] = quat_from_axis_angle([0, 0, 1], yaw)
    d.ctrl[:] = policy(0.0)
    for _ in range(int(round(cfg.settle_s / cfg.timestep))):
        mujoco.mj_step(m, d)
    goal_q = quat_mul(quat_from_axis_angle([0, 0, 1], rng.uniform(-np.pi / 2, np.pi / 2)), d.qpos[oq + 3 : oq + 7])
    goal = np.concatenate([d.qpos[oq : oq + 3], goal_q])
    T = cfg.steps
    rec = {k: [] for k in ("qpos", "qvel", "ctrl")}
    obj_body = m.body(OBJECT_BODY).id
    contact_frames, touched = 0, set()
    for t in range(T):
        ctrl = policy(t / cfg.control_hz)
        rec["qpos"].append(d.qpos.copy())
        rec["qvel"].append(d.qvel.copy())
        rec["ctrl"].append(ctrl.copy())
        mujoco.mj_forward(m, d)
        bodies = hand_object_contacts(m, d, obj_body)
        contact_frames += bool(bodies)
        touched |= bodies
        d.ctrl[:] = ctrl
        for _ in range(cfg.substeps):
            mujoco.mj_step(m, d)
    qpos = np.asarray(rec["qpos"])
    obj_pose = qpos[:, oq : oq + 7]
    start = obj_pose[0, :3]
    travel = float(np.sum(np.linalg.norm(np.diff(obj_pose[:, :3], axis=0), axis=1)))
    dropped = bool(obj_pose[-1, 2] < start[2] - 0.03)
    ep = Episode(
        name=name,
        object=cfg.object,
        object_scale=cfg.object_scale,
        success=not dropped,
        hand_qpos=qpos[:, scene.hand_qpos_adr],
        object_pose=obj_pose,
        actions=np.asarray(rec["ctrl"]),
        goal_pose=goal,
        qpos=qpos,
        qvel=np.asarray(rec["qvel"]),
        ctrl=np.asarray(rec["ctrl"]),
    )
    stats = {
        "contact_fraction": contact_frames / T,
        "object_travel_m": travel,
        "links_touched": sorted(m.body(b).name for b in touched),
        "dropped": dropped,
    }
    return ep, stats


def _hand_record(hand: str, out_path) -> str:
    """The trajectory's ``hand``: a registry name as it is; a model file relative to the output file's
    folder, where validation and replay look for it (the command may run elsewhere)."""
    from fbi_data.hands import list_hands

    if hand in list_hands() or not Path(hand).is_file():
        return hand
    return os.path.relpath(Path(hand).resolve(), Path(out_path).resolve().parent)


def rollout(cfg: RolloutConfig, out_path, progress: bool = True, overwrite: bool = False) -> dict:
    """Simulate ``cfg.episodes`` episodes into an ``fbi-rl`` file; returns a summary dict.

    An existing ``out_path`` is refused unless ``overwrite``; the file appears under its name only
    when complete (a killed rollout leaves none)."""
    check_output_file(out_path, overwrite)
    scene = make_scene(cfg)
    header = TrajectoryHeader(
        hand=_hand_record(cfg.hand, out_path), control_hz=cfg.control_hz, joint_names=list(scene.hand.joint_names),
        model_xml=scene.xml,
    )
    rng = np.random.default_rng(cfg.seed)
    stats = []
    with atomic_output(out_path, overwrite) as tmp, TrajectoryWriter(tmp, header) as w:
        for i in tqdm(range(cfg.episodes), desc="rollout", unit="ep", disable=not progress):
            ep, st = simulate_episode(scene, cfg, rng, f"episode_{i:05d}")
            ep.extra_attrs["generator"] = "fbi-data rollout"
            w.write_episode(ep)
            stats.append(st)
    return {
        "file": str(out_path),
        "episodes": cfg.episodes,
        "frames": cfg.episodes * cfg.steps,
        "contact_fraction": float(np.mean([s["contact_fraction"] for s in stats])),
        "object_travel_m": float(np.mean([s["object_travel_m"] for s in stats])),
        "dropped": int(sum(s["dropped"] for s in stats)),
        "links_touched": sorted(set().union(*[s["links_touched"] for s in stats])),
        "config": asdict(cfg),
    }
