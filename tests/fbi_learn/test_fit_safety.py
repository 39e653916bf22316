"""``fit`` never trains on bad data silently: NaN inputs, incomplete or damaged stores, a loss that turns
non-finite, Ctrl-C and foreign output folders each end in one line, with the last good checkpoint kept."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
import zarr

from fbi_learn.cli import main
from fbi_learn.train import NonFiniteLoss


def _copy(tiny_store, tmp_path, name="copy.zarr"):
    dst = tmp_path / name
    shutil.copytree(tiny_store, dst)
    return dst


def _fit_cli(store, out, capsys, *extra, overrides=()):
    from tests.fbi_learn.conftest import TINY

    sets = [a for o in [*TINY, "train.steps=4", *overrides] for a in ("--set", o)]
    code = main(["fit", "--data", str(store), "--model", "flow2tactile", "--out", str(out), "--no-progress",
                 *sets, *extra])
    err = capsys.readouterr().err
    return code, err


def test_non_finite_input_is_refused_at_load_naming_array_and_frame(tiny_store, tmp_path, capsys):
    store = _copy(tiny_store, tmp_path)
    zarr.open_group(str(store), mode="r+")["data/point_flow"][65, 3, 1] = np.nan  # episode 2, its frame 5
    code, err = _fit_cli(store, tmp_path / "run", capsys)
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "'data/point_flow' is not finite at frame 65 (episode 2, its frame 5" in err and "fbi-data verify" in err
    assert not (tmp_path / "run").exists()


def test_incomplete_store_says_how_to_finish_it(tiny_store, tmp_path, capsys):
    store = _copy(tiny_store, tmp_path)
    root = zarr.open_group(str(store), mode="r+")
    root.attrs.update(complete=False, source_file="/data/rl.h5")
    # as format 1 left a killed replay: ends reserved, the unwritten ones read as 0
    ends = root["meta/episode_ends"]
    ends[6:] = 0
    code, err = _fit_cli(store, tmp_path / "run", capsys)
    assert code == 1 and "is incomplete" in err and "strictly increasing" not in err
    assert f"fbi-data replay --traj /data/rl.h5 --out {store} --resume" in err


def test_damaged_episode_ends_point_to_verify(tiny_store, tmp_path, capsys):
    store = _copy(tiny_store, tmp_path)
    zarr.open_group(str(store), mode="r+")["meta/episode_ends"][3] = 10
    code, err = _fit_cli(store, tmp_path / "run", capsys)
    assert code == 1 and f"run fbi-data verify {store}" in err


def test_a_loss_turning_non_finite_stops_the_run_keeping_the_last_good_checkpoint(tiny_store, tmp_path, fit_tiny):
    """A learning rate of 1e30: the first step's loss is finite (and checkpointed), the weights it
    leaves overflow, and the run stops before it would checkpoint them."""
    with pytest.raises(NonFiniteLoss, match=r"non-finite between steps (\d+) and \1; stopped, kept .*checkpoint.pt "
                                            r"of step \d+ \(lower train.lr"):
        fit_tiny(tiny_store, tmp_path / "run", "policy", 30,
                 ["train.lr=1e30", "train.grad_clip=0", "train.ckpt_every=1", "train.log_every=1"])
    kept = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert 1 <= kept["step"] < 30
    assert all(torch.isfinite(v).all() for v in kept["model"].values() if v.is_floating_point())
    ema = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    assert all(torch.isfinite(v).all() for v in ema.values() if v.is_floating_point())


def test_fit_refuses_an_out_folder_that_is_not_a_run(tiny_store, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    code, err = _fit_cli(tiny_store, out, capsys)
    assert code == 1 and "is not an fbi-learn run (it holds notes.txt)" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    (tmp_path / "file").write_text("x")
    code, err = _fit_cli(tiny_store, tmp_path / "file", capsys)
    assert code == 1 and "is not a directory" in err


def test_fit_into_a_read_only_folder_is_one_line(tiny_store, read_only_dir, capsys):
    code, err = _fit_cli(tiny_store, read_only_dir / "run", capsys)
    assert code == 1 and len(err.strip().splitlines()) == 1 and str(read_only_dir) in err
    assert "Traceback" not in err


def test_ctrl_c_says_which_checkpoint_was_kept_and_how_to_resume(tiny_store, tmp_path, interruptible_children):
    from tests.fbi_learn.conftest import TINY

    run = tmp_path / "run"
    sets = [a for o in [*TINY, "train.steps=100000", "train.ckpt_every=2"] for a in ("--set", o)]
    cmd = [sys.executable, "-m", "fbi_learn.cli", "fit", "--data", str(tiny_store), "--model", "flow2tactile",
           "--out", str(run), "--no-progress", *sets]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        import time

        deadline = time.time() + 120
        while not (run / "checkpoint.pt").exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert (run / "checkpoint.pt").exists(), proc.stderr.read() if proc.poll() is not None else "no checkpoint"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    step = torch.load(run / "checkpoint.pt", weights_only=True)["step"]
    assert f"kept {run}/checkpoint.pt of step {step}" in lines[0]
    assert f"fbi-learn fit --data {tiny_store} --model flow2tactile --out {run} --resume" in lines[0]


def test_eval_on_a_killed_store_says_it_is_incomplete(f2t_run, tiny_store, tmp_path, capsys):
    store = _copy(tiny_store, tmp_path)
    zarr.open_group(str(store), mode="r+").attrs["complete"] = False
    code = main(["eval", str(f2t_run), "--data", str(store)])
    err = capsys.readouterr().err
    assert code == 1 and "is incomplete" in err and "--resume" in err and len(err.strip().splitlines()) == 1


@pytest.fixture
def written_store(tiny_store, tmp_path):
    """The tiny store's episodes as the toolkit's writer stores them (every chunk on disk, checksummed)."""
    from fbi_data.dataset import DatasetWriter, open_dataset

    src = open_dataset(tiny_store)
    path = tmp_path / "written.zarr"
    attrs = {k: v for k, v in src.attrs.items() if k not in ("episode_names", "complete")}
    with DatasetWriter(path, attrs, chunk_frames=20) as w:
        w.write_episodes([(name, src.episode(i)) for i, name in enumerate(src.episode_names)])
    return path


def test_fit_refuses_a_store_with_a_missing_chunk(written_store, tmp_path, capsys):
    (written_store / "data" / "tactile" / "2.0").unlink()  # it would read as zeros: no contact at all
    code, err = _fit_cli(written_store, tmp_path / "run", capsys)
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert f"dataset {written_store} is damaged (data/tactile: chunk 2 is missing)" in err
    assert f"run fbi-data verify {written_store}" in err and not (tmp_path / "run").exists()


@pytest.mark.parametrize("damage", ["truncated", "flipped"])
def test_fit_on_a_damaged_chunk_is_one_line(written_store, tmp_path, capsys, damage):
    chunk = written_store / "data" / "point_flow" / "1.0.0"
    data = bytearray(chunk.read_bytes())
    if damage == "truncated":
        del data[len(data) // 2:]
    else:
        data[len(data) // 2] ^= 0x04
    chunk.write_bytes(bytes(data))
    code, err = _fit_cli(written_store, tmp_path / "run", capsys)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "'data/point_flow' cannot be read" in err and f"run fbi-data verify {written_store}" in err
    assert not (tmp_path / "run").exists()


@pytest.fixture
def short_run(tiny_store, tmp_path, capsys):
    """A 4-step Flow2Tactile run to resume."""
    run = tmp_path / "run"
    code, err = _fit_cli(tiny_store, run, capsys)
    assert code == 0, err
    return run


def test_resume_with_other_data_is_refused_naming_the_field(short_run, tiny_store, store_factory, tmp_path, capsys):
    other = store_factory(tmp_path / "other.zarr", n_episodes=6)
    meta = (short_run / "meta.json").read_text()
    code, err = _fit_cli(other, short_run, capsys, "--resume", overrides=["train.steps=6"])
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert f"--resume: data of --data {other.resolve()} differs from the run's" in err
    assert (short_run / "meta.json").read_text() == meta
    code, err = _fit_cli(tiny_store, short_run, capsys, "--resume", overrides=["train.steps=6"])
    assert code == 0, err  # its own data: resumes


def test_resume_refuses_a_train_setting_the_checkpoint_carries(short_run, tiny_store, capsys):
    config = (short_run / "config.json").read_text()
    code, err = _fit_cli(tiny_store, short_run, capsys, "--resume", overrides=["train.steps=6", "train.lr=1e30"])
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "--resume: train.lr is 1e+30 here and 0.001 in" in err and "cannot change when resuming" in err
    assert (short_run / "config.json").read_text() == config


def test_a_folder_with_someone_elses_config_json_is_not_taken_for_a_run(tiny_store, tmp_path, capsys):
    theirs = tmp_path / "bert-base"
    theirs.mkdir()
    hf_config = '{"architectures": ["BertModel"], "hidden_size": 768}'
    (theirs / "config.json").write_text(hf_config)
    (theirs / "model.safetensors").write_bytes(b"\0" * 64)
    for extra in ((), ("--resume",)):
        code, err = _fit_cli(tiny_store, theirs, capsys, *extra)
        assert code == 1 and len(err.strip().splitlines()) == 1 and "is not an fbi-learn run" in err, err
        assert (theirs / "config.json").read_text() == hf_config
        assert sorted(p.name for p in theirs.iterdir()) == ["config.json", "model.safetensors"]




@pytest.mark.parametrize("damage", ["truncated", "not_a_checkpoint", "runs_code"])
def test_a_damaged_checkpoint_is_one_line_in_resume_and_eval(short_run, tiny_store, tmp_path, capsys, damage,
                                                             runs_code):
    marker = tmp_path / "ran"
    for name in ("checkpoint.pt", "model.pt"):
        file = short_run / name
        if damage == "truncated":
            file.write_bytes(file.read_bytes()[:1000])
        elif damage == "not_a_checkpoint":
            torch.save({"weights": torch.zeros(3)}, file)
        else:
            torch.save({"model": runs_code(marker)}, file)
    code, err = _fit_cli(tiny_store, short_run, capsys, "--resume", overrides=["train.steps=6"])
    assert code == 1 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert f"{short_run / 'checkpoint.pt'}: not a" in err
    code = main(["eval", str(short_run), "--data", str(tiny_store)])
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert f"{short_run / 'model.pt'}: " in err
    assert not marker.exists()
