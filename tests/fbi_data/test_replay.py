"""End-to-end replay: real rollout -> FK -> Warp contact -> ray-cast clouds -> Zarr store."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import zarr

from fbi_data.cli import main as cli_main
from fbi_data.dataset import open_dataset
from fbi_data.replay import ReplayError
from fbi_data.sim.rollout import RolloutConfig, rollout
from fbi_data.transforms import quat_to_matrix
from tests.fbi_data.conftest import replay_args

#: a small camera and cloud so the suite stays fast; the defaults are exercised by benchmarks


@pytest.fixture(scope="module")
def small_traj(tmp_path_factory):
    path = tmp_path_factory.mktemp("traj") / "small.h5"
    rollout(RolloutConfig(object="cube", episodes=3, steps=16, seed=7), path, progress=False)
    return path


@pytest.fixture(scope="module")
def reference_store(small_traj, tmp_path_factory):
    out = tmp_path_factory.mktemp("store") / "ref.zarr"
    assert cli_main(replay_args(small_traj, out)) == 0
    return out


def test_store_has_every_key_with_documented_shapes(reference_store, small_traj):
    ds = open_dataset(reference_store)
    assert ds.complete and ds.num_episodes == 3 and ds.num_frames == 48
    np.testing.assert_array_equal(ds.episode_ends, [16, 32, 48])
    T = 48
    expect = {
        "point_cloud": ((T, 256, 3), np.float32),
        "point_segment": ((T, 256), np.int16),
        "point_flow": ((T, 256, 3), np.float32),
        "keypoints": ((T, 456, 3), np.float32),
        "tactile": ((T, 456), np.uint8),
        "tactile_force": ((T, 456), np.float32),
        "tactile_link": ((T, 24), np.uint8),
        "sensor": ((T, 148), np.float32),
        "state": ((T, 24), np.float32),
        "action": ((T, 20), np.float32),
        "goal_point_cloud": ((T, 256, 3), np.float32),
        "object_pose": ((T, 7), np.float32),
    }
    for key, (shape, dtype) in expect.items():
        arr = ds.get(key)
        assert arr.shape == shape and arr.dtype == dtype, key
    a = ds.attrs
    assert a["layout_name"] == "shadow_456" and len(a["layout_hash"]) == 64
    assert a["sensor_layout_name"] == "shadow_sensor_148"
    assert a["source_file"].endswith("small.h5") and len(a["source_sha256"]) == 64
    assert len(a["link_names"]) == 24 and len(a["keypoint_link"]) == 456
    assert a["contact"]["binary_threshold"] == pytest.approx(0.1)
    assert a["segment_names"][0] == "object" and ds.get("point_segment").max() < len(a["segment_names"])


def test_store_is_zarr_format_2_with_dp3_chunks_and_blosc(reference_store):
    g = zarr.open_group(str(reference_store), mode="r")
    assert g.metadata.zarr_format == 2
    arr = g["data/point_cloud"]
    assert arr.chunks[0] == 100 or arr.chunks[0] >= arr.shape[0]
    (comp,), check = arr.metadata.filters, arr.metadata.compressor
    assert comp.codec_id == "blosc" and comp.cname == "lz4" and comp.clevel == 5 and check.codec_id == "crc32"
    assert g["meta/episode_ends"].dtype == np.int64


def test_contact_labels_are_real_and_consistent(reference_store):
    ds = open_dataset(reference_store)
    tact, force = ds.get("tactile"), ds.get("tactile_force")
    assert tact.any(), "a cube resting on the palm must touch some keypoints"
    np.testing.assert_array_equal(tact.astype(bool), force > 0.1)
    assert np.all(np.isfinite(force)) and force.min() >= 0
    # a link whose keypoint presses the object hard (force > 1 N, gap < 0 mm) touches at link level
    link_of = np.asarray(ds.attrs["keypoint_link"])
    link = ds.get("tactile_link").astype(bool)
    hard = force > 1.0
    for li in np.unique(link_of):
        pressed = hard[:, link_of == li].any(axis=1)
        assert np.all(link[pressed, li]), ds.attrs["link_names"][li]
    assert link.any()
    sensor = ds.get("sensor")
    assert sensor.min() >= 0 and sensor.max() <= 5.0
    np.testing.assert_allclose(sensor / 0.1, np.round(sensor / 0.1), atol=1e-3)  # 0.1 N resolution


def test_point_flow_follows_the_object_exactly(reference_store):
    ds = open_dataset(reference_store)
    ep = ds.episode(0)
    pose = ep["object_pose"].astype(np.float64)
    for t in range(len(pose) - 1):
        sel = ep["point_segment"][t] == 0
        if not sel.any():
            continue
        p = ep["point_cloud"][t][sel].astype(np.float64)
        body = (p - pose[t, :3]) @ quat_to_matrix(pose[t, 3:])  # into the object frame
        nxt = body @ quat_to_matrix(pose[t + 1, 3:]).T + pose[t + 1, :3]
        np.testing.assert_allclose(p + ep["point_flow"][t][sel], nxt, atol=2e-5)
    np.testing.assert_array_equal(ep["point_flow"][-1], 0)
    assert (ep["point_segment"] > 0).any() and (ep["point_segment"] == 0).any()


def test_goal_cloud_is_the_object_at_the_goal_pose(reference_store, small_traj):
    ds = open_dataset(reference_store)
    with h5py.File(small_traj) as f:
        goal = f["data/episode_00000/goal_pose"][()]
    g = ds.episode(0)["goal_point_cloud"][0].astype(np.float64)
    local = (g - goal[:3]) @ quat_to_matrix(goal[3:])
    assert np.abs(local).max() <= 0.025 + 1e-5  # on the 5 cm cube around the goal
    assert np.abs(local).max(axis=1).min() > 0.025 - 1e-4  # every point on the surface


def test_rerun_refuses_then_overwrite_replaces(reference_store, small_traj, tmp_path, capsys):
    out = tmp_path / "again.zarr"
    assert cli_main(replay_args(small_traj, out)) == 0
    assert cli_main(replay_args(small_traj, out)) == 1
    assert "already exists" in capsys.readouterr().err
    assert cli_main(replay_args(small_traj, out, "--overwrite")) == 0
    assert open_dataset(out).complete


def _arrays(path):
    ds = open_dataset(path)
    return {k: ds.get(k) for k in ds.keys}, ds.episode_ends


def _assert_same_store(path, reference):
    """Same episode ends and, key by key, the same arrays as the uninterrupted reference store."""
    got, got_ends = _arrays(path)
    want, want_ends = _arrays(reference)
    np.testing.assert_array_equal(got_ends, want_ends)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


#: the replay CLI in a child that SIGKILLs itself at its second commit point: episode 1's frames are
#: written, its end is not (a kill timed by polling raced the child on a fast machine: CI saw all three
#: episodes committed before the signal landed)
_KILLED_AT_SECOND_COMMIT = """
import os, signal, sys
from fbi_data.cli import main
from fbi_data.dataset.writer import DatasetWriter
commit = DatasetWriter._commit_ends
calls = []
def killed_at_second(self, ends):
    calls.append(1)
    if len(calls) == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    commit(self, ends)
