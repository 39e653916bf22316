"""Bring your own hand: hands the tests write (a three-finger capsule hand, a hand laid out like MuJoCo
Menagerie's Allegro with collision boxes only, a parallel gripper) go through the documented three
commands from relative paths, and what comes out is what MuJoCo says and what a camera would see."""

from __future__ import annotations

import contextlib
import os
import shutil

import mujoco
import numpy as np
import pytest
import zarr

from fbi_data.cli import main
from fbi_data.dataset.verify import verify_store
from fbi_data.hands import get_hand
from fbi_data.layouts import load_layout
from fbi_data.mjmodel.bodies import OBJECT_BODY
from fbi_data.mjmodel.files import compile_model_xml
from fbi_data.replay.summary import object_seen
from fbi_data.sim.config import RolloutConfig
from fbi_data.sim.rollout import rollout
from fbi_data.trajectory import TrajectoryReader

HANDS = ["user", "allegro_like", "gripper"]
#: keypoint link contact against MuJoCo: least precision and recall (the issue's; measured in docs/hands.md)
KEYPOINT_AGREEMENT = 0.8


@pytest.mark.parametrize("hand", ["shadow", "allegro", "user"])
def test_every_hand_holds_the_object_in_contact(hand, user_hand_file, tmp_path):
    # placement, base pose and exploration come from each hand's geometry: the object starts on
    # the palm and stays in contact (MuJoCo's own contact list) in most frames
    name = str(user_hand_file) if hand == "user" else hand
    summary = rollout(RolloutConfig(hand=name, object="cube", episodes=1, steps=40, seed=1), tmp_path / "r.h5", progress=False)
    assert summary["contact_fraction"] >= 0.8, summary
    assert not summary["dropped"]


@contextlib.contextmanager
def _inside(folder):
    old = os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(old)


@pytest.fixture(scope="module")
def three_commands(test_hands, tmp_path_factory):
    """Each test hand through rollout -> layout auto -> replay, run in the hand's folder with relative
    paths only, as docs/hands.md writes them: name -> folder (my_hand.xml, rl.h5, my_layout.json, data.zarr)."""
    out = {}
    for name in HANDS:
        folder = tmp_path_factory.mktemp(f"byo_{name}")
        shutil.copy(test_hands[name], folder / "my_hand.xml")
        with _inside(folder):
            assert main(["rollout", "--hand", "my_hand.xml", "--object", "cube", "--episodes", "2", "--steps", "40",
                         "--out", "rl.h5", "--quiet"]) == 0
            assert main(["layout", "auto", "--hand", "my_hand.xml", "--pitch", "0.004", "--out", "my_layout.json"]) == 0
            assert main(["replay", "--traj", "rl.h5", "--layout", "my_layout.json", "--out", "data.zarr", "--points", "256",
                         "--quiet"]) == 0
        out[name] = folder
    return out


def _mujoco_link_contact(traj, link_names: list[str]) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """(T_all, L) bool: link touches the object in MuJoCo's contact list (penetrating), every frame of every
    episode; and each contact as (link index, point in the link frame (3,) m)."""
    with TrajectoryReader(traj) as reader:
        header, episodes = reader.header, list(reader.episodes())
    m = compile_model_xml(header.model_xml)
    d = mujoco.MjData(m)
    col = {m.body(n).id: i for i, n in enumerate(link_names)}
    obj = m.body(OBJECT_BODY).id
    rows, points = [], []
    for ep in episodes:
        for q in ep.qpos:
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            row = np.zeros(len(link_names), bool)
            for c in d.contact[: d.ncon]:
                b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
                for a, b in ((b1, b2), (b2, b1)):
                    if b == obj and a in col and c.dist <= 0:
                        row[col[a]] = True
                        R = d.xmat[a].reshape(3, 3)
                        points.append((col[a], R.T @ (c.pos - d.xpos[a])))
            rows.append(row)
    return np.asarray(rows), points


def _precision_recall(ours: np.ndarray, theirs: np.ndarray) -> tuple[float, float, int]:
    tp, fp, fn = (ours & theirs).sum(), (ours & ~theirs).sum(), (~ours & theirs).sum()
    return tp / max(tp + fp, 1), tp / max(tp + fn, 1), int(tp)


