"""Round trip of the fbi-rl format and every validation error class, on crafted files."""

import subprocess
import sys

import h5py
import numpy as np
import pytest

from fbi_data.hands import get_hand
from fbi_data.trajectory import Episode, TrajectoryHeader, read_trajectory, validate_file, write_trajectory
from fbi_data.trajectory.io import TrajectoryFormatError, TrajectoryReader


@pytest.fixture(scope="module")
def shadow_joints():
    return get_hand("shadow").joint_names


def _episode(name="ep0", T=5, J=24, obj="cube", seed=0):
    rng = np.random.default_rng(seed)
    pose = np.zeros((T, 7))
    pose[:, :3] = rng.normal(size=(T, 3)) * 0.01 + [1, 0.87, 0.17]
    pose[:, 3] = 1.0
    return Episode(
        name=name,
        object=obj,
        hand_qpos=rng.uniform(0, 0.3, size=(T, J)),
        object_pose=pose,
        actions=rng.normal(size=(T, 20)),
        goal_pose=pose[0].copy(),
        rewards=rng.normal(size=T),
        step_success=np.zeros(T, bool),
        success=True,
    )


def _write(path, shadow_joints, episodes=None, **header):
    h = TrajectoryHeader(hand=header.pop("hand", "shadow"), control_hz=25.0, joint_names=list(shadow_joints), **header)
    write_trajectory(path, h, episodes or [_episode()])
    return path


def test_round_trip_preserves_every_field(tmp_path, shadow_joints):
    eps = [_episode("b", seed=1), _episode("a", seed=2)]
    path = _write(tmp_path / "t.h5", shadow_joints, eps)
    header, back = read_trajectory(path)
    assert header.joint_names == list(shadow_joints) and header.control_hz == 25.0
    assert [e.name for e in back] == ["a", "b"]  # replayed in sorted order
    for orig in eps:
        got = next(e for e in back if e.name == orig.name)
        for f in ("hand_qpos", "object_pose", "actions", "goal_pose", "rewards", "step_success"):
            np.testing.assert_array_equal(getattr(got, f), getattr(orig, f))
        assert got.success is True and got.object == "cube" and got.object_scale == 1.0
        assert got.qpos is None and got.hand_root is None
    assert validate_file(path).ok


def test_goal_pose_per_frame_broadcasts():
    ep = _episode(T=4)
    assert ep.goal_pose_per_frame().shape == (4, 7)


def test_rollout_file_is_valid_and_summarised(rollout_file):
    path, _ = rollout_file
    report = validate_file(path)
    assert report.ok, report.format()
    s = report.summary
    assert s["episodes"] == 2 and s["frames"] == 80 and s["model_xml"]
    assert set(s["optional_fields"]) >= {"qpos", "qvel", "ctrl", "actions", "goal_pose"}


def _declare_frames(f, T):
    """Episode ep0 declaring ``T`` frames in a file of a few kB (chunked, nothing written: HDF5's fill value)."""
    for name, width in (("hand_qpos", 24), ("object_pose", 7)):
        del f[f"data/ep0/{name}"]
        f["data/ep0"].create_dataset(name, shape=(T, width), dtype="f8", chunks=(1024, width))
    for name in ("actions", "rewards", "success"):
        del f[f"data/ep0/{name}"]


def _kinds(report):
    return {p.kind for p in report.problems}


def _mutate(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)
    return validate_file(path)


@pytest.mark.parametrize(
    "kind,mutation",
    [
        ("wrong-format", lambda f: f.attrs.__setitem__("format", "robomimic")),
        ("wrong-version", lambda f: f.attrs.__setitem__("format_version", 2)),
        ("missing-attribute", lambda f: f.attrs.__delitem__("control_hz")),
        ("bad-value", lambda f: f.attrs.__setitem__("control_hz", -5.0)),
        ("unknown-hand", lambda f: f.attrs.__setitem__("hand", "octopus")),
        ("unknown-joint", lambda f: f.attrs.__setitem__("joint_names", np.array(["robot0:WRJ1"] * 23 + ["robot0:XXJ9"], dtype=h5py.string_dtype()))),
        ("missing-group", lambda f: f.__delitem__("data")),
        ("no-episodes", lambda f: f["data"].__delitem__("ep0")),
        ("missing-field", lambda f: f["data/ep0"].__delitem__("object_pose")),
        ("missing-attribute", lambda f: f["data/ep0"].attrs.__delitem__("object")),
        ("unknown-object", lambda f: f["data/ep0"].attrs.__setitem__("object", "unicorn")),
        ("misshapen", lambda f: (f["data/ep0"].__delitem__("object_pose"), f["data/ep0"].create_dataset("object_pose", data=np.zeros((5, 6))))),
        ("misshapen", lambda f: (f["data/ep0"].__delitem__("hand_qpos"), f["data/ep0"].create_dataset("hand_qpos", data=np.zeros((5, 20))))),
        ("misshapen", lambda f: (f["data/ep0"].__delitem__("rewards"), f["data/ep0"].create_dataset("rewards", data=np.zeros(3)))),
        ("non-finite", lambda f: f["data/ep0/hand_qpos"].__setitem__((2, 3), np.nan)),
        ("quaternion-norm", lambda f: f["data/ep0/object_pose"].__setitem__((1, 3), 0.5)),
        ("state-without-model", lambda f: f["data/ep0"].create_dataset("qpos", data=np.zeros((5, 31)))),
        ("bad-model", lambda f: f.attrs.__setitem__("model_xml", "<mujoco><worldbody><geom type='nonsense'/></worldbody></mujoco>")),
        ("empty-episode", lambda f: (f["data/ep0"].__delitem__("hand_qpos"), f["data/ep0"].create_dataset("hand_qpos", data=np.zeros((0, 24))))),
        ("bad-value", lambda f: f["data/ep0"].attrs.__setitem__("object_scale", 0.0)),
        ("duplicate-joint", lambda f: f.attrs.__setitem__("joint_names", np.array(["robot0:WRJ1"] * 24, dtype=h5py.string_dtype()))),
        ("bad-dtype", lambda f: (f["data/ep0"].__delitem__("rewards"), f["data/ep0"].create_dataset("rewards", data=np.array(["x"] * 5, dtype=h5py.string_dtype())))),
        ("not-a-group", lambda f: f["data"].create_dataset("stray", data=np.zeros(3))),
        ("implausible", lambda f: f["data/ep0/object_pose"].__setitem__((2, 0), 1e30)),
        ("implausible", lambda f: f["data/ep0/hand_qpos"].__setitem__((1, 2), 1e30)),
        ("implausible", lambda f: f["data/ep0/goal_pose"].__setitem__(1, -1e30)),
        ("too-long", lambda f: _declare_frames(f, 300_000_000)),
    ],
)
def test_each_validation_error_is_reported_with_episode_and_field(tmp_path, shadow_joints, kind, mutation):
    path = _write(tmp_path / "bad.h5", shadow_joints)
    report = _mutate(path, mutation)
    assert not report.ok
    assert kind in _kinds(report), report.format()
    text = report.format()
    assert str(path) in text
    per_episode = [p for p in report.problems if p.kind == kind and p.episode]
    for p in per_episode:
        assert f"episode '{p.episode}'" in str(p) and f"field '{p.field}'" in str(p)


