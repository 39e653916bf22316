"""Replay on a real local Ray cluster (no mocks): the same store as one worker, a killed task retried,
a killed driver resumed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from fbi_data.cli import main as cli_main
from fbi_data.dataset import open_dataset
from fbi_data.sim.rollout import RolloutConfig, rollout
from tests.fbi_data.conftest import replay_args


@pytest.fixture(scope="module")
def traj(tmp_path_factory):
    path = tmp_path_factory.mktemp("ray_traj") / "four.h5"
    rollout(RolloutConfig(object="cube", episodes=4, steps=12, seed=11), path, progress=False)
    return path


@pytest.fixture(scope="module")
def one_worker_store(traj, tmp_path_factory):
    """In this process, the four episodes in one batch; the Ray runs below give each episode a task."""
    out = tmp_path_factory.mktemp("ray_ref") / "ref.zarr"
    assert cli_main(replay_args(traj, out)) == 0
    return out


def _assert_same_store(path, reference):
    got, want = open_dataset(path), open_dataset(reference)
    assert got.complete and got.keys == want.keys
    assert list(got.attrs["episode_names"]) == list(want.attrs["episode_names"])
    np.testing.assert_array_equal(got.episode_ends, want.episode_ends)
    for key in want.keys:
        np.testing.assert_array_equal(got.get(key), want.get(key), err_msg=key)


def test_ray_tasks_write_the_one_worker_store(local_ray, traj, one_worker_store, tmp_path):
    out = tmp_path / "ray.zarr"
    assert cli_main(replay_args(traj, out, "--executor", "ray", "--batch-frames", "12")) == 0  # the Ray this process joined
    _assert_same_store(out, one_worker_store)


def _ray_task_pids() -> list[int]:
    """PIDs of Ray workers running replay's task now (Ray titles a busy worker ``ray::<function>``)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "cmdline").read_bytes().startswith(b"ray::_ray_call"):
                pids.append(int(proc.name))
        except OSError:  # exited meanwhile
            pass
    return pids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds Ray's workers through /proc")
def test_a_task_killed_mid_episode_is_retried(local_ray, traj, one_worker_store, tmp_path):
    """SIGKILL of the worker running an episode: Ray runs the task again, and the store is unchanged."""
    out = tmp_path / "retried.zarr"
    result = {}
    run = threading.Thread(target=lambda: result.update(code=cli_main(replay_args(traj, out, "--executor", "ray", "--batch-frames", "12"))))
    run.start()
    killed = None
    deadline = time.time() + 120
    while killed is None and run.is_alive() and time.time() < deadline:
        pids = _ray_task_pids()
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            killed = pids[0]
        time.sleep(0.005)
    run.join(timeout=300)
    assert killed is not None, "no Ray task was seen running"
    assert not Path(f"/proc/{killed}").exists()
    assert result.get("code") == 0
    _assert_same_store(out, one_worker_store)


def test_a_killed_driver_leaves_a_store_that_resume_completes(local_ray, traj, one_worker_store, tmp_path):
    out = tmp_path / "driver_killed.zarr"
    cmd = [sys.executable, "-m", "fbi_data.cli",
           *replay_args(traj, out, "--executor", "ray", "--batch-frames", "12", "--ray-address", local_ray, "--write-frames", "1")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        try:  # the first end written commits episode 0
            if zarr.open_group(str(out), mode="r")["meta/episode_ends"][0] > 0:
                break
        except Exception:  # store or ends not created yet
            pass
        time.sleep(0.01)
    assert proc.poll() is None, "replay finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    ds = open_dataset(out)
    assert not ds.complete and 1 <= ds.num_episodes < 4
    assert cli_main(replay_args(traj, out, "--executor", "ray", "--batch-frames", "12", "--resume")) == 0
    _assert_same_store(out, one_worker_store)


def test_ray_missing_or_misused_is_one_clear_line(local_ray, traj, tmp_path, capsys, monkeypatch):
    assert cli_main(replay_args(traj, tmp_path / "g.zarr", "--executor", "ray", "--device", "cuda")) == 1
    err = capsys.readouterr().err
    assert "has no GPU" in err and len(err.strip().splitlines()) == 1  # the local Ray has 2 CPUs, no GPU
    assert cli_main(replay_args(traj, tmp_path / "w.zarr", "--executor", "ray", "--workers", "2")) == 1
    assert "workers is for the process executor" in capsys.readouterr().err
    assert cli_main(replay_args(traj, tmp_path / "a.zarr", "--ray-address", "127.0.0.1:6379")) == 1
    assert "needs executor 'ray'" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    assert cli_main(replay_args(traj, tmp_path / "none.zarr", "--executor", "ray")) == 1
    err = capsys.readouterr().err
    assert "fbi-toolkit[ray]" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "none.zarr").exists()  # refused before the store is made
