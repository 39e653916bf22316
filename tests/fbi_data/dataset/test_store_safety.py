"""A store is never lost or silently wrong: one writer at a time (real processes), --overwrite only of
the toolkit's own stores, a killed store consistent for readers that know nothing of the toolkit."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import zarr

from fbi_data.dataset import DatasetError, DatasetWriter, open_dataset
from fbi_data.dataset.lock import LOCK_NAME, writer_holding

ATTRS = {"hand": "shadow", "layout_hash": "h", "source_sha256": "s"}

# Holds a writer on argv[1] after one episode and waits: "held" on stdout says the lock is taken.
HOLDER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from fbi_data.dataset import DatasetWriter
    w = DatasetWriter(sys.argv[1], %r, resume=True)
    if not w.episode_names:
        w.write_episode("a0", {"x": np.ones((10, 3), np.float32)})
    print("held", flush=True)
    sys.stdin.readline()
    w.finalize()
    """
) % ATTRS


def _holder(tmp_path, store):
    script = tmp_path / "holder.py"
    script.write_text(HOLDER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, str(script), str(store)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True, env=env)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    store = tmp_path / "s.zarr"
    proc = _holder(tmp_path, store)
    try:
        for kwargs in ({"overwrite": True}, {"resume": True}):
            with pytest.raises(DatasetError) as exc:
                DatasetWriter(store, ATTRS, **kwargs)
            msg = str(exc.value)
            assert f"pid {proc.pid}" in msg and socket.gethostname() in msg and "writing since" in msg, msg
            assert "\n" not in msg
        assert f"pid {proc.pid}" in writer_holding(store)
        from fbi_data.inspect import format_summary

        assert f"INCOMPLETE (being written now by pid {proc.pid}" in format_summary(store)
        assert open_dataset(store).episode_names == ["a0"]  # the refused overwrite deleted nothing
    finally:
        proc.communicate("done\n", timeout=60)
    assert proc.returncode == 0 and writer_holding(store) is None
    assert open_dataset(store).complete


def test_the_lock_of_a_killed_writer_is_taken_over(tmp_path):
    store = tmp_path / "s.zarr"
    proc = _holder(tmp_path, store)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert writer_holding(store) is None  # the kernel released it with the process
    with DatasetWriter(store, ATTRS, resume=True) as w:
        assert w.episode_names == ["a0"]
        record = json.loads((store / LOCK_NAME).read_text())
        assert record["pid"] == os.getpid() and record["host"] == socket.gethostname()
        w.write_episode("a1", {"x": np.zeros((5, 3), np.float32)})
    assert open_dataset(store).episode_names == ["a0", "a1"]


def test_overwrite_refuses_a_zarr_store_the_toolkit_did_not_write(tmp_path):
    foreign = tmp_path / "theirs.zarr"
    root = zarr.open_group(str(foreign), mode="w", zarr_format=2)
    root.create_array("weights", data=np.arange(5.0))
    for kwargs in ({"overwrite": True}, {"resume": True}):
        with pytest.raises(DatasetError, match=r"theirs.zarr: is a Zarr store not written by this toolkit.*is None"):
            DatasetWriter(foreign, ATTRS, **kwargs)
    np.testing.assert_array_equal(zarr.open_group(str(foreign), mode="r")["weights"][:], np.arange(5.0))
    assert not (foreign / LOCK_NAME).exists()
    # resume into a foreign store: a short line, not every attribute of the store
    root.attrs.update({"format": "other", "blob": "x" * 3000})
    with pytest.raises(DatasetError) as exc:
        DatasetWriter(foreign, ATTRS, resume=True)
    assert len(str(exc.value)) < 300


def test_overwrite_refuses_a_toolkit_store_holding_other_files(tmp_path):
    store = tmp_path / "s.zarr"
    with DatasetWriter(store, ATTRS) as w:
        w.write_episode("a0", {"x": np.ones((10, 3), np.float32)})
    (store / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="notes.txt.*refusing to delete"):
        DatasetWriter(store, ATTRS, overwrite=True)
    assert open_dataset(store).episode_names == ["a0"] and (store / "notes.txt").exists()
    (store / "notes.txt").unlink()
    with DatasetWriter(store, ATTRS, overwrite=True) as w:
        w.write_episode("b0", {"x": np.ones((4, 3), np.float32)})
    assert open_dataset(store).episode_names == ["b0"]


