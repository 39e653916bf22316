"""Commands that write files refuse an existing one unless --overwrite, leave no half file when killed,
and end every bad argument or path in one line before the heavy imports."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import time

import h5py
import pytest

from fbi_data.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _one_line_error(capsys, code, expected_code=1):
    err = capsys.readouterr().err.strip()
    assert code == expected_code, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_rollout_refuses_an_existing_file_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "rl.h5"
    out.write_bytes(b"someone's data")
    args = ["rollout", "--episodes", "1", "--steps", "5", "--quiet", "--out", str(out)]
    err = _one_line_error(capsys, main(args))
    assert f"{out}: already exists; pass --overwrite" in err and out.read_bytes() == b"someone's data"
    assert main([*args, "--overwrite"]) == 0
    assert out.read_bytes()[:8] == b"\x89HDF\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rl.h5"]  # no temporary file left


def test_rollout_into_a_directory_or_a_read_only_folder_is_one_line(tmp_path, read_only_dir, capsys):
    err = _one_line_error(capsys, main(["rollout", "--episodes", "1", "--steps", "5", "--out", str(tmp_path)]))
    assert f"{tmp_path}: is a directory" in err
    err = _one_line_error(capsys, main(["rollout", "--episodes", "1", "--steps", "5", "--quiet",
                                        "--out", str(read_only_dir / "rl.h5")]))
    assert str(read_only_dir) in err


def test_a_killed_rollout_leaves_no_file_under_its_name(tmp_path):
    out = tmp_path / "rl.h5"
    proc = subprocess.Popen([sys.executable, "-m", "fbi_data.cli", "rollout", "--episodes", "200", "--steps", "50",
                             "--quiet", "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not any(p.name.endswith(".partial.h5") for p in tmp_path.iterdir()):
        time.sleep(0.05)
    assert proc.poll() is None, "the rollout ended before it could be killed"
    time.sleep(0.5)  # some episodes into the temporary file
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists()
    # the next rollout to that name removes what the killed one left, and only that
    live = tmp_path / f".rl.{socket.gethostname()}-{os.getppid()}.partial.h5"  # a running command's (our parent)
    live.write_bytes(b"in progress")
    mine = tmp_path / ".rl.notes.partial.h5"
    mine.write_bytes(b"mine")
    assert main(["rollout", "--episodes", "1", "--steps", "5", "--quiet", "--out", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, live.name, mine.name])


def test_layout_generate_refuses_an_existing_file_unless_overwrite(tmp_path, capsys):
    spec = os.path.join(ROOT, "keypoint_layouts", "specs", "shadow_456.spec.json")
    out = tmp_path / "mine.json"
    out.write_text("{}")
    err = _one_line_error(capsys, main(["layout", "generate", spec, "-o", str(out)]))
    assert "mine.json: already exists; pass --overwrite" in err and out.read_text() == "{}"


def test_layout_edit_refuses_to_save_over_another_file(tmp_path, capsys):
    out = tmp_path / "other.json"
    out.write_text("{}")
    err = _one_line_error(capsys, main(["layout", "edit", "shadow_sensor_148", "--out", str(out)]))
    assert "other.json: already exists; pass --overwrite" in err and out.read_text() == "{}"


def test_layout_validate_and_render_paths(tmp_path, read_only_dir, capsys):
    code = main(["layout", "validate", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1 and f"{tmp_path}: is a directory" in err and "Traceback" not in err
    err = _one_line_error(capsys, main(["layout", "render", "shadow_sensor_148", "--png",
                                        str(read_only_dir / "l.png")]))
    assert str(read_only_dir) in err


def test_validate_a_directory(tmp_path, capsys):
    code = main(["validate", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1 and "is a directory" in err and "HDF5" not in err


@pytest.mark.parametrize("argv, needle", [
    (["replay", "--traj", "t.h5", "--out", "s.zarr", "--workers", "0"], "argument --workers: must be >= 1, got 0"),
    (["replay", "--traj", "t.h5", "--out", "s.zarr", "--write-frames", "-3"], "argument --write-frames: must be >= 1"),
    (["replay", "--traj", "t.h5", "--out", "s.zarr", "--device", "gpu"], "argument --device: expected cpu, cuda"),
    (["rollout", "--out", "x.h5", "--episodes", "0"], "argument --episodes: must be >= 1"),
])
def test_argument_errors_name_the_option_before_heavy_imports(argv, needle):
    code = ("import sys\nfrom fbi_data.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n"
            "    print(e.code, 'torch' in sys.modules, 'warp' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120, check=False)
    assert r.stdout.split() == ["2", "False", "False"], r.stdout + r.stderr
    assert needle in r.stderr and "Config" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_replay_of_a_directory_is_one_line(tmp_path, capsys):
    err = _one_line_error(capsys, main(["replay", "--traj", str(tmp_path), "--out", str(tmp_path / "s.zarr")]))
    assert f"{tmp_path}: is a directory" in err and not (tmp_path / "s.zarr").exists()




def test_validate_a_shared_trajectory_whose_hand_pickle_would_run_code(rollout_file, tmp_path, capsys, runs_code):
    traj = tmp_path / "rl.h5"
    shutil.copy(rollout_file[0], traj)
    with h5py.File(traj, "r+") as f:
        f.attrs["hand"] = "./hand.pkl"  # the pickle lying beside the trajectory it came with
    marker = tmp_path / "ran"
    (tmp_path / "hand.pkl").write_bytes(pickle.dumps(runs_code(marker), protocol=2))
    code = main(["validate", str(traj)])
    out = capsys.readouterr()
    assert code == 1 and not marker.exists()
    assert f"{tmp_path / 'hand.pkl'}: cannot read as a MANO pickle: refused: it asks for " in out.out + out.err


@pytest.mark.parametrize("name", ["../../x", "sub/x", "..", "a\\b", ""])
def test_layout_generate_refuses_a_spec_name_that_is_a_path(tmp_path, capsys, monkeypatch, name):
    layouts = tmp_path / "toolkit" / "keypoint_layouts"  # "../../x" would land in tmp_path
    layouts.mkdir(parents=True)
    monkeypatch.setattr("fbi_data.layouts.generate.LAYOUT_DIR", layouts)
    specs = os.path.join(ROOT, "keypoint_layouts", "specs")
    doc = json.loads(open(os.path.join(specs, "shadow_456.spec.json")).read())
    doc["name"] = name
    if isinstance(doc["regions"], str):
        doc["regions"] = os.path.join(specs, doc["regions"])
    spec = tmp_path / "evil.spec.json"
    spec.write_text(json.dumps(doc))
    err = _one_line_error(capsys, main(["layout", "generate", str(spec)]))
    assert f"{spec}: spec field 'name' {name!r}: must be a plain name" in err
    assert sorted(p.name for p in tmp_path.rglob("*.json")) == ["evil.spec.json"]


def test_rollout_to_a_dangling_symlink_is_one_clear_line(tmp_path, capsys):
    out = tmp_path / "rl.h5"
    out.symlink_to(tmp_path / "gone" / "rl.h5")
    err = _one_line_error(capsys, main(["rollout", "--episodes", "1", "--steps", "5", "--quiet", "--out", str(out)]))
    assert f"{out}: is a symbolic link to {tmp_path / 'gone' / 'rl.h5'}, which does not exist" in err
    assert out.is_symlink() and not (tmp_path / "gone").exists()


@pytest.mark.parametrize("field, index", [("object_pose", (3, 0)), ("hand_qpos", (2, 1))])
def test_replay_refuses_implausible_positions_and_angles_before_the_store(rollout_file, tmp_path, capsys, field, index):
    traj = tmp_path / "rl.h5"
    shutil.copy(rollout_file[0], traj)
    with h5py.File(traj, "r+") as f:
        episode = sorted(f["data"])[0]
        f[f"data/{episode}/{field}"][index] = 1e30
    store = tmp_path / "s.zarr"
    code = main(["replay", "--traj", str(traj), "--out", str(store), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err  # the validation report: its count, then one line per problem
    assert f"{traj}: episode '{episode}', field '{field}': 1 value(s) beyond" in err and "first 1e+30" in err
    assert not store.exists()


def _edited_layout(tmp_path, edit):
    doc = json.loads(open(os.path.join(ROOT, "keypoint_layouts", "shadow_456.json")).read())
    doc.pop("hash")  # a stranger's file need not carry one
    edit(doc["keypoints"])
    path = tmp_path / "theirs.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("edit, needle", [
    (lambda kps: kps.append({**kps[0], "id": 99999}), "from a neighbour"),
    (lambda kps: kps[3].__setitem__("area", float("inf")), "keypoints[3].area must be a positive finite number"),
    (lambda kps: kps[5].__setitem__("pos", [True, False, True]), "keypoints[5].pos must be a list of 3 finite numbers"),
])
def test_replay_validates_the_layout_it_is_given_before_the_store(rollout_file, tmp_path, capsys, edit, needle):
    layout = _edited_layout(tmp_path, edit)
    code = main(["layout", "validate", str(layout)])
    printed = capsys.readouterr()
    assert code == 1 and needle in printed.out + printed.err  # as layout validate refuses it
    store = tmp_path / "s.zarr"
    err = _one_line_error(capsys, main(["replay", "--traj", str(rollout_file[0]), "--out", str(store), "--layout",
                                        str(layout), "--quiet"]))
    assert needle in err and "layout" in err
    assert not store.exists()


def test_layout_validate_of_a_layout_whose_hand_pickle_would_run_code(tmp_path, capsys, runs_code):
    marker = tmp_path / "ran"
    (tmp_path / "hand.pkl").write_bytes(pickle.dumps(runs_code(marker), protocol=2))
    layout = _edited_layout(tmp_path, lambda kps: None)
    doc = json.loads(layout.read_text())
    doc["hand"] = str(tmp_path / "hand.pkl")
    layout.write_text(json.dumps(doc))
    code = main(["layout", "validate", str(layout)])
    printed = capsys.readouterr()
    assert code == 1 and "refused: it asks for" in printed.out + printed.err and not marker.exists()
