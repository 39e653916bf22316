"""Many episodes per launch (``ReplayConfig.batch_frames``): the store is bit for bit the one-episode
path's, whatever the batch size, with episodes of different lengths (one of a single frame), two
objects, goals on some episodes only, and a run interrupted and resumed with another batch size."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from fbi_data.replay import EpisodeReplayer, ReplayConfig, plan, replay
from fbi_data.sim.rollout import RolloutConfig, rollout
from fbi_data.trajectory import Episode, TrajectoryHeader, read_trajectory, write_trajectory
from fbi_data.vision import CameraConfig, VisionConfig

#: frames of each episode and its object: lengths that straddle every batch size below
EPISODES = [(9, "cube"), (1, "sphere"), (14, "cube"), (5, "sphere"), (7, "cube"), (3, "cube"), (12, "sphere")]
CAMERA = CameraConfig(**json.loads('{"width": 160, "height": 144, "fx": 126.0, "fy": 126.0, "cx": 80.0, "cy": 72.0}'),
                     depth_noise_std=0.002)  # noisy depths: each episode keeps its own noise stream


@pytest.fixture(scope="module")
def mixed_traj(tmp_path_factory):
    """A file without a scene model (registry objects, no table): episodes cut from a cube rollout."""
    tmp = tmp_path_factory.mktemp("batch")
    src = tmp / "src.h5"
    rollout(RolloutConfig(object="cube", episodes=3, steps=16, seed=3), src, progress=False)
    header, eps = read_trajectory(src)
    out = []
    for i, (n, obj) in enumerate(EPISODES):
        ep = eps[i % len(eps)]
        start = i % 3  # different frames from the same source episode
        out.append(Episode(
            name=f"ep{i:02d}", object=obj, hand_qpos=ep.hand_qpos[start:start + n],
            object_pose=ep.object_pose[start:start + n],
            hand_root=None if ep.hand_root is None else ep.hand_root[start:start + n],
            actions=None if ep.actions is None else ep.actions[start:start + n],
            goal_pose=ep.object_pose[start + n - 1] if i % 3 == 0 else None,
        ))
    path = tmp / "mixed.h5"
    write_trajectory(path, TrajectoryHeader(hand=header.hand, control_hz=header.control_hz,
                                            joint_names=header.joint_names), out)
    return path


def _config(traj, out, **kw) -> ReplayConfig:
    return ReplayConfig(traj=traj, out=out, cameras=[CAMERA], vision=VisionConfig(num_points=128, goal_points=32),
                        progress=False, **kw)


def _arrays(path) -> dict[str, np.ndarray]:
    root = zarr.open_group(str(path), mode="r")
    out = {f"data/{k}": a[:] for k, a in root["data"].arrays()}
    out["meta/episode_ends"] = root["meta"]["episode_ends"][:]
    return out


@pytest.fixture(scope="module")
def one_at_a_time(mixed_traj, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "one.zarr"
    replay(_config(mixed_traj, out, batch_frames=1))
    return _arrays(out)


def _assert_same(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for key, value in want.items():
        assert got[key].dtype == value.dtype, key
        np.testing.assert_array_equal(got[key], value, err_msg=key)


def test_the_batches_are_consecutive_episodes_up_to_the_frame_limit(mixed_traj, tmp_path):
    p = plan(_config(mixed_traj, tmp_path / "x.zarr", batch_frames=10))
    batches = p.batches(list(enumerate(p.episode_names)))
    assert [[i for i, _ in b] for b in batches] == [[0, 1], [2], [3], [4, 5], [6]]
    assert _config(mixed_traj, tmp_path / "x.zarr").frames_per_batch == 500  # the CPU default
    with pytest.raises(ValueError, match="batch_frames"):
        _config(mixed_traj, tmp_path / "x.zarr", batch_frames=0)


@pytest.mark.parametrize("batch_frames", [6, 20, 10_000])
def test_any_batch_size_writes_the_one_episode_store(mixed_traj, one_at_a_time, tmp_path, batch_frames):
    out = tmp_path / "batched.zarr"
    summary = replay(_config(mixed_traj, out, batch_frames=batch_frames))
    assert summary.frames == sum(n for n, _ in EPISODES)
    got = _arrays(out)
    _assert_same(got, one_at_a_time)
    # the batches crossed episodes of both objects, and flow stops at every episode's last frame
    ends = got["meta/episode_ends"]
    assert np.all(got["data/point_flow"][ends - 1] == 0) and np.any(got["data/point_flow"] != 0)


def test_a_batched_run_interrupted_and_resumed_with_another_batch_size(mixed_traj, one_at_a_time, tmp_path, monkeypatch):
    out = tmp_path / "resumed.zarr"
    real = EpisodeReplayer.replay_batch
    calls = []

    def interrupted_in_second_batch(self, episodes):
        calls.append(len(episodes))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, episodes)

    monkeypatch.setattr(EpisodeReplayer, "replay_batch", interrupted_in_second_batch)
    with pytest.raises(KeyboardInterrupt):
        replay(_config(mixed_traj, out, batch_frames=12, write_frames=1))
    assert calls[0] == 2  # the first batch: episodes of 9 and 1 frames
    partial = _arrays(out)
    np.testing.assert_array_equal(partial["meta/episode_ends"], [9, 10])
    monkeypatch.setattr(EpisodeReplayer, "replay_batch", real)
    replay(_config(mixed_traj, out, batch_frames=10_000, resume=True))
    _assert_same(_arrays(out), one_at_a_time)


@pytest.mark.skipif(not __import__("warp").is_cuda_available(), reason="needs a CUDA device")
def test_on_cuda_any_batch_size_writes_the_one_episode_store(mixed_traj, tmp_path):
    """The same identity on the GPU: the batched kernels against CUDA's one-episode path."""
    replay(_config(mixed_traj, tmp_path / "one.zarr", batch_frames=1, device="cuda"))
    want = _arrays(tmp_path / "one.zarr")
    for batch_frames in (6, 10_000):
        out = tmp_path / f"b{batch_frames}.zarr"
        replay(_config(mixed_traj, out, batch_frames=batch_frames, device="cuda"))
        _assert_same(_arrays(out), want)
