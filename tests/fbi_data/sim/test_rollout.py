"""The scripted generator: real MuJoCo contacts, in-hand motion, limits, determinism."""

import mujoco
import numpy as np
import pytest

from fbi_data.hands import get_hand
from fbi_data.mjmodel.files import compile_model_xml
from fbi_data.sim.rollout import RolloutConfig, rollout
from fbi_data.trajectory import read_trajectory

#: MuJoCo's soft joint limits allow a small violation under load (rad)
LIMIT_TOL = 0.05


def test_rollout_has_contacts_motion_and_fingers(rollout_file):
    _, s = rollout_file
    assert s["contact_fraction"] > 0.5
    assert s["object_travel_m"] > 0.005
    fingers = [n for n in s["links_touched"] if n != "robot0:palm"]
    assert len(fingers) >= 3, s["links_touched"]


def test_rollout_stays_within_joint_limits(rollout_file):
    path, _ = rollout_file
    _, eps = read_trajectory(path)
    limits = get_hand("shadow").joint_limits
    for ep in eps:
        assert np.all(ep.hand_qpos >= limits[:, 0] - LIMIT_TOL)
        assert np.all(ep.hand_qpos <= limits[:, 1] + LIMIT_TOL)


def test_rollout_state_replays_in_model_xml(rollout_file):
    """qpos recorded per frame, set back into model_xml, gives the same object pose and a
    contact list that includes the hand and the object."""
    path, _ = rollout_file
    header, eps = read_trajectory(path)
    m = compile_model_xml(header.model_xml)
    d = mujoco.MjData(m)
    ep = eps[0]
    obj = m.body("object").id
    found = 0
    for t in range(0, ep.num_frames, 5):
        d.qpos[:] = ep.qpos[t]
        d.qvel[:] = ep.qvel[t]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.xpos[obj], ep.object_pose[t, :3], atol=1e-9)
        found += any(obj in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]) for c in d.contact[: d.ncon])
    assert found > 0


def test_rollout_is_deterministic_for_a_seed(tmp_path):
    cfg = RolloutConfig(episodes=1, steps=10, seed=11)
    rollout(cfg, tmp_path / "a.h5", progress=False)
    rollout(cfg, tmp_path / "b.h5", progress=False)
    rollout(RolloutConfig(episodes=1, steps=10, seed=12), tmp_path / "c.h5", progress=False)
    a, b, c = (read_trajectory(tmp_path / f"{x}.h5")[1][0] for x in "abc")
    np.testing.assert_array_equal(a.qpos, b.qpos)
    assert not np.allclose(a.qpos, c.qpos)


def test_non_convex_object_rollout(torus_rollout_file):
    _, s = torus_rollout_file
    assert s["contact_fraction"] > 0.5


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="episodes"):
        RolloutConfig(episodes=0)
    with pytest.raises(ValueError, match="control_hz"):
        RolloutConfig(control_hz=33.0)


def test_rollout_of_a_hand_without_mjcf_is_refused(tmp_path):
    out = tmp_path / "mano.h5"
    with pytest.raises(ValueError, match="'mano' has no MuJoCo model"):
        rollout(RolloutConfig(hand="mano", episodes=1, steps=5), out, progress=False)
    assert not out.exists()
