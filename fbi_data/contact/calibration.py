"""Optional per-link force calibration against MuJoCo's own contact forces (``mj_contactForce``)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def link_sums(force: np.ndarray, kp_link: np.ndarray, num_links: int) -> np.ndarray:
    """Per-link sums ``(T, L)`` of keypoint values ``force (T, K)`` with ``kp_link (K,)`` in 0..L-1."""
    onehot = np.zeros((len(kp_link), num_links))
    onehot[np.arange(len(kp_link)), kp_link] = 1.0
    return np.asarray(force, dtype=np.float64) @ onehot


def calibrate_link_forces(
    force: np.ndarray, kp_link: np.ndarray, mujoco_link_force: np.ndarray, eps: float = 1e-9
) -> tuple[np.ndarray, np.ndarray]:
    """Rescale keypoint forces so that each link's sum equals MuJoCo's normal force on that link.

    Args:
        force: (T, K) N engine forces.
        kp_link: (K,) int link of each keypoint.
        mujoco_link_force: (T, L) N, e.g. from :func:`mujoco_link_forces`.
        eps: N; links whose engine sum is below it keep zero force (nothing to distribute).

    Returns:
        calibrated (T, K) N and scale (T, L) (0 where the engine sum is below ``eps``).
    """
    force = np.asarray(force, dtype=np.float64)
    kp_link = np.asarray(kp_link)
    target = np.asarray(mujoco_link_force, dtype=np.float64)
    if force.ndim != 2 or kp_link.shape != (force.shape[1],):
        raise ValueError(f"calibrate_link_forces: force must be (T, K) and kp_link (K,), got {force.shape}, {kp_link.shape}")
    if target.ndim != 2 or target.shape[0] != force.shape[0] or kp_link.max() >= target.shape[1]:
        raise ValueError(f"calibrate_link_forces: mujoco_link_force must be (T={force.shape[0]}, L > max(kp_link)), got {target.shape}")
    sums = link_sums(force, kp_link, target.shape[1])
    scale = np.divide(target, sums, out=np.zeros_like(target), where=sums > eps)
    return force * scale[:, kp_link], scale


def mujoco_link_forces(
    model,
    qpos: np.ndarray,
    body_link: Mapping[int, int],
    num_links: int,
    qvel: np.ndarray | None = None,
    ctrl: np.ndarray | None = None,
) -> np.ndarray:
    """MuJoCo's normal contact force (N) on each hand link, per recorded state.

    For each frame the state (``qpos (T, nq)``, ``qvel (T, nv)``, ``ctrl (T, nu)``; missing ones are
    zero) is set and ``mj_forward`` solves the contact forces; every contact between a body of
    ``body_link`` (MuJoCo body id -> link index) and a body outside it adds the normal component of
    ``mj_contactForce`` to that link. Contacts between two hand links are ignored.

    Returns: (T, L) N.
    """
    import mujoco

    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"mujoco_link_forces: qpos must be (T, nq={model.nq}), got {qpos.shape}")
    T = len(qpos)
    for name, arr, width in (("qvel", qvel, model.nv), ("ctrl", ctrl, model.nu)):
        if arr is not None and np.shape(arr) != (T, width):
            raise ValueError(f"mujoco_link_forces: {name} must be ({T}, {width}), got {np.shape(arr)}")
    link_of_body = np.full(model.nbody, -1, dtype=np.int64)
    for body, link in body_link.items():
        if not (0 <= link < num_links) or not (0 <= body < model.nbody):
            raise ValueError(f"mujoco_link_forces: body_link entry {body} -> {link} outside bodies 0..{model.nbody - 1} / links 0..{num_links - 1}")
        link_of_body[body] = link
    data = mujoco.MjData(model)
    out = np.zeros((T, num_links))
    wrench = np.zeros(6)
    for t in range(T):
        data.qpos[:] = qpos[t]
        data.qvel[:] = 0.0 if qvel is None else qvel[t]
        data.ctrl[:] = 0.0 if ctrl is None else ctrl[t]
        mujoco.mj_forward(model, data)
        for i in range(data.ncon):
            contact = data.contact[i]
            l1 = link_of_body[model.geom_bodyid[contact.geom1]]
            l2 = link_of_body[model.geom_bodyid[contact.geom2]]
            if (l1 >= 0) == (l2 >= 0):
                continue
            mujoco.mj_contactForce(model, data, i, wrench)
            out[t, max(l1, l2)] += wrench[0]
    return out
