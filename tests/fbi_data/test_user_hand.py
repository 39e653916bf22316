"""Bring your own hand: a hand MJCF the tests write goes rollout -> layout auto -> replay, and the
replayed contact is where MuJoCo's contact list puts it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import zarr

from fbi_data.cli import main
from fbi_data.hands import get_hand
from fbi_data.mjmodel.bodies import OBJECT_BODY
from fbi_data.mjmodel.files import compile_model_xml
from fbi_data.sim.config import RolloutConfig
from fbi_data.sim.rollout import rollout
from fbi_data.trajectory import TrajectoryReader


@pytest.mark.parametrize("hand", ["shadow", "allegro", "user"])
def test_every_hand_holds_the_object_in_contact(hand, user_hand_file, tmp_path):
    # placement, base pose and exploration come from each hand's geometry: the object starts on
    # the palm and stays in contact (MuJoCo's own contact list) in most frames
    name = str(user_hand_file) if hand == "user" else hand
    summary = rollout(RolloutConfig(hand=name, object="cube", episodes=1, steps=40, seed=1), tmp_path / "r.h5", progress=False)
    assert summary["contact_fraction"] >= 0.8, summary
    assert not summary["dropped"]


def _mujoco_link_contact(traj, link_names: list[str]) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """(T_all, L) bool: link touches the object in MuJoCo's contact list, every frame of every episode;
    and each contact as (link index, point in the link frame (3,) m)."""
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


def test_user_hand_end_to_end(user_hand_file, tmp_path, capsys):
    traj, layout, store = tmp_path / "rl.h5", tmp_path / "my_layout.json", tmp_path / "data.zarr"
    assert main(["rollout", "--hand", str(user_hand_file), "--object", "cube", "--episodes", "2", "--steps", "40",
                 "--out", str(traj), "--quiet"]) == 0
    assert main(["layout", "auto", "--hand", str(user_hand_file), "--pitch", "0.004", "--out", str(layout)]) == 0
    assert main(["layout", "validate", str(layout)]) == 0
    assert main(["replay", "--traj", str(traj), "--layout", str(layout), "--out", str(store), "--quiet"]) == 0
    capsys.readouterr()

    root = zarr.open_group(str(store), mode="r")
    hand = get_hand(str(user_hand_file))
    from fbi_data.layouts import load_layout

    L = load_layout(layout)
    assert set(L.link_names) == set(hand.link_names)  # the palm and every finger link got keypoints
    theirs, points = _mujoco_link_contact(traj, L.link_names)
    assert theirs.any(axis=1).mean() >= 0.8  # the hand holds the object in most frames

    # link contact of the replay (the link's collision surface, data/tactile_link) is MuJoCo's
    names = list(root.attrs["link_names"])
    link = np.asarray(root["data/tactile_link"]).astype(bool)[:, [names.index(n) for n in L.link_names]]
    tp, fp, fn = (link & theirs).sum(), (link & ~theirs).sum(), (~link & theirs).sum()
    print(f"user hand: link contact vs MuJoCo precision {tp / max(tp + fp, 1):.3f}, recall {tp / max(tp + fn, 1):.3f}")
    assert tp >= 40 and tp / (tp + fp) >= 0.95 and tp / (tp + fn) >= 0.95

    # keypoints in contact sit on links MuJoCo says touch ...
    tactile = np.asarray(root["data/tactile"]).astype(bool)  # (T, K)
    ours = np.stack([tactile[:, L.kp_link == i].any(axis=1) for i in range(len(L.link_names))], axis=1)
    tp, fp = (ours & theirs).sum(), (ours & ~theirs).sum()
    print(f"user hand: keypoint link contact vs MuJoCo precision {tp / max(tp + fp, 1):.3f}, recall {tp / theirs.sum():.3f}")
    assert tp >= 40 and tp / (tp + fp) >= 0.95
    # ... and the layout covers where MuJoCo's contacts are: each within a pitch of a keypoint
    near = [np.linalg.norm(L.kp_pos_link[L.kp_link == i] - p, axis=1).min() <= 0.004 for i, p in points]
    print(f"user hand: {np.mean(near):.3f} of {len(points)} MuJoCo contact points lie within 4 mm of a keypoint")
    assert np.mean(near) >= 0.95
