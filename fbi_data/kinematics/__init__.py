"""Forward kinematics of hand links and contact keypoints, batched over frames."""

from fbi_data.kinematics.fk import HandKinematics, keypoints_world, matrix_to_pose_torch

__all__ = ["HandKinematics", "keypoints_world", "matrix_to_pose_torch"]
