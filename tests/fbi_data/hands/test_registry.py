"""Hand registry: the Shadow Hand from the installed gymnasium-robotics, and user MJCF files."""

import numpy as np
import pytest

from fbi_data.hands import get_hand, list_hands
from fbi_data.hands.mjcf import hand_from_file

TWO_LINK = """<mujoco>
  <compiler angle="radian"/>
  <asset><mesh name="tri" vertex="0 0 0  0.02 0 0  0 0.02 0  0 0 0.02"/></asset>
  <worldbody>
    <body name="base" pos="0 0 0.1">
      <geom type="box" size="0.02 0.02 0.01"/>
      <body name="finger" pos="0 0 0.02">
        <joint name="j1" type="hinge" axis="1 0 0" range="-0.5 1.0"/>
        <geom type="capsule" size="0.008 0.02" pos="0 0 0.02"/>
        <geom type="mesh" mesh="tri" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator><position name="a1" joint="j1" kp="2"/></actuator>
</mujoco>"""


def test_shadow_from_installed_package():
    hand = get_hand("shadow")
    assert "shadow" in list_hands()
    assert len(hand.joint_names) == 24 and hand.joint_names[:3] == ["robot0:WRJ1", "robot0:WRJ0", "robot0:FFJ3"]
    assert len(hand.actuator_names) == 20
    assert hand.joint_limits.shape == (24, 2) and np.all(hand.joint_limits[:, 0] < hand.joint_limits[:, 1])
    assert hand.root_body == "robot0:hand mount"
    for link in ("robot0:palm", "robot0:ffdistal", "robot0:thdistal"):
        geo = hand.links[link]
        assert geo.visual is not None and geo.collision is not None
        assert geo.contact_surface is geo.collision and geo.surface is geo.visual
    # the distal capsule (radius 7.05 mm) is what the collision mesh of ffdistal is
    ext = hand.links["robot0:ffdistal"].collision.extents
    assert ext[0] == pytest.approx(2 * 0.00705, rel=0.02)


def test_user_mjcf_by_path(tmp_path):
    path = tmp_path / "two_link.xml"
    path.write_text(TWO_LINK)
    hand = get_hand(str(path))
    assert hand.root_body == "base" and hand.joint_names == ["j1"]
    np.testing.assert_allclose(hand.joint_limits, [[-0.5, 1.0]])
    assert hand.link_names == ["base", "finger"] and hand.actuator_names == ["a1"]
    finger = hand.links["finger"]
    assert finger.collision is not None and finger.visual is not None
    # the capsule is meshed in the link frame at its geom offset
    assert finger.collision.bounds[1][2] == pytest.approx(0.02 + 0.02 + 0.008, abs=1e-4)


def test_unknown_hand_and_broken_file(tmp_path):
    with pytest.raises(KeyError, match="unknown hand 'octopus'"):
        get_hand("octopus")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><geom type='box'/></body></worldbody>")
    with pytest.raises(ValueError, match="bad.xml"):
        hand_from_file(bad)
    with pytest.raises(FileNotFoundError, match="missing.xml"):
        hand_from_file(tmp_path / "missing.xml")


def test_hands_import_nothing_above_them():
    """The room every stage asks asks nobody above it: importing the hands (and making one, its kinematics
    included) loads no stage of the pipeline."""
    import subprocess
    import sys

    code = ("import sys\nfrom fbi_data.hands import get_hand\nh = get_hand('allegro')\nh.kinematics(h.joint_names)\n"
            "import fbi_data.hands.mano, fbi_data.kinematics.mano_fk\n"
            "above = ('sim', 'replay', 'layouts', 'viewer', 'pictures', 'envs', 'dataset', 'trajectory', 'contact')\n"
            "print(sorted(m for m in sys.modules if m.startswith('fbi_data.') and m.split('.')[1] in above))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"
