"""The palm frame found from a hand's geometry, and scenes built on it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from fbi_data.hands import get_hand
from fbi_data.hands.geometry import palm_frame
from fbi_data.mjmodel.bodies import OBJECT_BODY
from fbi_data.objects import get_object
from fbi_data.sim.scene import build_scene


@pytest.mark.parametrize(("hand", "link", "normal"), [("shadow", "robot0:palm", [0, 0, 1]), ("allegro", "palm", [0, 0, 1]),
                                                      ("mano", "wrist", [0, -1, 0])])
def test_palm_frame_of_the_shipped_hands(hand, link, normal):
    # Shadow and Allegro are mounted palm up; MANO's rest pose faces its palm along -y (docs/hands.md)
    p = palm_frame(get_hand(hand))
    assert p.link == link
    assert p.normal @ normal > 0.95
    assert abs(p.normal @ p.finger_axis) < 1e-9
    assert 0.08 < p.length < 0.25  # a human-sized hand


def test_palm_frame_of_a_user_hand(user_hand_file):
    p = palm_frame(get_hand(str(user_hand_file)))
    assert p.link == "mount" and p.normal @ [0, -1, 0] > 0.99  # the file's palm faces -y
    assert np.allclose(p.centre, [0.2, -0.11, 0.3], atol=2e-3)  # on the palm box's -y face
    given = palm_frame(get_hand(str(user_hand_file)), normal=[0, 1, 0])
    assert given.normal @ [0, 1, 0] > 0.99


def _object_over_palm(scene):
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return d.xpos[m.body(OBJECT_BODY).id]


def test_scene_turns_a_user_hand_palm_up_and_puts_the_object_on_it(user_hand_file):
    hand = get_hand(str(user_hand_file))
    scene = build_scene(hand, get_object("cube"))
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    palm_y = d.xmat[m.body("mount").id].reshape(3, 3) @ [0, -1, 0]  # the palm's normal in the scene
    assert palm_y @ [0, 0, 1] > 0.99
    obj = _object_over_palm(scene)
    palm_centre = d.xpos[m.body("mount").id]
    assert 0.01 < obj[2] - palm_centre[2] < 0.06 and np.linalg.norm(obj[:2] - palm_centre[:2]) < 0.05


def test_shadow_keeps_the_gymnasium_robotics_placement():
    scene = build_scene(get_hand("shadow"), get_object("cube"))
    assert np.allclose(_object_over_palm(scene), [1.0, 0.87, 0.2])


def test_a_given_palm_normal_is_kept_as_given(user_hand_file):
    # the user hand's fingers run along +z; a normal with a component along them is not projected away
    tilted = np.array([0.0, -1.0, 0.5]) / np.linalg.norm([0.0, -1.0, 0.5])
    p = palm_frame(get_hand(str(user_hand_file)), normal=tilted)
    np.testing.assert_allclose(p.normal, tilted, atol=1e-12)
    assert abs(p.normal @ p.finger_axis) < 1e-9 and not p.fingers_stand


def test_a_grippers_fingers_stand_on_its_palm_face(test_hands):
    # two slide fingers rising from the base box's +z face, closing along x: their motions cancel, so
    # the normal is the side they stand on, found without being told; given, it is kept exactly
    hand = get_hand(str(test_hands["gripper"]))
    found = palm_frame(hand)
    assert found.link == "base" and found.fingers_stand and found.normal @ [0, 0, 1] > 0.999
    assert abs(found.finger_axis @ [1, 0, 0]) < 1e-6  # across the closing direction
    assert found.centre[2] == pytest.approx(0.21, abs=1e-3)  # on the base's top face
    given = palm_frame(hand, normal=[0, 0, 1])
    np.testing.assert_allclose(given.normal, [0, 0, 1], atol=1e-12)


def test_scene_puts_the_object_between_a_grippers_fingers(test_hands):
    scene = build_scene(get_hand(str(test_hands["gripper"])), get_object("cube"))
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    obj = _object_over_palm(scene)
    left, right = d.xpos[m.body("left_finger").id], d.xpos[m.body("right_finger").id]
    assert left[0] + 0.03 < obj[0] < right[0] - 0.03 and abs(obj[1]) < 1e-3
    # the cube (5 cm) starts clear of the base's top face (z 0.21) by its bounding sphere, under the fingertips
    assert 0.21 < obj[2] - 0.025 < 0.21 + 0.03 and obj[2] < 0.21 + 0.07


def test_the_table_stands_below_a_hand_its_file_places_at_the_origin(test_hands):
    # the Menagerie-style Allegro's palm is at the world origin: the table goes below its lowest part
    scene = build_scene(get_hand(str(test_hands["allegro_like"])), get_object("cube"))
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    table = m.geom_pos[m.geom("table").id][2]
    assert table < -0.02  # the palm box reaches 2 cm below the origin
    assert not any(m.geom_bodyid[c.geom1] == 0 or m.geom_bodyid[c.geom2] == 0 for c in d.contact[: d.ncon])
