"""Batched pytorch-kinematics FK equals MuJoCo's mj_kinematics."""

import mujoco
import numpy as np
import pytest
import torch

from fbi_data.hands import get_hand
from fbi_data.kinematics import HandKinematics, keypoints_world
from fbi_data.mjmodel.files import compile_model_xml, resolve_model_xml
from fbi_data.trajectory import read_trajectory
from fbi_data.transforms import pose_to_matrix, quat_from_axis_angle


@pytest.fixture(scope="module")
def replayed(rollout_file):
    path, _ = rollout_file
    header, eps = read_trajectory(path)
    hand = get_hand("shadow")
    xml, assets = resolve_model_xml(header.model_xml)
    kin = HandKinematics(xml, hand.root_body, hand.link_names, header.joint_names, assets)
    return header, eps[0], hand, kin


def test_link_poses_equal_mj_kinematics(replayed):
    header, ep, hand, kin = replayed
    L = kin.link_poses(ep.hand_qpos).numpy()
    m = compile_model_xml(header.model_xml)
    d = mujoco.MjData(m)
    for t in range(ep.num_frames):
        d.qpos[:] = ep.qpos[t]
        mujoco.mj_kinematics(m, d)
        for i, name in enumerate(hand.link_names):
            b = m.body(name).id
            np.testing.assert_allclose(L[t, i, :3, 3], d.xpos[b], atol=1e-6)
            np.testing.assert_allclose(L[t, i, :3, :3], d.xmat[b].reshape(3, 3), atol=1e-6)


def test_hand_root_moves_every_link_rigidly(replayed):
    _, ep, hand, kin = replayed
    root = np.concatenate([[0.2, -0.1, 0.5], quat_from_axis_angle([0, 1, 0], 0.7)])
    moved = kin.link_poses(ep.hand_qpos[:3], np.tile(root, (3, 1))).numpy()
    default = kin.link_poses(ep.hand_qpos[:3]).numpy()
    delta = pose_to_matrix(root) @ np.linalg.inv(pose_to_matrix(kin.default_root_pose))
    np.testing.assert_allclose(moved, delta @ default, atol=1e-9)


def test_keypoints_follow_their_links(replayed):
    _, ep, _, kin = replayed
    L = kin.link_poses(ep.hand_qpos[:4])
    kp_link = np.array([0, 5, 5])
    pos = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.02], [0.0, -0.01, 0.0]])
    nrm = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    kp, n = keypoints_world(L, kp_link, pos, nrm)
    assert kp.shape == (4, 3, 3)
    np.testing.assert_allclose(kp[:, 0].numpy(), L[:, 0, :3, 3].numpy(), atol=1e-12)
    np.testing.assert_allclose(torch.linalg.norm(n, dim=-1).numpy(), 1.0, atol=1e-12)
    expect = (L[:, 5, :3, :3] @ torch.tensor(pos[1], dtype=L.dtype)) + L[:, 5, :3, 3]
    np.testing.assert_allclose(kp[:, 1].numpy(), expect.numpy(), atol=1e-12)


def test_unknown_joint_names_are_rejected():
    hand = get_hand("shadow")
    names = list(hand.joint_names)
    names[3] = "robot0:NOPE"
    with pytest.raises(ValueError, match="NOPE|lacks joints"):
        HandKinematics(hand.mjcf, hand.root_body, hand.link_names, names)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_device_link_poses_are_the_host_formula(device):
    """``matrix_to_pose_torch`` (a CUDA replay's link poses) against ``transforms.matrix_to_pose``: random
    rotations and the half turns, where each of Shepperd's four formulas is the one chosen."""
    from fbi_data.kinematics import matrix_to_pose_torch
    from fbi_data.transforms import matrix_to_pose, quat_to_matrix

    rng = np.random.default_rng(0)
    q = rng.normal(size=(500, 4))
    half_turns = quat_from_axis_angle(np.eye(3), np.full(3, np.pi))  # trace -1: the x, y and z formulas
    q = np.concatenate([q / np.linalg.norm(q, axis=1, keepdims=True), half_turns, [[1.0, 0, 0, 0]]])
    m = np.zeros((len(q), 4, 4))
    m[:, :3, :3], m[:, :3, 3], m[:, 3, 3] = quat_to_matrix(q), rng.normal(size=(len(q), 3)), 1.0
    m = m.reshape(-1, 2, 4, 4) if len(m) % 2 == 0 else m[:-1].reshape(-1, 2, 4, 4)  # a (T, L) batch
    want = matrix_to_pose(m)
    got = matrix_to_pose_torch(torch.tensor(m, device=device)).cpu().numpy()
    assert got.shape == want.shape == m.shape[:2] + (7,)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    assert np.all(got[..., 3] >= 0)
