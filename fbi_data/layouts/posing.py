"""Link world poses of a hand in a given joint configuration (for render and editor).

Rigid hands use MuJoCo ``mj_kinematics`` on ``HandModel.model``; the MANO hand poses its
joint frames itself (``ManoHand.link_transforms``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from fbi_data.transforms import pose_to_matrix


def joint_table(hand) -> tuple[list[str], np.ndarray]:
    """Joint names and (J, 2) limits of a hand (MuJoCo hand or MANO)."""
    return list(hand.joint_names), np.asarray(hand.joint_limits, dtype=np.float64)


def readable_pose(hand, curl: float = 0.25) -> np.ndarray:
    """A joint vector with every flexion joint a fraction ``curl`` into its range (open, slightly curled).

    Joints whose range straddles zero (abduction, wrist) stay at zero.
    """
    if hasattr(hand, "readable_pose"):
        return hand.readable_pose(curl)
    _, lim = joint_table(hand)
    q = np.zeros(len(lim))
    for i, (lo, hi) in enumerate(lim):
        if not (np.isfinite(lo) and np.isfinite(hi)) or max(abs(lo), abs(hi)) < 1.2 * min(abs(lo), abs(hi)):
            continue  # symmetric range: abduction / rotation, keep neutral
        q[i] = np.clip(curl * (hi if abs(hi) > abs(lo) else lo), lo, hi)
    return q


def link_transforms(hand, q: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """(4, 4) world transform of every link for joint vector ``q`` (hand joint order)."""
    if hasattr(hand, "link_transforms"):
        return hand.link_transforms(q)
    m = hand.model
    d = mujoco.MjData(m)
    if q is not None:
        for name, val in zip(hand.joint_names, q):
            d.qpos[m.jnt_qposadr[m.joint(name).id]] = val
    mujoco.mj_kinematics(m, d)
    return {name: pose_to_matrix(np.concatenate([d.xpos[m.body(name).id], d.xquat[m.body(name).id]])) for name in hand.link_names}


def keypoints_world(layout, transforms: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """kp_world (K, 3) m and normals_world (K, 3) from link transforms."""
    T = np.stack([transforms[n] for n in layout.link_names])[layout.kp_link]  # (K, 4, 4)
    pos = np.einsum("kij,kj->ki", T[:, :3, :3], layout.kp_pos_link) + T[:, :3, 3]
    nrm = np.einsum("kij,kj->ki", T[:, :3, :3], layout.kp_normal_link)
    return pos, nrm
