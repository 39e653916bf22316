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


def _interrupt_in_second_batch(monkeypatch) -> tuple:
    """``EpisodeReplayer.replay_batch`` raising KeyboardInterrupt at its second call; returns the real
    method and the list of each call's episode count."""
    real = EpisodeReplayer.replay_batch
    calls = []

    def interrupted_in_second_batch(self, episodes):
        calls.append(len(episodes))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, episodes)

    monkeypatch.setattr(EpisodeReplayer, "replay_batch", interrupted_in_second_batch)
    return real, calls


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
    assert "data/goal_pose" not in got  # a third of the file's episodes have a goal: none is written
    # the batches crossed episodes of both objects, and flow stops at every episode's last frame
    ends = got["meta/episode_ends"]
    assert np.all(got["data/point_flow"][ends - 1] == 0) and np.any(got["data/point_flow"] != 0)


def test_a_batched_run_interrupted_and_resumed_with_another_batch_size(mixed_traj, one_at_a_time, tmp_path, monkeypatch):
    out = tmp_path / "resumed.zarr"
    real, calls = _interrupt_in_second_batch(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        replay(_config(mixed_traj, out, batch_frames=12, write_frames=1))
    assert calls[0] == 2  # the first batch: episodes of 9 and 1 frames
    partial = _arrays(out)
    np.testing.assert_array_equal(partial["meta/episode_ends"], [9, 10])
    monkeypatch.setattr(EpisodeReplayer, "replay_batch", real)
    replay(_config(mixed_traj, out, batch_frames=10_000, resume=True))
    _assert_same(_arrays(out), one_at_a_time)


def test_episodes_read_ahead_by_reader_processes_write_the_one_episode_store(mixed_traj, one_at_a_time, tmp_path,
                                                                               monkeypatch):
    """Two reader processes validate the file and read each batch's episodes ahead of the replay: this
    process reads only the first episode (the cameras are aimed at it), and the store is the one-episode path's."""
    from fbi_data.trajectory import TrajectoryReader

    real, read_here = TrajectoryReader.load_episode, []

    def counted(self, name):
        read_here.append(name)
        return real(self, name)

    monkeypatch.setattr(TrajectoryReader, "load_episode", counted)  # the readers are spawned: not counted
    out = tmp_path / "read_ahead.zarr"
    replay(_config(mixed_traj, out, batch_frames=6, readers=2))
    assert read_here == ["ep00"]
    _assert_same(_arrays(out), one_at_a_time)


def test_a_reader_that_dies_is_one_error(mixed_traj):
    import multiprocessing as mp

    from fbi_data.replay.reading import EpisodeReaders, ReaderLost

    others = set(mp.active_children())
    readers = EpisodeReaders(mixed_traj, 1)
    try:
        batches = readers.read_ahead([[(0, "ep00")], [(1, "ep01")], [(2, "ep02")], [(3, "ep03")], [(4, "ep04")]])
        (index, episode), = next(batches)
        assert index == 0 and episode.name == "ep00" and episode.num_frames == EPISODES[0][0]
        for child in set(mp.active_children()) - others:  # the reader, killed between two batches
            child.kill()
        with pytest.raises(ReaderLost, match="reader process died"):
            list(batches)
    finally:
        readers.close()


def test_the_default_reads_ahead_only_a_long_file_replayed_in_this_process(mixed_traj, tmp_path, monkeypatch):
    from fbi_data.replay import reading

    cfg = _config(mixed_traj, tmp_path / "x.zarr")
    assert reading.reader_count(cfg) == 0  # 7 episodes: the readers' start would cost more than they save
    monkeypatch.setattr(reading, "READ_AHEAD_MIN_EPISODES", 7)
    monkeypatch.setattr(reading.os, "cpu_count", lambda: 16)
    assert reading.reader_count(cfg) == reading.DEFAULT_READERS
    assert reading.reader_count(_config(mixed_traj, tmp_path / "x.zarr", workers=2)) == 0  # workers read their own
    assert reading.reader_count(_config(mixed_traj, tmp_path / "x.zarr", readers=3)) == 3
    monkeypatch.setattr(reading.os, "cpu_count", lambda: 1)
    assert reading.reader_count(cfg) == 0  # no core to spare
    with pytest.raises(ValueError, match="readers"):
        _config(mixed_traj, tmp_path / "x.zarr", readers=-1)


@pytest.mark.skipif(not __import__("warp").is_cuda_available(), reason="needs a CUDA device")
def test_on_cuda_any_batch_size_writes_the_one_episode_store(mixed_traj, tmp_path):
    """The same identity on the GPU: the batched kernels against CUDA's one-episode path."""
    replay(_config(mixed_traj, tmp_path / "one.zarr", batch_frames=1, device="cuda"))
    want = _arrays(tmp_path / "one.zarr")
    for batch_frames in (6, 10_000):
        out = tmp_path / f"b{batch_frames}.zarr"
        replay(_config(mixed_traj, out, batch_frames=batch_frames, device="cuda"))
        _assert_same(_arrays(out), want)


# --- stage engines kept across batches, and the store written on its own thread ---------------


def _engine_state(structures) -> dict[str, tuple[int, int]]:
    """(object id, device allocations so far) of every stage engine of one object's structures."""
    engines = {"contact": structures.dense, "sensor": structures.sensor, "links": structures.links,
               "ray cast": structures.renderer.caster, "fps": structures.renderer.sampler}
    return {name: (id(e), e.allocations) for name, e in engines.items()}


def test_the_stage_engines_are_built_once_per_object_and_reused_across_batches(mixed_traj, one_at_a_time, tmp_path):
    """Three cube batches through one replayer: a large one, a smaller one (the same engines, not one
    buffer allocated again) and a larger one than any before (the buffers grow); every episode's arrays
    are still exactly the one-episode store's."""
    from fbi_data.trajectory import TrajectoryReader

    cfg = _config(mixed_traj, tmp_path / "unused.zarr", batch_frames=24)
    replayer = EpisodeReplayer(plan(cfg))
    assert replayer.p.sensor_layout is not None and replayer.spheres is not None  # every engine is exercised
    with TrajectoryReader(mixed_traj) as r:
        eps = {i: r.load_episode(f"ep{i:02d}") for i, (_, obj) in enumerate(EPISODES) if obj == "cube"}
    ends = one_at_a_time["meta/episode_ends"]

    def check(indices):
        arrays = replayer.replay_batch([(i, eps[i]) for i in indices])
        for i, got in zip(indices, arrays, strict=True):
            lo, hi = (ends[i - 1] if i else 0), ends[i]
            for key, value in got.items():
                np.testing.assert_array_equal(value, one_at_a_time[f"data/{key}"][lo:hi], err_msg=f"ep{i:02d} {key}")

    check([0, 2])  # 23 frames
    structures = replayer._structures[("cube", 1.0)]
    first = _engine_state(structures)
    caster_point = structures.renderer.caster.outputs["point"]._dev.ptr
    check([5, 4])  # 10 frames: nothing built or allocated again
    assert replayer._structures[("cube", 1.0)] is structures
    assert _engine_state(structures) == first
    assert structures.renderer.caster.outputs["point"]._dev.ptr == caster_point
    check([0, 2, 4, 5])  # 33 frames, more than the engines' capacity of 24: the buffers grow
    grown = _engine_state(structures)
    assert {name: ident for name, (ident, _) in grown.items()} == {name: ident for name, (ident, _) in first.items()}
    assert grown["contact"][1] == first["contact"][1] + 1 and grown["sensor"][1] == first["sensor"][1] + 1
    assert structures.dense.batch_frames == 33
    assert grown["ray cast"][1] > first["ray cast"][1]
    # the other object has its own engines, but the rays' and FPS buffers (the largest) are shared
    with TrajectoryReader(mixed_traj) as r:
        sphere = [(i, r.load_episode(f"ep{i:02d}")) for i in (1, 3)]
    replayer.replay_batch(sphere)
    other = replayer._structures[("sphere", 1.0)]
    assert other.dense is not structures.dense and other.renderer.caster is not structures.renderer.caster
    assert other.renderer.caster.outputs is structures.renderer.caster.outputs
    assert other.renderer.sampler is structures.renderer.sampler


def _plant_unwritable_chunk(store) -> tuple:
    """Put a (non-empty) directory where the store's first ``tactile`` chunk is: the next write of that
    chunk fails in the filesystem (IsADirectoryError). Returns what restores it."""
    chunk = store / "data" / "tactile" / "0.0"
    aside = store.parent / "tactile_chunk_aside"
    chunk.rename(aside)
    chunk.mkdir()
    (chunk / "x").write_bytes(b"")
    return chunk, aside


def _cli_replay(traj, out, *extra) -> int:
    from fbi_data.cli import main as cli_main

    camera = {"width": 160, "height": 144, "fx": 126.0, "fy": 126.0, "cx": 80.0, "cy": 72.0, "depth_noise_std": 0.002}
    return cli_main(["replay", "--traj", str(traj), "--out", str(out), "--quiet", "--points", "128",
                     "--camera", json.dumps(camera), *extra])


@pytest.fixture(scope="module")
def cli_reference(mixed_traj, tmp_path_factory):
    """The store of the CLI's one-episode path for ``mixed_traj`` (its own defaults: not ``one_at_a_time``'s)."""
    out = tmp_path_factory.mktemp("cli_ref") / "one.zarr"
    assert _cli_replay(mixed_traj, out, "--batch-frames", "1") == 0
    return _arrays(out)


def test_a_failed_store_write_on_the_writer_thread_fails_the_run_with_one_line(mixed_traj, cli_reference, tmp_path,
                                                                             monkeypatch, capsys):
    """The store's writes fail for real (a directory where a chunk file must go) in a resumed run: the
    writer thread's error ends the run with the CLI's one line naming the chunk's file and exit 1, the committed
    episodes are kept, and once the chunk is back --resume completes the one-episode store."""
    from fbi_data.dataset import open_dataset
    from fbi_data.dataset.verify import verify_store

    out = tmp_path / "failing.zarr"
    real, _ = _interrupt_in_second_batch(monkeypatch)
    assert _cli_replay(mixed_traj, out, "--batch-frames", "12", "--write-frames", "1") == 130
    monkeypatch.setattr(EpisodeReplayer, "replay_batch", real)
    assert open_dataset(out).num_episodes == 2
    chunk, aside = _plant_unwritable_chunk(out)
    capsys.readouterr()
    assert _cli_replay(mixed_traj, out, "--resume") == 1
    err = capsys.readouterr().err.strip()
    # the line names the chunk's array (zarr writes a chunk as a temporary file renamed over the chunk)
    assert len(err.splitlines()) == 1 and f"{chunk.parent}/" in err and "Is a directory" in err, err
    ds = open_dataset(out)
    assert ds.num_episodes == 2 and not ds.complete  # nothing lost, nothing half committed
    (chunk / "x").unlink()
    chunk.rmdir()
    aside.rename(chunk)
    assert _cli_replay(mixed_traj, out, "--resume") == 0
    _assert_same(_arrays(out), cli_reference)
    assert verify_store(out).ok


def test_ctrl_c_during_a_threaded_run_leaves_a_store_resume_completes(mixed_traj, cli_reference, tmp_path,
                                                                      interruptible_children):
    """SIGINT to ``fbi-data replay`` once its first episode is committed, the writer thread busy with
    the groups behind it: exit 130, a store whose only problem is being incomplete, and --resume makes
    the one-episode store (nothing lost, nothing written twice), which verify accepts."""
    import signal
    import subprocess
    import sys
    import time

    from fbi_data.dataset import open_dataset
    from fbi_data.dataset.verify import verify_store

    out = tmp_path / "interrupted.zarr"
    camera = {"width": 160, "height": 144, "fx": 126.0, "fy": 126.0, "cx": 80.0, "cy": 72.0, "depth_noise_std": 0.002}
    cmd = [sys.executable, "-m", "fbi_data.cli", "replay", "--traj", str(mixed_traj), "--out", str(out), "--quiet",
           "--points", "128", "--camera", json.dumps(camera), "--batch-frames", "6", "--write-frames", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        try:
            committed = bool(zarr.open_group(str(out), mode="r")["meta/episode_ends"][0] > 0)
        except Exception:  # store or ends not created yet
            committed = False
        if committed:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "replay finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    ds = open_dataset(out)
    assert not ds.complete and 1 <= ds.num_episodes < len(EPISODES)
    problems = verify_store(out).problems
    assert len(problems) == 1 and problems[0].startswith("incomplete"), problems
    assert _cli_replay(mixed_traj, out, "--resume") == 0
    _assert_same(_arrays(out), cli_reference)
    assert verify_store(out).ok
