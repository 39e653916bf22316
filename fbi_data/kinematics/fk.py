"""Batched forward kinematics with pytorch-kinematics, built from the hand's MJCF.

The chain is built from the hand's root body (pytorch-kinematics does not take free
joints), so link poses come out relative to the root; the root's world pose comes
from ``hand_root`` when the trajectory gives it, else from the model (the root is
fixed to the world in every registry hand and in ``model_xml`` scenes).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytorch_kinematics.mjcf as pk_mjcf
import torch

from fbi_data.transforms import pose_to_matrix

# pytorch-kinematics keys its joint-type table by mujoco enum members, which do not
# compare equal to the numpy ints MjModel returns on current mujoco (NOTES §7).
pk_mjcf.JOINT_TYPE_MAP = {
    int(mujoco.mjtJoint.mjJNT_HINGE): "revolute",
    int(mujoco.mjtJoint.mjJNT_SLIDE): "prismatic",
}


class HandKinematics:
    """Forward kinematics of a hand's links.

    xml/assets: MJCF holding the hand (a registry hand's own MJCF or a ``model_xml``
    scene); root_body: the hand's root; link_names: bodies whose poses are returned;
    joint_names: the columns of ``hand_qpos`` the caller will pass.
    """

    def __init__(
        self,
        xml: str,
        root_body: str,
        link_names: list[str],
        joint_names: list[str],
        assets: dict[str, bytes] | None = None,
        device: str = "cpu",
        dtype: torch.dtype = torch.float64,
    ):
        self.device = torch.device(device)
        self.dtype = dtype
        model = mujoco.MjModel.from_xml_string(xml, assets=assets or None)
        for name in [root_body, *link_names]:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) < 0:
                raise ValueError(f"hand model has no body {name!r}")
        self.chain = pk_mjcf.build_chain_from_mjcf(xml, body=root_body, assets=assets or None).to(
            dtype=dtype, device=self.device
        )
        chain_joints = self.chain.get_joint_parameter_names()
        missing = [j for j in chain_joints if j not in joint_names]
        if missing:
            raise ValueError(f"hand_qpos lacks joints of the kinematic chain: {', '.join(missing)}")
        unknown = [j for j in joint_names if j not in chain_joints]
        if unknown:
            raise ValueError(f"joint names not in the hand below {root_body!r}: {', '.join(unknown)}")
        # column of hand_qpos for each chain joint
        self._qpos_cols = torch.tensor([joint_names.index(j) for j in chain_joints], device=self.device)
        self.root_body = root_body
        self.link_names = list(link_names)
        # the chain starts at the root, whose frame pytorch-kinematics makes fixed (a joint of the root body
        # itself is not in the chain): its pose in the chain's base is constant, inverted once rather than
        # solved against every frame's links. An exact inverse, not the transpose: a quaternion written with
        # few digits in the MJCF makes that rotation orthonormal to 1e-7 only
        zeros = torch.zeros(1, len(chain_joints), dtype=dtype, device=self.device)
        base_root = self.chain.forward_kinematics(zeros)[root_body].get_matrix()[0]  # (4, 4) root in chain base
        self._root_from_base = torch.linalg.inv(base_root)
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        rid = model.body(root_body).id
        self.default_root_pose = np.concatenate([data.xpos[rid], data.xquat[rid]])

    def link_poses(self, hand_qpos: np.ndarray | torch.Tensor, hand_root: np.ndarray | None = None) -> torch.Tensor:
        """World transforms of the links, ``(T, L, 4, 4)``, m.

        hand_qpos: (T, J) in the caller's ``joint_names`` order; hand_root: (T, 7) world
        pose of the root body, or None for the model's placement.
        """
        q = torch.as_tensor(np.asarray(hand_qpos), dtype=self.dtype, device=self.device)
        q = q[:, self._qpos_cols]
        fk = self.chain.forward_kinematics(q)
        links = torch.stack([fk[n].get_matrix() for n in self.link_names], dim=1)  # (T, L, 4, 4) in chain base
        root = hand_root if hand_root is not None else np.broadcast_to(self.default_root_pose, (q.shape[0], 7))
        root_w = torch.as_tensor(pose_to_matrix(np.asarray(root)), dtype=self.dtype, device=self.device)
        return (root_w @ self._root_from_base)[:, None] @ links


    def keypoints(self, layout, hand_qpos, hand_root: np.ndarray | None = None,
                  link_world: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """kp_world (T, K, 3) m and unit normals of ``layout`` (its links must be among ``link_names``)."""
        link_world = self.link_poses(hand_qpos, hand_root) if link_world is None else link_world
        index = {n: i for i, n in enumerate(self.link_names)}
        kp_link = np.array([index[layout.link_names[i]] for i in layout.kp_link])
        return keypoints_world(link_world, kp_link, layout.kp_pos_link, layout.kp_normal_link)


def keypoints_world(
    link_world: torch.Tensor, kp_link: np.ndarray, kp_pos_link: np.ndarray, kp_normal_link: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints and their outward normals in the world frame.

    link_world: (T, L, 4, 4) link transforms; kp_link: (K,) link index of each keypoint;
    kp_pos_link / kp_normal_link: (K, 3) in the link frame. Returns (T, K, 3) m and (T, K, 3) unit.
    """
    idx = torch.as_tensor(np.asarray(kp_link), device=link_world.device, dtype=torch.long)
    T = link_world[:, idx]  # (T, K, 4, 4)
    p = torch.as_tensor(np.asarray(kp_pos_link), dtype=link_world.dtype, device=link_world.device)
    n = torch.as_tensor(np.asarray(kp_normal_link), dtype=link_world.dtype, device=link_world.device)
    kp = torch.einsum("tkij,kj->tki", T[..., :3, :3], p) + T[..., :3, 3]
    nrm = torch.einsum("tkij,kj->tki", T[..., :3, :3], n)
    return kp, nrm


