import mujoco
import numpy as np
import pytest

from fbi_data.hands import get_hand
from fbi_data.hands.allegro import ASSET, WIDTH, allegro_mjcf
from fbi_data.hands.mjcf import hand_from_file


@pytest.fixture(scope="module")
def allegro():
    return get_hand("allegro")


def test_shipped_mjcf_is_the_generated_one():
    assert ASSET.read_text() == allegro_mjcf(), "regenerate with `python -m fbi_data.hands.allegro`"


def test_joints_ranges_and_actuators(allegro):
    assert len(allegro.joint_names) == 16 and len(allegro.actuator_names) == 16
    lim = dict(zip(allegro.joint_names, allegro.joint_limits.tolist()))
    for f in ("ff", "mf", "rf"):
        np.testing.assert_allclose([lim[f"{f}j{i}"] for i in range(4)], [[-0.47, 0.47], [-0.196, 1.61], [-0.174, 1.709], [-0.227, 1.618]])
    np.testing.assert_allclose([lim[f"thj{i}"] for i in range(4)], [[0.263, 1.396], [-0.105, 1.163], [-0.189, 1.644], [-0.162, 1.719]])
    m = allegro.model
    assert all(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE for j in range(m.njnt))


def test_published_kinematics(allegro):
    m = allegro.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    palm = d.xmat[m.body("palm").id].reshape(3, 3)

    def local(b):
        return palm.T @ (d.xpos[m.body(b).id] - d.xpos[m.body("palm").id])

    np.testing.assert_allclose(local("ff_base")[1], 0.0435, atol=1e-9)
    np.testing.assert_allclose(local("rf_base")[1], -0.0435, atol=1e-9)
    np.testing.assert_allclose(local("th_base"), [-0.0182, 0.019333, -0.045987], atol=1e-9)
    # straight middle finger: proximal joint 0.0164, then 0.054 and 0.0384 along +z
    np.testing.assert_allclose(local("mf_distal") - local("mf_base"), [0, 0, 0.0164 + 0.054 + 0.0384], atol=1e-9)
    # index rolled -5 degrees about x
    R = palm.T @ d.xmat[m.body("ff_base").id].reshape(3, 3)
    np.testing.assert_allclose(np.degrees(np.arctan2(R[2, 1], R[1, 1])), -5.0, atol=0.01)


def test_link_geometry_real_dimensions(allegro):
    for link in ("ff_proximal", "mf_medial", "th_medial"):
        ext = allegro.links[link].surface.extents
        np.testing.assert_allclose(ext[:2], WIDTH, atol=1e-6)
    prox = allegro.links["ff_proximal"].surface.bounds
    np.testing.assert_allclose(prox[:, 2], [0.0, 0.054], atol=1e-6)
    tip = allegro.links["ff_distal"].surface.bounds[1, 2]
    assert 0.0267 < tip < 0.0267 + WIDTH  # rounded fingertip past the tip centre
    assert allegro.links["palm"].collision is not None


def _settle(m, d, target, seconds):
    d.ctrl[:] = target
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)


def test_position_actuators_hold_under_gravity_and_reach_targets(allegro):
    m = allegro.model
    d = mujoco.MjData(m)
    lim = allegro.joint_limits
    hold = np.clip(np.zeros(16), lim[:, 0], lim[:, 1])
    d.qpos[:] = hold
    _settle(m, d, hold, 2.0)
    assert np.all(np.isfinite(d.qpos)) and np.abs(d.qvel).max() < 1e-2
    assert np.abs(d.qpos - hold).max() < 0.03  # gravity sag of a held pose
    for frac in (0.3, 0.7):
        target = lim[:, 0] + frac * (lim[:, 1] - lim[:, 0])
        _settle(m, d, target, 1.5)
        assert np.all(np.isfinite(d.qpos))
        assert np.abs(d.qpos - target).max() < 0.03, np.abs(d.qpos - target).max()


URDF = """<robot name="finger">
  <link name="base"><visual><geometry><box size="0.02 0.02 0.02"/></geometry></visual>
    <collision><geometry><box size="0.02 0.02 0.02"/></geometry></collision>
    <inertial><mass value="0.1"/><inertia ixx="1e-5" iyy="1e-5" izz="1e-5" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="proximal"><collision><origin xyz="0 0 0.027"/><geometry><box size="0.0196 0.0196 0.054"/></geometry></collision>
    <inertial><mass value="0.02"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="proximal"/><origin xyz="0 0 0.0164"/>
    <axis xyz="0 1 0"/><limit lower="-0.196" upper="1.61" effort="1" velocity="1"/></joint>
</robot>"""


def test_user_urdf_loads_by_path(tmp_path):
    p = tmp_path / "finger.urdf"
    p.write_text(URDF)
    hand = get_hand(str(p))
    assert hand.joint_names == ["j1"]
    np.testing.assert_allclose(hand.joint_limits, [[-0.196, 1.61]])
    assert "proximal" in hand.link_names
    assert hand_from_file(p).model.nbody >= 2


def test_user_allegro_mjcf_by_path(tmp_path):
    p = tmp_path / "my_allegro.xml"
    p.write_text(allegro_mjcf())
    hand = get_hand(str(p))
    assert len(hand.joint_names) == 16 and hand.root_body == "palm"
