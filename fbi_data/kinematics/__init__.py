"""Forward kinematics of hand links and contact keypoints, batched over frames."""

from fbi_data.kinematics.fk import HandKinematics, keypoints_world

__all__ = ["HandKinematics", "keypoints_world"]