def test_not_hdf5_and_missing_file(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    assert "not-hdf5" in _kinds(validate_file(junk))
    assert "missing-file" in _kinds(validate_file(tmp_path / "nope.h5"))
    with pytest.raises(TrajectoryFormatError, match="junk.h5"):
        TrajectoryReader(junk)


def test_reader_error_names_file_episode_and_field(tmp_path, shadow_joints):
    path = _write(tmp_path / "r.h5", shadow_joints)
    with h5py.File(path, "a") as f:
        del f["data/ep0/object_pose"]
    with TrajectoryReader(path) as r, pytest.raises(TrajectoryFormatError) as exc:
        r.load_episode("ep0")
    msg = str(exc.value)
    assert "r.h5" in msg and "ep0" in msg and "object_pose" in msg


def test_validate_cli_exit_codes(tmp_path, shadow_joints):
    good = _write(tmp_path / "g.h5", shadow_joints)
    ok = subprocess.run([sys.executable, "-m", "fbi_data.cli", "validate", str(good)], capture_output=True, text=True)
    assert ok.returncode == 0 and "valid fbi-rl v1" in ok.stdout and "episodes: 1" in ok.stdout
    with h5py.File(good, "a") as f:
        f["data/ep0/object_pose"][0, 3] = 7.0
    bad = subprocess.run([sys.executable, "-m", "fbi_data.cli", "validate", str(good)], capture_output=True, text=True)
    assert bad.returncode == 1
    assert "episode 'ep0', field 'object_pose'" in bad.stderr and "Traceback" not in bad.stderr


def test_a_file_declaring_300_million_frames_is_one_line_in_validate_and_replay(tmp_path, shadow_joints):
    path = _write(tmp_path / "huge.h5", shadow_joints)
    with h5py.File(path, "a") as f:
        _declare_frames(f, 300_000_000)
    assert path.stat().st_size < 1_000_000
    for argv in (["validate", str(path)], ["replay", "--traj", str(path), "--out", str(tmp_path / "s.zarr"), "--quiet"]):
        r = subprocess.run([sys.executable, "-m", "fbi_data.cli", *argv], capture_output=True, text=True, timeout=300)
        assert r.returncode == 1 and "Traceback" not in r.stderr and "MemoryError" not in r.stderr, r.stderr[-2000:]
        assert "episode 'ep0', field 'hand_qpos': declares 300,000,000 frames" in r.stderr
    assert not (tmp_path / "s.zarr").exists()


def test_reader_processes_give_the_report_made_without_them(tmp_path, shadow_joints):
    """The episodes checked by a pool of spawned processes, several tasks of them: the same problems in the
    same order, the same summary and per-episode facts as the check in this process."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from fbi_data.trajectory.validate import EPISODES_PER_TASK

    n = 2 * EPISODES_PER_TASK + 5
    eps = [_episode(f"ep{i:02d}", T=3 + i % 4, seed=i, obj="sphere" if i % 5 == 0 else "cube") for i in range(n)]
    path = _write(tmp_path / "many.h5", shadow_joints, eps)

    def spoil(f):
        f["data/ep03/hand_qpos"][1, 2] = np.nan
        del f["data/ep17/object_pose"]
        f["data/ep20/object_pose"][0, 3] = 2.0
        f["data/ep29"].attrs["object"] = "no_such_object"
        del f["data/ep36"].attrs["object"]
        f["data"].create_dataset("ep40", data=np.zeros(3))  # not a group

    _mutate(path, spoil)
    here = validate_file(path)
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        pooled = validate_file(path, pool=pool)
    assert [str(p) for p in pooled.problems] == [str(p) for p in here.problems]
    assert _kinds(here) == {"non-finite", "missing-field", "quaternion-norm", "unknown-object", "missing-attribute",
                            "not-a-group"}
    assert pooled.summary == here.summary and pooled.episodes == here.episodes
    assert here.episodes["ep05"].object == "sphere" and here.episodes["ep06"].frames == 5
