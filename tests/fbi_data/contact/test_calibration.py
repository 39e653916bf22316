"""Per-link force calibration against MuJoCo's mj_contactForce on tiny inline models."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from fbi_data.contact import (
    ContactMeshes,
    box_mesh,
    calibrate_link_forces,
    compute,
    mujoco_link_forces,
)
from fbi_data.contact.calibration import link_sums
from tests.fbi_data.contact.conftest import DEVICES

MJCF = """
<mujoco>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="box" pos="0 0 0.05">
      <freejoint/>
      <geom type="box" size="0.05 0.04 0.03" mass="2.0"/>
    </body>
    <geom name="ball" type="sphere" size="0.03" pos="0.4 0 0.03"/>
    <body name="finger" pos="0.4 0 0.08">
      <joint name="slide" type="slide" axis="0 0 1"/>
      <geom type="capsule" size="0.008 0.02" mass="0.1"/>
    </body>
  </worldbody>
  <actuator><motor joint="slide" gear="1"/></actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def settled():
    """The box resting on the floor and the capsule pushed down on the ball with 5 N, after settling."""
    model = mujoco.MjModel.from_xml_string(MJCF)
    data = mujoco.MjData(model)
    data.ctrl[:] = -5.0
    qpos, qvel, ctrl, box_pose = [], [], [], []
    for step in range(1500):
        mujoco.mj_step(model, data)
        if step >= 1480:
            qpos.append(data.qpos.copy())
            qvel.append(data.qvel.copy())
            ctrl.append(data.ctrl.copy())
            box_pose.append(np.concatenate([data.xpos[1], data.xquat[1]]))
    return model, np.array(qpos), np.array(qvel), np.array(ctrl), np.array(box_pose)


def test_mujoco_link_forces_balance_gravity_and_actuator(settled):
    model, qpos, qvel, ctrl, _ = settled
    body_link = {model.body("box").id: 0, model.body("finger").id: 1}
    forces = mujoco_link_forces(model, qpos, body_link, 2, qvel=qvel, ctrl=ctrl)
    np.testing.assert_allclose(forces[:, 0], 2.0 * 9.81, rtol=1e-2)
    np.testing.assert_allclose(forces[:, 1], 5.0 + 0.1 * 9.81, rtol=1e-2)


def test_calibrate_link_forces_matches_link_sums():
    rng = np.random.default_rng(0)
    T, K, L = 6, 30, 4
    kp_link = rng.integers(0, 3, K)  # link 3 has no keypoint
    force = rng.uniform(0.0, 2.0, (T, K))
    force[2, kp_link == 1] = 0.0  # engine sees nothing on link 1 at frame 2
    target = rng.uniform(1.0, 10.0, (T, L))
    calibrated, scale = calibrate_link_forces(force, kp_link, target)
    sums = link_sums(calibrated, kp_link, L)
    reachable = link_sums(force, kp_link, L) > 1e-9
    np.testing.assert_allclose(sums[reachable], target[reachable], rtol=1e-12)
    assert np.all(sums[~reachable] == 0) and np.all(scale[~reachable] == 0) and not reachable[2, 1]
    # within a link the distribution over keypoints is unchanged
    on = kp_link == 0
    np.testing.assert_allclose(calibrated[:, on] / calibrated[:, on].sum(1, keepdims=True), force[:, on] / force[:, on].sum(1, keepdims=True))
    with pytest.raises(ValueError, match="mujoco_link_force"):
        calibrate_link_forces(force, kp_link, target[:, :2])


@pytest.mark.parametrize("device", DEVICES)
def test_engine_forces_calibrated_to_mujoco(settled, device):
    """Keypoints on the box's bottom face against the floor (a table box): calibrated link sum = m g."""
    model, qpos, qvel, ctrl, box_pose = settled
    gx, gy = np.meshgrid(np.linspace(-0.045, 0.045, 7), np.linspace(-0.035, 0.035, 6), indexing="ij")
    kp_box = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -0.03)], axis=1)
    from fbi_data.transforms import rotate_vectors, transform_points

    kp = transform_points(box_pose, np.broadcast_to(kp_box, (len(box_pose),) + kp_box.shape))
    normals = rotate_vectors(box_pose, np.broadcast_to([0.0, 0.0, -1.0], kp.shape))
    table = ContactMeshes.build([box_mesh([1.0, 1.0, 0.05])], device=device)
    table_pose = np.tile([0, 0, -0.05, 1, 0, 0, 0.0], (len(kp), 1, 1))
    res = compute(kp, normals, table_pose, table, device=device)
    assert np.all(res.binary.sum(1) == len(kp_box))  # the resting face touches everywhere
    target = mujoco_link_forces(model, qpos, {model.body("box").id: 0}, 1, qvel=qvel, ctrl=ctrl)
    calibrated, _ = calibrate_link_forces(res.force, np.zeros(len(kp_box), int), target)
    np.testing.assert_allclose(calibrated.sum(1), 2.0 * 9.81, rtol=1e-2)
