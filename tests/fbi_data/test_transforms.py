"""The conventions of docs/conventions.md: w-x-y-z quaternions, poses map body -> parent."""

import mujoco
import numpy as np
import pytest

from fbi_data import transforms as tf


def _random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quaternion_order_matches_mujoco():
    """MuJoCo uses w-x-y-z; our matrices must equal mju_quat2Mat for the same 4 numbers."""
    for q in _random_quats(20):
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, q)
        np.testing.assert_allclose(tf.quat_to_matrix(q), m.reshape(3, 3), atol=1e-12)


def test_quat_mul_matches_mujoco_and_matrix_product():
    a, b = _random_quats(10, 1), _random_quats(10, 2)
    for qa, qb in zip(a, b):
        res = np.zeros(4)
        mujoco.mju_mulQuat(res, qa, qb)
        np.testing.assert_allclose(tf.quat_mul(qa, qb), res, atol=1e-12)
    np.testing.assert_allclose(
        tf.quat_to_matrix(tf.quat_mul(a, b)), tf.quat_to_matrix(a) @ tf.quat_to_matrix(b), atol=1e-12
    )


def test_matrix_quat_round_trip_with_positive_w():
    q = _random_quats(50, 3)
    back = tf.matrix_to_quat(tf.quat_to_matrix(q))
    assert np.all(back[:, 0] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-10)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]])
def test_matrix_to_quat_at_half_turns(axis):
    """Half turns have trace -1: each diagonal branch of Shepperd's method, and its sign, is exercised."""
    q = tf.quat_from_axis_angle(axis, np.pi)
    back = tf.matrix_to_quat(tf.quat_to_matrix(q)[None])[0]
    np.testing.assert_allclose(tf.quat_to_matrix(back), tf.quat_to_matrix(q), atol=1e-12)
    assert abs(abs(back @ q) - 1.0) < 1e-12


def test_axis_angle_is_right_handed_and_in_radians():
    q = tf.quat_from_axis_angle([0, 0, 1], np.pi / 2)
    # +90 deg about z maps x to y
    np.testing.assert_allclose(tf.quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert tf.quat_angle_between(q, [1, 0, 0, 0]) == pytest.approx(np.pi / 2)


def test_pose_maps_body_points_into_parent_frame():
    pose = np.concatenate([[0.1, -0.2, 0.3], tf.quat_from_axis_angle([1, 0, 0], np.pi / 2)])
    p = tf.transform_points(pose, np.array([[0.0, 1.0, 0.0]]))
    np.testing.assert_allclose(p, [[0.1, -0.2, 1.3]], atol=1e-12)
    np.testing.assert_allclose(tf.matrix_to_pose(tf.pose_to_matrix(pose)), pose, atol=1e-12)


def test_zero_quaternion_is_rejected():
    with pytest.raises(ValueError, match="zero quaternion"):
        tf.quat_normalize(np.zeros(4))