DatasetWriter._commit_ends = killed_at_second
sys.exit(main(sys.argv[1:]))
"""


def test_killed_replay_resumes_without_loss(reference_store, small_traj, tmp_path):
    out = tmp_path / "killed.zarr"
    # every episode written as it finishes (the default groups them by 1000 frames: this file's three
    # would be one write); the resumed run below groups them again, and the data must not change
    args = replay_args(small_traj, out, "--write-frames", "1")
    proc = subprocess.run([sys.executable, "-c", _KILLED_AT_SECOND_COMMIT, *args], capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    ds = open_dataset(out)
    assert not ds.complete and ds.num_episodes == 1
    # a reader that knows nothing of the toolkit (diffusion_policy's ReplayBuffer) sees the committed
    # episodes only: ends strictly increasing, every array at least as long as the last end
    root = zarr.open_group(str(out), mode="r")
    ends = root["meta/episode_ends"][:]
    np.testing.assert_array_equal(ends, ds.episode_ends)
    assert (np.diff(ends, prepend=0) > 0).all()
    assert all(arr.shape[0] >= ends[-1] for _, arr in root["data"].arrays())
    assert all(arr.shape[0] == 32 for _, arr in root["data"].arrays())  # episode 1's frames, uncommitted
    # a rerun without --resume refuses and changes nothing
    cmd = [sys.executable, "-m", "fbi_data.cli", *args]
    assert subprocess.run(cmd, capture_output=True).returncode == 1
    assert cli_main(replay_args(small_traj, out, "--resume")) == 0
    _assert_same_store(out, reference_store)
    assert open_dataset(out).complete


def _interrupted_at_third(traj, out, monkeypatch):
    """``out`` replayed one episode at a time with Ctrl-C in the third (the CLI reports the interrupt)."""
    from fbi_data.replay import EpisodeReplayer

    real = EpisodeReplayer.replay

    def interrupted_at_third(self, ep, index):
        if index == 2:
            raise KeyboardInterrupt
        return real(self, ep, index)

    with monkeypatch.context() as patch:
        patch.setattr(EpisodeReplayer, "replay", interrupted_at_third)
        assert cli_main(replay_args(traj, out, "--batch-frames", "1")) == 130
    return out


def test_an_interrupted_replay_writes_its_finished_episodes_first(reference_store, small_traj, tmp_path, monkeypatch):
    """Ctrl-C in the third episode, replayed one at a time: the two finished ones, still waiting for
    their group write (1000 frames by default), are written before the interrupt propagates; --resume
    (in one batch) completes it."""
    out = _interrupted_at_third(small_traj, tmp_path / "interrupted.zarr", monkeypatch)
    ds = open_dataset(out)
    assert ds.num_episodes == 2 and not ds.complete
    assert cli_main(replay_args(small_traj, out, "--resume")) == 0
    _assert_same_store(out, reference_store)


def test_two_workers_write_the_same_dataset(reference_store, small_traj, tmp_path, capfd):
    out = tmp_path / "workers.zarr"
    assert cli_main(replay_args(small_traj, out, "--workers", "2", "--batch-frames", "16")) == 0
    printed = "".join(capfd.readouterr())
    assert "load on device" not in printed  # the workers' Warp prints no line per kernel module
    got, _ = _arrays(out)
    want, _ = _arrays(reference_store)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


def _spawned_workers(pid: int) -> list[int]:
    """PIDs of the multiprocessing spawn workers among the children of ``pid`` (Linux /proc)."""
    from pathlib import Path

    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return [int(k) for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the workers through /proc")
def test_a_dead_worker_fails_the_run_with_a_clear_error(reference_store, small_traj, tmp_path):
    """SIGKILL of one of two workers: the replay exits 1 naming the store and --resume (it does not
    hang on the lost episode), and --resume completes the same dataset."""
    out = tmp_path / "dead_worker.zarr"
    cmd = [sys.executable, "-m", "fbi_data.cli", *replay_args(small_traj, out, "--workers", "2", "--batch-frames", "16")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    workers = []
    while time.time() < deadline and proc.poll() is None and len(workers) < 2:
        time.sleep(0.2)
        workers = _spawned_workers(proc.pid)
    assert len(workers) == 2, "the two workers never started"
    import os

    os.kill(workers[0], signal.SIGKILL)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("replay hung after a worker died")
    assert proc.returncode == 1
    assert "worker process died" in err.decode() and "--resume" in err.decode() and str(out) in err.decode()
    assert not open_dataset(out).complete
    assert cli_main(replay_args(small_traj, out, "--resume")) == 0
    _assert_same_store(out, reference_store)


def _broken_copy(src, dst, fn):
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        fn(f)
    return dst


def _unknown_object_without_model(f):
    """Without ``model_xml`` (and the MuJoCo state that needs it) an object name must resolve."""
    del f.attrs["model_xml"]
    for ep in f["data"].values():
        for key in ("qpos", "qvel", "ctrl"):
            if key in ep:
                del ep[key]
    f["data/episode_00001"].attrs["object"] = "unicorn"


@pytest.mark.parametrize(
    "mutation,needle",
    [
        (_unknown_object_without_model, ["episode_00001", "object", "unicorn"]),
        (lambda f: f["data/episode_00002/hand_qpos"].__setitem__((3, 1), np.inf), ["episode_00002", "hand_qpos"]),
        (
            lambda f: f.attrs.__setitem__(
                "joint_names", np.array([n.replace("FFJ3", "QQJ3") for n in f.attrs["joint_names"]], dtype=h5py.string_dtype())
            ),
            ["joint_names", "QQJ3"],
        ),
    ],
)
def test_bad_input_fails_before_any_work(small_traj, tmp_path, capsys, mutation, needle):
    bad = _broken_copy(small_traj, tmp_path / "bad.h5", mutation)
    out = tmp_path / "never.zarr"
    assert cli_main(replay_args(bad, out)) == 1
    err = capsys.readouterr().err
    assert "bad.h5" in err and all(n in err for n in needle), err
    assert "Traceback" not in err
    assert not out.exists()


def test_layout_for_another_hand_is_refused(small_traj, tmp_path):
    from fbi_data.replay import ReplayConfig, plan

    with pytest.raises(ReplayError, match="allegro|another hand|is for hand"):
        plan(ReplayConfig(traj=small_traj, out=tmp_path / "x.zarr", layout="allegro_558"))


def test_inspect_prints_summary_and_draws_a_frame(reference_store, tmp_path, capsys):
    png = tmp_path / "frame.png"
    assert cli_main(["inspect", str(reference_store), "--episode", "1", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "episodes: 3" in out and "tactile" in out
    assert png.stat().st_size > 20_000


def test_contact_on_the_simulated_collision_parts(tmp_path):
    """envpool's bowl: MuJoCo simulates its convex parts, which enclose the visual mesh by millimetres.
    Contact on the parts (the default) finds the touches MuJoCo made; on the visual mesh the hand
    hovers out of the barrier's reach. The geometry is recorded in the store's provenance."""
    from fbi_data.objects import list_objects

    if "bowl" not in list_objects():
        pytest.skip("envpool-assets-mujoco-large is not installed")
    traj = tmp_path / "bowl.h5"
    summary = rollout(RolloutConfig(object="bowl", episodes=1, steps=30, seed=1), traj, progress=False)
    assert summary["contact_fraction"] > 0.9  # MuJoCo: hand and bowl touch in (almost) every frame
    rates = {}
    for geometry in ("collision", "visual"):
        out = tmp_path / f"{geometry}.zarr"
        assert cli_main(replay_args(traj, out, "--contact-geometry", geometry)) == 0
        ds = open_dataset(out)
        assert ds.attrs["contact_geometry"] == geometry
        rates[geometry] = float(ds.get("tactile").any(axis=1).mean())
    assert rates["collision"] > 0.2 and rates["collision"] > 3 * rates["visual"], rates


def test_the_files_model_defines_the_object_the_camera_sees(tmp_path):
    """A rollout simulated with a 6 cm cube under a name the registry does not know: with
    ``model_xml`` the name is a label; contact and clouds (observed and goal) come from the model's
    object body, so every object point lies on the 6 cm cube, not on any registry object."""
    traj = tmp_path / "block.h5"
    rollout(RolloutConfig(object="cube(size=0.06)", episodes=1, steps=12, seed=5), traj, progress=False)
    with h5py.File(traj, "r+") as f:
        f["data/episode_00000"].attrs["object"] = "lab_block_7"
    from fbi_data.trajectory import validate_file

    assert validate_file(traj).ok
    out = tmp_path / "block.zarr"
    assert cli_main(replay_args(traj, out)) == 0
    ds = open_dataset(out)
    assert ds.attrs["object_geometry"] == "model_xml" and ds.attrs["contact_parts"] == "model_xml"
    ep = ds.episode(0)
    pose = ep["object_pose"].astype(np.float64)
    sel = ep["point_segment"] == 0
    assert sel.sum() > 100
    local = np.concatenate([(ep["point_cloud"][t][sel[t]] - pose[t, :3]) @ quat_to_matrix(pose[t, 3:])
                            for t in range(len(pose))])
    np.testing.assert_allclose(np.abs(local).max(axis=1), 0.03, atol=1e-5)  # on a face of the 6 cm cube
    with h5py.File(traj) as f:
        goal = f["data/episode_00000/goal_pose"][()]
    g = (ep["goal_point_cloud"][0].astype(np.float64) - goal[:3]) @ quat_to_matrix(goal[3:])
    np.testing.assert_allclose(np.abs(g).max(axis=1), 0.03, atol=1e-5)


def test_a_replay_store_verifies_and_quiet_keeps_stderr_empty(reference_store, small_traj, tmp_path, capsys):
    """--quiet: nothing on stderr, not even Warp's notice that this machine has no CUDA driver."""
    out = tmp_path / "quiet.zarr"
    r = subprocess.run([sys.executable, "-m", "fbi_data.cli", *replay_args(small_traj, out)], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert cli_main(["verify", str(out), "--quiet"]) == 0
    assert capsys.readouterr().out.startswith(f"{out}: ok, 3 episodes, 48 frames")


def _hold(store):
    """A process holding the writer lock of ``store`` (a toolkit store) until its stdin closes."""
    code = ("import sys, zarr; from fbi_data.dataset import DatasetWriter; "
            "attrs = dict(zarr.open_group(sys.argv[1], mode='r').attrs); "
            "w = DatasetWriter(sys.argv[1], attrs, resume=True); print('held', flush=True); sys.stdin.read()")
    proc = subprocess.Popen([sys.executable, "-c", code, str(store)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.mark.parametrize("mode", ["--overwrite", "--resume"])
def test_a_second_replay_into_a_store_being_written_is_refused(reference_store, small_traj, tmp_path, capsys, mode):
    out = tmp_path / "busy.zarr"
    shutil.copytree(reference_store, out)
    before = open_dataset(out).attrs
    proc = _hold(out)
    try:
        assert cli_main(replay_args(small_traj, out, mode)) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"another writer holds this store: pid {proc.pid}" in err
    finally:
        proc.communicate("", timeout=60)
    assert open_dataset(out).attrs["episode_names"] == before["episode_names"]


def test_overwrite_and_resume_refuse_a_store_the_toolkit_did_not_write(small_traj, tmp_path, capsys):
    out = tmp_path / "theirs.zarr"
    root = zarr.open_group(str(out), mode="w", zarr_format=2)
    root.create_array("weights", data=np.arange(4.0))
    root.attrs.update({"format": "diffusion_policy", "config": "x" * 3000})
    for mode in ("--overwrite", "--resume"):
        assert cli_main(replay_args(small_traj, out, mode)) == 1
        err = capsys.readouterr().err.strip()
        assert "not written by this toolkit" in err and str(out) in err and len(err) < 400
    np.testing.assert_array_equal(zarr.open_group(str(out), mode="r")["weights"][:], np.arange(4.0))


def test_unknown_hand_lists_the_known_ones(small_traj, tmp_path, capsys):
    out = tmp_path / "never.zarr"
    assert cli_main(replay_args(small_traj, out, "--hand", "no_such_hand")) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown hand 'no_such_hand'" in err and "shadow" in err and "allegro" in err
    assert not out.exists()


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_cuda_on_a_machine_without_it_is_refused_before_any_store(small_traj, tmp_path, capsys):
    out = tmp_path / "never.zarr"
    assert cli_main(replay_args(small_traj, out, "--device", "cuda")) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--device cuda" in err and "--device cpu" in err
    assert not out.exists()


def test_replay_into_a_read_only_folder_is_one_line(small_traj, read_only_dir, capsys):
    assert cli_main(replay_args(small_traj, read_only_dir / "s.zarr")) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(read_only_dir) in err


def test_inspect_png_adds_the_suffix_and_refuses_an_existing_file(reference_store, tmp_path, capsys):
    target = tmp_path / "adir"
    assert cli_main(["inspect", str(reference_store), "--png", str(target)]) == 0
    assert f"wrote {target}.png " in capsys.readouterr().out and (tmp_path / "adir.png").stat().st_size > 20_000
    assert cli_main(["inspect", str(reference_store), "--png", str(target)]) == 1
    assert "adir.png: already exists; pass --overwrite" in capsys.readouterr().err
    assert cli_main(["inspect", str(reference_store), "--png", str(target), "--overwrite"]) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["adir.png"]  # no temporary file left


def test_inspect_png_into_a_read_only_folder_is_one_line(reference_store, read_only_dir, capsys):
    assert cli_main(["inspect", str(reference_store), "--png", str(read_only_dir / "f.png")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(read_only_dir) in err and "Traceback" not in err


def test_inspect_into_a_closed_pipe_ends_quietly(reference_store):
    """``fbi-data inspect store | head -1``: the reader is gone before inspect prints."""
    r, w = os.pipe()
    os.close(r)
    proc = subprocess.run([sys.executable, "-m", "fbi_data.cli", "inspect", str(reference_store)], stdout=w,
                          stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(w)
    assert proc.returncode == 141 and proc.stderr == "", proc.stderr


def _renamed_copy(src, dst, prefix):
    """The episodes of ``src`` under new names (a corrective round's file), same header."""
    from fbi_data.trajectory import read_trajectory, write_trajectory

    header, episodes = read_trajectory(src)
    for i, ep in enumerate(episodes):
        ep.name = f"{prefix}_{i:03d}"
    return write_trajectory(dst, header, episodes)


def test_append_adds_another_files_episodes_with_the_same_frames(reference_store, small_traj, tmp_path, capsys):
    more = _renamed_copy(small_traj, tmp_path / "more.h5", "zz_round1")
    store = tmp_path / "grown.zarr"
    shutil.copytree(reference_store, store)
    alone = tmp_path / "alone.zarr"
    assert cli_main(replay_args(more, alone)) == 0
    assert cli_main(replay_args(more, store) + ["--append"]) == 0
    grown, ref, only = open_dataset(store), open_dataset(reference_store), open_dataset(alone)
    assert grown.complete and grown.num_episodes == 6
    assert list(grown.episode_names) == list(ref.episode_names) + [f"zz_round1_{i:03d}" for i in range(3)]
    assert grown.attrs["source_sha256"] == ref.attrs["source_sha256"]  # the store's own source stays
    assert [a["file"] for a in grown.attrs["appended"]] == [str(more.resolve())]
    for key in ("state", "keypoints", "tactile_force", "object_pose"):
        np.testing.assert_array_equal(grown.get(key)[:48], ref.get(key)[:])
        np.testing.assert_allclose(grown.get(key)[48:], only.get(key)[:], atol=1e-6)
    # a rerun finds every episode there and adds none
    assert cli_main(replay_args(more, store) + ["--append"]) == 0
    assert open_dataset(store).num_episodes == 6
    # other settings are refused, naming the field; a missing store too
    capsys.readouterr()
    assert cli_main(replay_args(more, store) + ["--append", "--points", "64"]) != 0
    assert "num_points" in capsys.readouterr().err
    assert cli_main(replay_args(more, tmp_path / "none.zarr") + ["--append"]) != 0
    assert "no store to append to" in capsys.readouterr().err


def test_resume_refuses_a_setting_that_changes_what_is_written(reference_store, small_traj, tmp_path, monkeypatch,
                                                               capsys):
    """Two episodes written, then --resume with another link-contact, vision, crop or sensor-model setting:
    refused naming the field (the store unchanged); the same settings finish the same store."""
    out = _interrupted_at_third(small_traj, tmp_path / "interrupted.zarr", monkeypatch)
    capsys.readouterr()
    attrs = dict(zarr.open_group(str(out), mode="r").attrs)
    for section, change, field in [
        ("link_contact", {"tolerance": 1e-4}, "link_contact.tolerance"),
        ("vision", {"seed": 5}, "vision.seed"),
        ("vision", {"crop_margin": 0.2}, "vision.crop_margin"),
        ("sensor", {"noise_std": 0.5}, "sensor_model.noise_std"),
    ]:
        config = tmp_path / "config.json"
        config.write_text(json.dumps({section: change}))
        assert cli_main(replay_args(small_traj, out, "--resume", "--config", str(config))) == 1
        err = capsys.readouterr().err
        assert "cannot resume, provenance differs" in err and f"{field}: store has " in err, err
        assert len(err.strip().splitlines()) == 1
        assert dict(zarr.open_group(str(out), mode="r").attrs) == attrs and open_dataset(out).num_episodes == 2
    config.write_text(json.dumps({"vision": {"frames_per_batch": 7}}))  # speed only: may differ
    assert cli_main(replay_args(small_traj, out, "--resume", "--config", str(config))) == 0
    _assert_same_store(out, reference_store)


@pytest.mark.parametrize("option", [
    ["--points", "100000000"],
    ["--camera", json.dumps({"width": 100000, "height": 100000, "fx": 1e5, "fy": 1e5, "cx": 5e4, "cy": 5e4})],
])
def test_a_camera_or_point_count_beyond_memory_is_one_line_before_the_store(small_traj, tmp_path, capsys, option):
    out = tmp_path / "s.zarr"
    code = cli_main(["replay", "--traj", str(small_traj), "--out", str(out), "--quiet", *option])
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert ("--points: must be in 1..65536" if option[0] == "--points" else "width: must be a pixel count in 1..4096") in err
    assert not out.exists()


def test_running_out_of_memory_is_one_line_and_the_store_says_incomplete(small_traj, tmp_path, monkeypatch, capsys):
    from fbi_data.replay import EpisodeReplayer

    def out_of_memory(self, ep, index):
        raise MemoryError

    monkeypatch.setattr(EpisodeReplayer, "replay", out_of_memory)
    out = tmp_path / "s.zarr"
    assert cli_main(replay_args(small_traj, out, "--batch-frames", "1")) == 1  # one episode at a time: replay()
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "out of memory" in err and "Traceback" not in err
    assert not open_dataset(out).complete  # nothing that looks complete; --resume continues it
