"""A real writer process killed with SIGKILL mid-episode, then resumed: no loss, same store."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from fbi_data.dataset import DatasetWriter, open_dataset

NUM_EPISODES = 6
LENGTH = 150
#: Episode 3 is long (about 0.3 s to write), so the kill surely lands inside it.
LONG = 2000

# The child writes episodes and says when each one starts, so the parent can
# kill it while an episode's arrays are being written.
CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from fbi_data.dataset import DatasetWriter

    def episode(i):
        rng = np.random.default_rng(i)
        n = %(long)d if i == 3 else %(length)d
        return {"point_cloud": rng.normal(size=(n, 1024, 3)).astype(np.float32),
                "tactile": rng.integers(0, 2, size=(n, 456)).astype(np.uint8)}

    path, resume = sys.argv[1], sys.argv[2] == "resume"
    with DatasetWriter(path, {"layout_hash": "h", "source_sha256": "s"}, resume=resume) as writer:
        done = set(writer.episode_names)
        for i in range(%(num)d):
            if f"ep{i}" in done:
                continue
            print(f"begin {i}", flush=True)
            writer.write_episode(f"ep{i}", episode(i))
    """
) % {"length": LENGTH, "long": LONG, "num": NUM_EPISODES}


def episode(i):
    rng = np.random.default_rng(i)
    n = LONG if i == 3 else LENGTH
    return {"point_cloud": rng.normal(size=(n, 1024, 3)).astype(np.float32),
            "tactile": rng.integers(0, 2, size=(n, 456)).astype(np.uint8)}


def test_sigkill_mid_write_then_resume_equals_uninterrupted(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    killed = tmp_path / "killed.zarr"
    proc = subprocess.Popen([sys.executable, str(script), str(killed), "new"], stdout=subprocess.PIPE, text=True)
    meta = killed / "data" / "point_cloud" / ".zarray"
    for line in proc.stdout:
        if line.strip() == "begin 3":
            break
    # Wait until episode 3 has grown the first array (its frames are being
    # compressed and written now, the commit is still ahead), then kill.
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if json.loads(meta.read_text())["shape"][0] > 3 * LENGTH:
                break
        except (OSError, ValueError):
            pass
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL

    partial = open_dataset(killed)
    assert not partial.complete
    assert partial.episode_names == ["ep0", "ep1", "ep2"]  # nothing committed after the kill point
    assert partial.array("point_cloud").shape[0] == 3 * LENGTH + LONG  # garbage of the interrupted episode
    assert partial.get("point_cloud").shape[0] == 3 * LENGTH  # hidden by the reader
    for i in range(3):
        np.testing.assert_array_equal(partial.episode(i)["point_cloud"], episode(i)["point_cloud"])

    done = subprocess.run([sys.executable, str(script), str(killed), "resume"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["begin", "3", "begin", "4", "begin", "5"]

    clean = tmp_path / "clean.zarr"
    with DatasetWriter(clean, {"layout_hash": "h", "source_sha256": "s"}) as writer:
        for i in range(NUM_EPISODES):
            writer.write_episode(f"ep{i}", episode(i))
    a, b = open_dataset(killed), open_dataset(clean)
    assert a.complete and a.episode_names == b.episode_names
    np.testing.assert_array_equal(a.episode_ends, b.episode_ends)
    for key in b.keys:
        assert a.array(key).shape == b.array(key).shape
        np.testing.assert_array_equal(a.array(key)[:], b.array(key)[:])
