"""Replay of a MANO-format hand: its own forward function, keypoints by face + barycentric."""

import numpy as np
import pytest

from fbi_data.dataset import open_dataset
from fbi_data.hands import get_hand
from fbi_data.kinematics.mano_fk import ManoKinematics
from fbi_data.layouts.format import load_layout
from fbi_data.replay import ReplayConfig, replay
from fbi_data.trajectory import Episode, TrajectoryHeader, write_trajectory
from fbi_data.vision import CameraConfig, VisionConfig


@pytest.fixture(scope="module")
def mano_traj(tmp_path_factory):
    """A sphere pressed into the palm of the default MANO hand while the fingers curl."""
    hand = get_hand("mano")
    layout = load_layout("mano_468")
    kin = ManoKinematics(hand, hand.joint_names)
    T = 12
    curl = np.linspace(0.0, 0.8, T)[:, None] * hand.readable_pose(1.0)[None]
    kp, n = (x.numpy() for x in kin.keypoints(layout, curl[:1]))
    palm = np.array([layout.region_name(int(r)).startswith("palm") for r in layout.kp_region])
    centre, normal = kp[0, palm].mean(0), n[0, palm].mean(0)
    normal /= np.linalg.norm(normal)
    radius = 0.03
    pose = np.zeros((T, 7))
    pose[:, :3] = centre + normal * (radius - 0.001)  # 1 mm into the palm
    pose[:, 3] = 1.0
    ep = Episode(name="ep0", object="sphere", hand_qpos=curl, object_pose=pose)
    path = tmp_path_factory.mktemp("mano") / "mano.h5"
    write_trajectory(path, TrajectoryHeader(hand="mano", control_hz=25.0, joint_names=hand.joint_names), [ep])
    return path, kin, layout, curl, centre, normal


def test_mano_replay_uses_its_forward_function(mano_traj, tmp_path):
    path, kin, layout, curl, centre, normal = mano_traj
    # a camera on the palm side, looking at the palm
    cam = CameraConfig(width=160, height=144, fx=126.0, fy=126.0, cx=80.0, cy=72.0,
                       position=tuple(centre + 0.6 * normal), look_at=tuple(centre), up=(0.0, 0.0, 1.0))
    out = tmp_path / "mano.zarr"
    replay(ReplayConfig(traj=path, out=out, cameras=[cam], vision=VisionConfig(num_points=256), progress=False))
    ds = open_dataset(out)
    assert ds.complete and ds.attrs["layout_name"] == "mano_468" and ds.attrs["sensor_layout_name"] is None
    kp_ref = kin.keypoints(layout, curl)[0].numpy()
    np.testing.assert_allclose(ds.get("keypoints"), kp_ref, atol=1e-6)
    tact = ds.get("tactile")
    palm = np.array([layout.region_name(int(r)).startswith("palm") for r in layout.kp_region])
    assert tact[:, palm].sum(axis=1).min() > 0  # the sphere presses the palm in every frame
    assert "sensor" not in ds.keys
    seg = ds.get("point_segment")
    assert (seg == 0).any() and (seg > 0).any()
