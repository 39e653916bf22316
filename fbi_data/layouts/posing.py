"""Keypoints of a layout placed by a hand's link poses (for render, editor and inspect).

Poses come from the hand itself (``Hand.link_transforms``, ``Hand.readable_pose``).
"""

from __future__ import annotations

import numpy as np


def joint_table(hand) -> tuple[list[str], np.ndarray]:
    """Joint names and (J, 2) limits of a hand (MuJoCo hand or MANO)."""
    return list(hand.joint_names), np.asarray(hand.joint_limits, dtype=np.float64)


def keypoints_world(layout, transforms: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """kp_world (K, 3) m and normals_world (K, 3) from link transforms."""
    T = np.stack([transforms[n] for n in layout.link_names])[layout.kp_link]  # (K, 4, 4)
    pos = np.einsum("kij,kj->ki", T[:, :3, :3], layout.kp_pos_link) + T[:, :3, 3]
    nrm = np.einsum("kij,kj->ki", T[:, :3, :3], layout.kp_normal_link)
    return pos, nrm
