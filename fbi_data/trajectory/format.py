"""Schema of the ``fbi-rl`` HDF5 trajectory format, version 1.

Root attributes describe the hand and the rate; one group per episode lives
under ``/data/``. Field shapes use T = frames, J = len(joint_names).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMAT_NAME = "fbi-rl"
FORMAT_VERSION = 1

#: Required per-episode datasets and their trailing shape (None = any width).
REQUIRED_FIELDS: dict[str, tuple[int | str, ...]] = {
    "hand_qpos": ("T", "J"),
    "object_pose": ("T", 7),
}
#: Optional per-episode datasets and their expected shapes.
OPTIONAL_FIELDS: dict[str, tuple[int | str, ...]] = {
    "hand_root": ("T", 7),
    "actions": ("T", "A"),
    "goal_pose": ("T?", 7),  # (7,) or (T, 7)
    "qpos": ("T", "nq"),
    "qvel": ("T", "nv"),
    "ctrl": ("T", "nu"),
    "rewards": ("T",),
    "success": ("T",),
}
#: Fields that hold poses: their quaternion part (columns 3:7) must be unit norm.
POSE_FIELDS = ("object_pose", "hand_root", "goal_pose")
#: Tolerance on | |q| - 1 | for quaternions in pose fields.
QUAT_NORM_TOL = 1e-3
#: The largest magnitude a field's columns may hold and still be a hand on a table: field -> (columns,
#: bound, unit). Beyond it a file is corrupt or hostile (1e30 m would reach the store as point flow).
PLAUSIBLE_BOUNDS: dict[str, tuple[slice, float, str]] = {
    "hand_qpos": (slice(None), 4 * np.pi, "rad (m for a slide joint)"),  # a hinge turned twice around
    "object_pose": (slice(0, 3), 100.0, "m"),
    "hand_root": (slice(0, 3), 100.0, "m"),
    "goal_pose": (slice(0, 3), 100.0, "m"),
    "qpos": (slice(None), 100.0, "m or rad"),
    "qvel": (slice(None), 1e4, "m/s or rad/s"),
}
#: Frames an episode may have (9 h at 30 Hz): a file declaring more is refused before it is read.
MAX_EPISODE_FRAMES = 1_000_000


@dataclass
class TrajectoryHeader:
    """Root attributes of an ``fbi-rl`` file.

    hand: registry name (``shadow``, ``allegro``, ``mano``) or a path to an MJCF file.
    control_hz: frame rate of every episode (Hz).
    joint_names: the J columns of ``hand_qpos``.
    model_xml: the full MJCF the episodes were simulated in, if known; when
        present, all poses are in that model's world frame.
    """

    hand: str
    control_hz: float
    joint_names: list[str]
    model_xml: str | None = None
    format: str = FORMAT_NAME
    format_version: int = FORMAT_VERSION


@dataclass
class Episode:
    """One episode: T frames at ``control_hz``.

    hand_qpos: (T, J) rad (hinge) or m (slide), columns in ``joint_names`` order.
    object_pose: (T, 7) world pose of the object, m and w-x-y-z quaternion.
    hand_root: (T, 7) world pose of the hand's root body, or None (model default).
    actions: (T, A) policy actions as recorded, or None.
    goal_pose: (7,) or (T, 7) goal pose of the object, or None.
    qpos/qvel/ctrl: (T, nq)/(T, nv)/(T, nu) full MuJoCo state of ``model_xml``.
    rewards: (T,) float; step_success: (T,) bool (dataset ``success``).
    """

    name: str
    object: str
    hand_qpos: np.ndarray
    object_pose: np.ndarray
    object_scale: float = 1.0
    success: bool | None = None
    hand_root: np.ndarray | None = None
    actions: np.ndarray | None = None
    goal_pose: np.ndarray | None = None
    qpos: np.ndarray | None = None
    qvel: np.ndarray | None = None
    ctrl: np.ndarray | None = None
    rewards: np.ndarray | None = None
    step_success: np.ndarray | None = None
    extra_attrs: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.hand_qpos.shape[0])

    def goal_pose_per_frame(self) -> np.ndarray | None:
        """Goal pose as (T, 7), broadcasting a single (7,) goal."""
        if self.goal_pose is None:
            return None
        g = np.asarray(self.goal_pose)
        return np.broadcast_to(g, (self.num_frames, 7)).copy() if g.ndim == 1 else g


#: Episode attribute -> dataset name, for the optional arrays.
ARRAY_FIELDS = {
    "hand_root": "hand_root",
    "actions": "actions",
    "goal_pose": "goal_pose",
    "qpos": "qpos",
    "qvel": "qvel",
    "ctrl": "ctrl",
    "rewards": "rewards",
    "step_success": "success",
}
