"""Rigid transforms in the toolkit's one convention (see docs/conventions.md).

A pose is a ``(..., 7)`` array ``[x, y, z, qw, qx, qy, qz]``: position in metres,
then a unit quaternion in (w, x, y, z) order, mapping body-frame points into the
parent (usually world) frame: ``p_world = R(q) @ p_body + t``.
"""

from __future__ import annotations

import numpy as np


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) ``(..., 4)`` w-x-y-z; raises on a zero quaternion."""
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("zero quaternion cannot be normalised")
    return q / n


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of w-x-y-z quaternions ``(..., 4)``."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse of a unit quaternion), w-x-y-z."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from w-x-y-z quaternions ``(..., 4)``."""
    w, x, y, z = np.moveaxis(quat_normalize(np.asarray(q, dtype=np.float64)), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """w-x-y-z quaternions ``(..., 4)`` with w >= 0 from rotation matrices ``(..., 3, 3)``.

    Shepperd's method: of the four formulas, each frame uses the one whose divisor is largest
    (trace > 0 first, else the largest diagonal element), so none divides by a small number."""
    m = np.asarray(m, dtype=np.float64)
    r = m.reshape(-1, 3, 3)
    r00, r01, r02 = r[:, 0, 0], r[:, 0, 1], r[:, 0, 2]
    r10, r11, r12 = r[:, 1, 0], r[:, 1, 1], r[:, 1, 2]
    r20, r21, r22 = r[:, 2, 0], r[:, 2, 1], r[:, 2, 2]
    trace = r00 + r11 + r22
    use_w = trace > 0
    use_x = ~use_w & (r00 > r11) & (r00 > r22)
    use_y = ~use_w & ~use_x & (r11 > r22)
    with np.errstate(invalid="ignore", divide="ignore"):  # the formulas not chosen may be NaN
        sw = np.sqrt(trace + 1.0) * 2
        sx = np.sqrt(1.0 + r00 - r11 - r22) * 2
        sy = np.sqrt(1.0 + r11 - r00 - r22) * 2
        sz = np.sqrt(1.0 + r22 - r00 - r11) * 2
        candidates = [
            np.stack([0.25 * sw, (r21 - r12) / sw, (r02 - r20) / sw, (r10 - r01) / sw], -1),
            np.stack([(r21 - r12) / sx, 0.25 * sx, (r01 + r10) / sx, (r02 + r20) / sx], -1),
            np.stack([(r02 - r20) / sy, (r01 + r10) / sy, 0.25 * sy, (r12 + r21) / sy], -1),
            np.stack([(r10 - r01) / sz, (r02 + r20) / sz, (r12 + r21) / sz, 0.25 * sz], -1),
        ]
    out = np.select([use_w[:, None], use_x[:, None], use_y[:, None]], candidates[:3], candidates[3])
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    return quat_normalize(out).reshape(m.shape[:-2] + (4,))


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """w-x-y-z quaternion rotating by ``angle`` rad about ``axis`` (normalised here)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def quat_angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) from ``a`` to ``b``: ``2 acos(|<a, b>|)``."""
    dot = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, -1.0, 1.0))


def pose_to_xyzw(pose: np.ndarray) -> np.ndarray:
    """Poses ``(..., 7)`` reordered as Warp's transforms store them: x, y, z, qx, qy, qz, qw
    (quaternion normalised), float32."""
    pose = np.asarray(pose, dtype=np.float64)
    q = quat_normalize(pose[..., 3:7])
    return np.ascontiguousarray(np.concatenate([pose[..., :3], q[..., 1:4], q[..., 0:1]], axis=-1), dtype=np.float32)


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """Homogeneous transforms ``(..., 4, 4)`` from poses ``(..., 7)``."""
    pose = np.asarray(pose, dtype=np.float64)
    out = np.zeros(pose.shape[:-1] + (4, 4))
    out[..., :3, :3] = quat_to_matrix(pose[..., 3:7])
    out[..., :3, 3] = pose[..., :3]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose(m: np.ndarray) -> np.ndarray:
    """Poses ``(..., 7)`` from homogeneous transforms ``(..., 4, 4)``."""
    m = np.asarray(m, dtype=np.float64)
    return np.concatenate([m[..., :3, 3], matrix_to_quat(m[..., :3, :3])], axis=-1)


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply poses ``(..., 7)`` to points ``(..., N, 3)`` (body frame -> parent frame)."""
    rot = quat_to_matrix(np.asarray(pose)[..., 3:7])
    return np.einsum("...ij,...nj->...ni", rot, points) + np.asarray(pose)[..., None, :3]


def rotate_vectors(pose: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate direction vectors ``(..., N, 3)`` by the rotation part of poses ``(..., 7)``."""
    rot = quat_to_matrix(np.asarray(pose)[..., 3:7])
    return np.einsum("...ij,...nj->...ni", rot, vectors)