@pytest.mark.parametrize("hand", HANDS)
def test_the_clouds_see_the_object(three_commands, hand):
    # replay aims the camera at the hand and the object, records where, and the clouds see the object
    folder = three_commands[hand]
    root = zarr.open_group(str(folder / "data.zarr"), mode="r")
    seen = object_seen(np.asarray(root["data/point_cloud"]), np.asarray(root["data/point_segment"]))
    print(f"{hand}: the clouds see the object in {seen.mean():.3f} of {len(seen)} frames")
    assert seen.mean() >= 0.95
    camera = root.attrs["cameras"][0]
    assert camera["position"] is not None and camera["look_at"] is not None
    assert verify_store(folder / "data.zarr").ok


@pytest.mark.parametrize("hand", HANDS)
def test_link_contact_is_what_mujoco_says(three_commands, hand):
    folder = three_commands[hand]
    root = zarr.open_group(str(folder / "data.zarr"), mode="r")
    layout = load_layout(folder / "my_layout.json")
    names = list(root.attrs["link_names"])
    theirs, points = _mujoco_link_contact(folder / "rl.h5", names)
    assert theirs.any(axis=1).mean() >= 0.8  # the hand holds the object in most frames
    # the links' own collision geometry (tactile_link) against MuJoCo's contact list
    p, r, tp = _precision_recall(np.asarray(root["data/tactile_link"]).astype(bool), theirs)
    print(f"{hand}: tactile_link vs MuJoCo precision {p:.3f}, recall {r:.3f} ({tp} touching link-frames)")
    assert tp >= 40 and p >= 0.95 and r >= 0.95
    # the keypoints, a link touching when one of its keypoints reads contact
    theirs, points = _mujoco_link_contact(folder / "rl.h5", layout.link_names)
    tactile = np.asarray(root["data/tactile"]).astype(bool)
    ours = np.stack([tactile[:, layout.kp_link == i].any(axis=1) for i in range(len(layout.link_names))], axis=1)
    p, r, tp = _precision_recall(ours, theirs)
    print(f"{hand}: keypoint link contact vs MuJoCo precision {p:.3f}, recall {r:.3f}")
    assert p >= KEYPOINT_AGREEMENT and r >= KEYPOINT_AGREEMENT
    # layout auto covers every collision surface: MuJoCo's contacts lie within a pitch of a keypoint
    near = [np.linalg.norm(layout.kp_pos_link[layout.kp_link == i] - q, axis=1).min() <= 0.004 for i, q in points]
    assert np.mean(near) >= 0.95


def test_the_layout_and_the_store_name_the_hand_by_its_content(three_commands, tmp_path):
    folder = three_commands["allegro_like"]
    layout = load_layout(folder / "my_layout.json")
    assert layout.hand == "my_hand.xml" and layout.is_for(get_hand(str(folder / "my_hand.xml")))
    # the same hand spelt another way replays with the layout
    out = tmp_path / "again.zarr"
    assert main(["replay", "--traj", str(folder / "rl.h5"), "--layout", str(folder / "my_layout.json"), "--out", str(out),
                 "--hand-model", str(folder / "." / "my_hand.xml"), "--points", "64", "--quiet"]) == 0
    assert zarr.open_group(str(out), mode="r").attrs["hand_identity"] == layout.hand_identity
    # an edited hand file is another hand: refused, with the fix
    other = tmp_path / "my_hand.xml"
    other.write_text((folder / "my_hand.xml").read_text().replace('damping="0.1"', 'damping="0.2"'))
    code = main(["replay", "--traj", str(folder / "rl.h5"), "--layout", str(folder / "my_layout.json"),
                 "--out", str(tmp_path / "no.zarr"), "--hand-model", str(other), "--quiet"])
    assert code == 1 and not (tmp_path / "no.zarr").exists()


def test_a_grippers_layout_and_grasp(three_commands):
    folder = three_commands["gripper"]
    layout = load_layout(folder / "my_layout.json")
    palm = [r for r in layout.regions if r["name"] == "base"][0]
    np.testing.assert_allclose(palm["side"], [0, 0, 1], atol=1e-6)  # the face the fingers stand on
    for finger, inward in (("left_finger", [1, 0, 0]), ("right_finger", [-1, 0, 0])):
        side = [r for r in layout.regions if r["name"] == finger][0]["side"]
        assert np.dot(side, inward) > 0.9  # the pads face each other
    # the object is held between the fingers (x), in contact with both, and does not fall
    with TrajectoryReader(folder / "rl.h5") as reader:
        episodes = list(reader.episodes())
    theirs, _ = _mujoco_link_contact(folder / "rl.h5", ["left_finger", "right_finger"])
    assert theirs.all(axis=1).mean() >= 0.5
    for ep in episodes:
        assert np.all(np.abs(ep.object_pose[:, 0]) < 0.03) and ep.object_pose[-1, 2] > 0.21