def matrix_to_pose_torch(m: torch.Tensor) -> torch.Tensor:
    """Poses ``(..., 7)`` ``[x, y, z, qw, qx, qy, qz]`` (w >= 0) from transforms ``(..., 4, 4)`` on their own
    device: :func:`fbi_data.transforms.matrix_to_pose`'s formulas (Shepperd's method) in torch, so that a
    CUDA replay's link poses are made where FK made the matrices (on the host they took 10 to 19 ms of a
    1,024-frame batch). Equal to the host function to the last bit or two (the norm's summation order)."""
    r = m[..., :3, :3].reshape(-1, 3, 3)
    r00, r01, r02 = r[:, 0, 0], r[:, 0, 1], r[:, 0, 2]
    r10, r11, r12 = r[:, 1, 0], r[:, 1, 1], r[:, 1, 2]
    r20, r21, r22 = r[:, 2, 0], r[:, 2, 1], r[:, 2, 2]
    trace = r00 + r11 + r22
    use_w = trace > 0
    use_x = ~use_w & (r00 > r11) & (r00 > r22)
    use_y = ~use_w & ~use_x & (r11 > r22)
    # each frame's formula divides by its largest term; the others may be NaN and are not chosen
    sw, sx = torch.sqrt(trace + 1.0) * 2, torch.sqrt(1.0 + r00 - r11 - r22) * 2
    sy, sz = torch.sqrt(1.0 + r11 - r00 - r22) * 2, torch.sqrt(1.0 + r22 - r00 - r11) * 2
    qw = torch.stack([0.25 * sw, (r21 - r12) / sw, (r02 - r20) / sw, (r10 - r01) / sw], -1)
    qx = torch.stack([(r21 - r12) / sx, 0.25 * sx, (r01 + r10) / sx, (r02 + r20) / sx], -1)
    qy = torch.stack([(r02 - r20) / sy, (r01 + r10) / sy, 0.25 * sy, (r12 + r21) / sy], -1)
    qz = torch.stack([(r10 - r01) / sz, (r02 + r20) / sz, (r12 + r21) / sz, 0.25 * sz], -1)
    q = torch.where(use_w[:, None], qw, torch.where(use_x[:, None], qx, torch.where(use_y[:, None], qy, qz)))
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.cat([m[..., :3, 3], q.reshape(m.shape[:-2] + (4,))], dim=-1)
