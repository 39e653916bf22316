"""Kinematics of a MANO-format hand for replay: its own forward function (shape, pose blend, LBS).

The "links" of a MANO hand are its 16 joints; a link's pose is the joint's rigid transform from
the forward function, and its geometry the part of the mesh skinned mostly to it (see
``fbi_data.hands.mano.ManoHand``). Keypoints are evaluated exactly on the skinned mesh from their
face id and barycentric coordinates; the rigid parts serve the cameras.
"""

from __future__ import annotations

import numpy as np
import torch

from fbi_data.transforms import pose_to_matrix


class ManoKinematics:
    """FK of a MANO hand (``fbi_data.hands.mano.ManoHand``: its ``joint_names``, ``betas``,
    ``joint_transforms`` and ``keypoints``); ``hand_qpos (T, 48)`` in the trajectory's ``joint_names`` order
    (axis-angle, rad), ``hand_root (T, 7)`` the world pose of the MANO model frame (default identity)."""

    def __init__(self, hand, joint_names: list[str], device: str = "cpu", dtype: torch.dtype = torch.float64):
        missing = [j for j in hand.joint_names if j not in joint_names]
        if missing:
            raise ValueError(f"hand_qpos lacks MANO pose columns: {', '.join(missing[:6])}")
        self.hand = hand
        self.device = torch.device(device)
        self.dtype = dtype
        self._cols = torch.tensor([joint_names.index(j) for j in hand.joint_names], device=self.device)
        self.default_root_pose = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        self.link_names = hand.link_names

    def _pose(self, hand_qpos) -> torch.Tensor:
        q = torch.as_tensor(np.asarray(hand_qpos), dtype=self.dtype, device=self.device)[:, self._cols]
        return q.reshape(-1, 16, 3)

    def _root(self, n: int, hand_root) -> torch.Tensor:
        root = hand_root if hand_root is not None else np.broadcast_to(self.default_root_pose, (n, 7))
        return torch.as_tensor(pose_to_matrix(np.asarray(root)), dtype=self.dtype, device=self.device)

    def link_poses(self, hand_qpos, hand_root=None) -> torch.Tensor:
        """World transforms of the 16 joint frames, ``(T, 16, 4, 4)``."""
        pose = self._pose(hand_qpos)
        betas = torch.as_tensor(self.hand.betas, dtype=self.dtype, device=self.device)
        G = self.hand.joint_transforms(pose, betas)
        return self._root(len(pose), hand_root)[:, None] @ G

    def keypoints(self, layout, hand_qpos, hand_root=None, link_world=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Keypoints ``(T, K, 3)`` m and unit normals on the skinned mesh, world frame (the mesh
        deforms: the joint frames ``link_world`` do not place them)."""
        pose = self._pose(hand_qpos)
        kp, n = self.hand.keypoints(layout, pose)
        root = self._root(len(pose), hand_root).to(kp.dtype)
        kp = torch.einsum("tij,tkj->tki", root[:, :3, :3], kp.to(root.device)) + root[:, None, :3, 3]
        n = torch.einsum("tij,tkj->tki", root[:, :3, :3], n.to(root.device))
        return kp, n