def test_a_store_shows_its_hand_without_the_hand_or_layout_files(three_commands, tmp_path):
    from fbi_data.pictures.tactile_map import store_map
    from fbi_data.store_hand import store_hand

    store = tmp_path / "moved.zarr"
    shutil.copytree(three_commands["allegro_like"] / "data.zarr", store)
    with _inside(tmp_path):  # neither my_hand.xml nor my_layout.json is here, and the source is not read
        attrs = dict(zarr.open_group(str(store), mode="r").attrs)
        found = store_hand(attrs)
        assert found.hand is not None and found.layout is not None and not found.notes
        tmap = store_map(attrs, found.layout.num_keypoints)
        assert {c[0] for c in tmap.columns} == {"ff", "mf", "rf", "th"} and len(tmap.cells) >= 20
        assert main(["inspect", str(store), "--png", "frame.png"]) == 0
        assert (tmp_path / "frame.png").stat().st_size > 50_000


def test_resuming_a_complete_store_says_so(three_commands, capsys):
    folder = three_commands["user"]
    capsys.readouterr()
    with _inside(folder):
        assert main(["replay", "--traj", "rl.h5", "--layout", "my_layout.json", "--out", "data.zarr", "--points", "256",
                     "--quiet", "--resume"]) == 0
    out = capsys.readouterr().out
    assert "all 2 episodes already complete; nothing to replay" in out and "0.0 %" not in out


@pytest.mark.parametrize("scene", ["reach.xml", "manipulate_block.xml"])
def test_gymnasium_robotics_shadow_scenes_take_an_automatic_layout(scene, tmp_path):
    # their first worldbody child is a static floor body; textures sit at '../textures' of the file
    from fbi_data.mjmodel.files import gymnasium_robotics_assets

    path = gymnasium_robotics_assets() / "hand" / scene
    hand = get_hand(str(path))
    assert hand.root_body == "robot0:hand mount" and len(hand.joint_names) == 24
    assert main(["layout", "auto", "--hand", str(path), "--links", "robot0:palm,robot0:ffdistal", "--out",
                 str(tmp_path / "l.json")]) == 0


def test_a_trajectory_written_elsewhere_finds_its_hand(test_hands, tmp_path):
    # rollout from the hand's folder into runs/: the file names the hand relative to itself, so
    # validation and replay find it from anywhere
    shutil.copy(test_hands["user"], tmp_path / "my_hand.xml")
    with _inside(tmp_path):
        assert main(["rollout", "--hand", "my_hand.xml", "--episodes", "1", "--steps", "8", "--out", "runs/rl.h5",
                     "--quiet"]) == 0
        with TrajectoryReader("runs/rl.h5") as reader:
            assert reader.header.hand == "../my_hand.xml"
        assert main(["layout", "auto", "--hand", "my_hand.xml", "--sides", "contact", "--out", "my_layout.json"]) == 0
    with _inside(tmp_path / "runs"):
        assert main(["validate", "rl.h5"]) == 0
        assert main(["replay", "--traj", "rl.h5", "--layout", "../my_layout.json", "--out", "data.zarr", "--points",
                     "64", "--quiet"]) == 0


def test_a_camera_that_misses_the_object_is_reported_with_the_fix(three_commands, tmp_path, capsys):
    folder = three_commands["allegro_like"]
    capsys.readouterr()
    away = '{"position": [1.0, 0.55, 0.8], "look_at": [1.0, 0.9, 0.2]}'  # the Shadow scene's spot
    assert main(["replay", "--traj", str(folder / "rl.h5"), "--layout", str(folder / "my_layout.json"),
                 "--out", str(tmp_path / "blind.zarr"), "--camera", away, "--points", "64", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "point clouds see the object in 0.0 % of frames" in out
    assert "WARNING: the camera sees the object in only 0.0 %" in out and "--camera" in out
    report = verify_store(tmp_path / "blind.zarr")
    assert not report.ok and any("are empty" in p for p in report.problems)