# A reader that knows nothing of the toolkit (diffusion_policy's ReplayBuffer convention).
PLAIN_READER = textwrap.dedent(
    """
    import sys, json
    import numpy as np
    import zarr
    root = zarr.open(sys.argv[1], mode="r")
    ends = np.asarray(root["meta/episode_ends"][:])
    lengths = {k: int(v.shape[0]) for k, v in root["data"].arrays()}
    print(json.dumps({"ends": ends.tolist(), "lengths": lengths}))
    """
)


def _plain_view(python, store, tmp_path):
    script = tmp_path / "plain.py"
    script.write_text(PLAIN_READER)
    out = subprocess.run([python, str(script), str(store)], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _assert_consistent(view, committed):
    ends = np.asarray(view["ends"])
    assert ends.tolist() == committed
    assert (np.diff(ends, prepend=0) > 0).all()
    assert all(n >= ends[-1] for n in view["lengths"].values())


def _killed_at_the_commit_point(store, monkeypatch, zarr_format):
    """Three groups committed, then the process dies while it writes episode_ends for the fourth."""
    w = DatasetWriter(store, ATTRS, zarr_format=zarr_format)
    w.write_episodes([("a0", {"x": np.ones((10, 3), np.float32)}), ("a1", {"x": np.ones((5, 3), np.float32)})])
    w.write_episode("a2", {"x": np.ones((7, 3), np.float32)})
    real = zarr.Array.__setitem__

    def killed_writing_ends(arr, key, value):
        if arr.path == "meta/episode_ends":
            raise KeyboardInterrupt("killed")
        return real(arr, key, value)

    monkeypatch.setattr(zarr.Array, "__setitem__", killed_writing_ends)
    with pytest.raises(KeyboardInterrupt):
        w.write_episode("a3", {"x": np.ones((9, 3), np.float32)})
    monkeypatch.undo()
    w.close()


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_a_store_killed_at_the_commit_point_shows_only_committed_episodes(tmp_path, monkeypatch, zarr_format):
    """Every reader, also one that knows nothing of the toolkit, sees the committed groups and nothing
    of the one being committed."""
    store = tmp_path / "s.zarr"
    _killed_at_the_commit_point(store, monkeypatch, zarr_format)
    _assert_consistent(_plain_view(sys.executable, store, tmp_path), [10, 15, 22])
    assert open_dataset(store).episode_names == ["a0", "a1", "a2"] and open_dataset(store).cheap_problems() == []


def test_a_killed_store_reads_consistently_in_zarr2(tmp_path, monkeypatch, zarr2_python):
    store = tmp_path / "s.zarr"
    _killed_at_the_commit_point(store, monkeypatch, 2)
    view = _plain_view(zarr2_python, store, tmp_path)
    _assert_consistent(view, [10, 15, 22])
    assert view["lengths"] == {"x": 31}  # the frames of the uncommitted group, after the last end

    between = tmp_path / "between.zarr"
    w = DatasetWriter(between, ATTRS)
    w.write_episode("a0", {"x": np.ones((10, 3), np.float32)})
    w.write_episode("a1", {"x": np.ones((5, 3), np.float32)})
    w.close()  # killed between two groups: diffusion_policy's ReplayBuffer asserts this equality
    assert _plain_view(zarr2_python, between, tmp_path) == {"ends": [10, 15], "lengths": {"x": 15}}


def test_a_closed_writer_refuses_to_write(tmp_path):
    w = DatasetWriter(tmp_path / "s.zarr", ATTRS)
    w.close()
    with pytest.raises(DatasetError, match="closed"):
        w.write_episode("a0", {"x": np.ones((3, 3), np.float32)})


def test_a_store_cut_off_while_being_created_is_created_again(tmp_path):
    """Killed before its attributes (a bare group beside the lock file) or before its arrays (the
    attributes only): neither is refused as foreign, both are created again."""
    bare = tmp_path / "bare.zarr"
    zarr.open_group(str(bare), mode="w", zarr_format=2)
    (bare / LOCK_NAME).write_text("")
    with DatasetWriter(bare, ATTRS, overwrite=True) as w:
        w.write_episode("a0", {"x": np.ones((3, 3), np.float32)})
    assert open_dataset(bare).episode_names == ["a0"]
    started = tmp_path / "started.zarr"
    root = zarr.open_group(str(started), mode="w", zarr_format=2)
    root.attrs.update({**ATTRS, "format": "fbi-dataset", "format_version": 3, "episode_names": [], "complete": False})
    with DatasetWriter(started, ATTRS, resume=True) as w:
        w.write_episode("a0", {"x": np.ones((3, 3), np.float32)})
    assert open_dataset(started).episode_names == ["a0"] and open_dataset(started).complete


@pytest.mark.parametrize("resume", [False, True])
def test_a_symlinked_lock_file_is_refused_and_its_target_kept(tmp_path, resume):
    store = tmp_path / "s.zarr"
    if resume:
        with DatasetWriter(store, ATTRS) as w:
            w.write_episode("a0", {"x": np.ones((3, 3), np.float32)})
    else:
        store.mkdir()
    precious = tmp_path / "thesis.tex"
    precious.write_text("years of work")
    (store / LOCK_NAME).symlink_to(precious)
    with pytest.raises(DatasetError) as info:
        DatasetWriter(store, ATTRS, resume=resume)
    assert str(info.value).startswith(f"{store / LOCK_NAME}: is a symbolic link") and "\n" not in str(info.value)
    assert precious.read_text() == "years of work" and (store / LOCK_NAME).is_symlink()
    assert writer_holding(store) is None


def test_a_finished_store_holds_no_lock_file_and_lists_without_warnings(tmp_path, recwarn):
    store = tmp_path / "s.zarr"
    with DatasetWriter(store, ATTRS, zarr_format=3) as w:
        w.write_episode("a0", {"x": np.ones((3, 3), np.float32)})
        assert (store / LOCK_NAME).is_file()  # held while writing
    assert not (store / LOCK_NAME).exists()
    members = dict(zarr.open_group(str(store), mode="r").members(max_depth=None))
    assert "data/x" in members
    assert not [w for w in recwarn if "not recognized" in str(w.message)], [str(w.message) for w in recwarn]


@pytest.mark.parametrize("zarr_format", [2, 3])
@pytest.mark.parametrize("planted", ["data/notes.txt", "meta/notes.txt", "data/x/notes.txt",
                                     "data/theirs.zarr/.zgroup", "data/x/c/0/notes.txt"])
def test_overwrite_refuses_a_foreign_file_anywhere_in_the_store(tmp_path, zarr_format, planted):
    store = tmp_path / "s.zarr"
    with DatasetWriter(store, ATTRS, zarr_format=zarr_format, chunk_frames=4) as w:
        w.write_episode("a0", {"x": np.ones((10, 3), np.float32)})
    if planted.startswith("data/x/c/") and zarr_format == 2:
        planted = "data/x/0.0.notes"  # zarr 2 keeps chunk files flat in the array's folder
    (store / planted).parent.mkdir(parents=True, exist_ok=True)
    mine = '{"zarr_format": 2}' if planted.endswith(".zgroup") else "mine"  # a whole store of theirs, nested
    (store / planted).write_text(mine)
    with pytest.raises(DatasetError) as info:
        DatasetWriter(store, ATTRS, zarr_format=zarr_format, overwrite=True)
    top = planted.split("/")[:2] if planted.startswith("data/theirs") else planted.split("/")
    assert f"({'/'.join(top)})" in str(info.value) and "refusing to delete it" in str(info.value)
    assert (store / planted).read_text() == mine and open_dataset(store).episode_names == ["a0"]
    (store / planted).unlink()
    if planted.startswith("data/theirs"):
        (store / planted).parent.rmdir()
    with DatasetWriter(store, ATTRS, zarr_format=zarr_format, overwrite=True) as w:  # the store alone: deleted
        w.write_episode("b0", {"x": np.ones((4, 3), np.float32)})
    assert open_dataset(store).episode_names == ["b0"]


def test_a_store_path_that_is_a_dangling_symlink_is_one_clear_line(tmp_path):
    store = tmp_path / "s.zarr"
    store.symlink_to(tmp_path / "gone.zarr")
    with pytest.raises(DatasetError, match=r"s.zarr: is a symbolic link to .*gone.zarr, which does not exist"):
        DatasetWriter(store, ATTRS)
    assert store.is_symlink() and not (tmp_path / "gone.zarr").exists()
