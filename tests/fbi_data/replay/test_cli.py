"""``fbi-data replay``'s options come from ReplayConfig's fields: the defaults live once, in the dataclass;
registration and argument errors import nothing heavy; a ``--config`` file is read strictly."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys

import pytest
import zarr

from fbi_data.cli import _Parser
from fbi_data.cli import main as cli_main
from fbi_data.config import field_docs
from fbi_data.replay.cli import OPTIONS, register, replay_config
from fbi_data.replay.config import ReplayConfig
from fbi_data.sim.rollout import RolloutConfig, rollout

#: ReplayConfig fields that have no option of their own: --camera sets ``cameras``, --config every field
NOT_OPTIONS = {"cameras", "vision", "contact", "link_contact", "sensor"}
CAMERA = {"width": 80, "height": 72, "fx": 63.0, "fy": 63.0, "cx": 40.0, "cy": 36.0}


def _replay_parser() -> argparse.ArgumentParser:
    sub = _Parser(prog="fbi-data").add_subparsers(parser_class=_Parser)
    register(sub)
    return sub.choices["replay"]


def _parse(*argv: str) -> argparse.Namespace:
    return _replay_parser().parse_args(["--traj", "t.h5", "--out", "s.zarr", *argv])


def _default(path: str):
    """The dataclass default of a field path, from ReplayConfig itself (not from the command line's code)."""
    value = ReplayConfig(traj="t.h5", out="s.zarr")
    for part in path.split("."):
        value = getattr(value, part)
    return value


def test_the_default_command_line_is_the_dataclass_default_field_by_field():
    from_cli = replay_config(_parse())
    plain = ReplayConfig(traj="t.h5", out="s.zarr")
    for f in dataclasses.fields(ReplayConfig):
        assert getattr(from_cli, f.name) == getattr(plain, f.name), f"--{f.name}: the command line's default differs"
    assert from_cli == plain


def test_every_field_has_an_option_or_is_reached_through_config():
    top = {path.split(".")[0] for path in OPTIONS}
    assert {f.name for f in dataclasses.fields(ReplayConfig)} - top <= NOT_OPTIONS | {"vision"}
    assert top | NOT_OPTIONS == {f.name for f in dataclasses.fields(ReplayConfig)}


def test_help_shows_each_options_doc_and_dataclass_default():
    actions = {a.option_strings[0]: a for a in _replay_parser()._actions}
    for path, flag in OPTIONS.items():
        owner = ReplayConfig
        *sections, leaf = path.split(".")
        for s in sections:
            owner = type(getattr(ReplayConfig(traj="t.h5", out="s.zarr"), s))
        action = actions[flag]
        assert action.dest == path
        doc = field_docs(owner)[leaf].replace("``", "")
        assert action.help.startswith(doc.rstrip(".")), (flag, action.help)
        if path in ("traj", "out"):  # no default: required
            assert action.required
            continue
        default = _default(path)
        if default not in (None, "") and not isinstance(default, bool):
            assert action.help.endswith(f"(default {default})"), (flag, action.help)
        assert action.default is argparse.SUPPRESS  # no second copy of the default in the parser
    text = " ".join(_replay_parser().format_help().split())
    assert "--write-frames WRITE_FRAMES Write finished episodes" in text and "(default 1000)" in text
    assert "--zarr-format {2,3}" in text and "--executor {process,ray}" in text


def test_every_option_reaches_its_field():
    cfg = replay_config(_parse(
        "--hand-model", "my_hand.xml", "--layout", "mine.json", "--sensor-layout", "none", "--points", "512",
        "--device", "cuda:1", "--workers", "3", "--overwrite", "--zarr-format", "3", "--contact-geometry", "visual",
        "--write-frames", "7", "--batch-frames", "9", "--quiet", "--camera", json.dumps(CAMERA)))
    assert (cfg.hand, cfg.layout, cfg.sensor_layout, cfg.vision.num_points, cfg.device, cfg.workers) == \
        ("my_hand.xml", "mine.json", "", 512, "cuda:1", 3)
    assert (cfg.overwrite, cfg.resume, cfg.zarr_format, cfg.contact_geometry, cfg.write_frames, cfg.batch_frames,
            cfg.progress) == (True, False, 3, "visual", 7, 9, False)
    assert cfg.vision.goal_points == _default("vision.goal_points") and [c.width for c in cfg.cameras] == [80]
    assert replay_config(_parse("--hand", "allegro", "--executor", "ray", "--ray-address", "auto")).ray_address == "auto"


@pytest.mark.parametrize("argv, needle", [
    (["--help"], None),
    (["--zarr-format", "4"], "argument --zarr-format: invalid choice: 4"),
    (["--contact-geometry", "mesh"], "argument --contact-geometry: invalid choice: 'mesh'"),
    (["--points", "0"], "argument --points: must be >= 1, got 0"),
    (["--hand", "a", "--hand-model", "b.xml"], "argument --hand-model: not allowed with argument --hand"),
])
def test_registration_help_and_argument_errors_import_nothing_heavy(argv, needle):
    code = ("import sys\nfrom fbi_data.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n"
            "    print(e.code, *[m for m in ('warp', 'torch', 'mujoco', 'zarr', 'h5py') if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code, "replay", "--traj", "t.h5", "--out", "s.zarr", *argv],
                       capture_output=True, text=True, timeout=120, check=False)
    last = r.stdout.strip().splitlines()[-1]
    assert last == ("0" if needle is None else "2"), r.stdout + r.stderr  # no heavy module named after the code
    if needle is None:
        assert "--write-frames" in r.stdout and "(default 1000)" in " ".join(r.stdout.split())
    else:
        assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_configs_import_lightly_through_their_public_paths():
    code = ("import sys\nfrom fbi_data.replay import ReplayConfig, EXECUTORS\nfrom fbi_data.vision import CameraConfig, "
            "VisionConfig\nfrom fbi_data.contact import ContactConfig, LinkContactConfig, SensorModelConfig\n"
            "print(*[m for m in ('warp', 'torch', 'mujoco', 'zarr', 'h5py') if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert r.stdout.strip() == "", r.stdout


def test_a_saved_config_is_read_strictly(tmp_path, capsys):
    traj = tmp_path / "t.h5"
    traj.write_bytes(b"not read: the config is refused first")
    cfg_file = tmp_path / "replay.json"
    argv = ["replay", "--traj", str(traj), "--out", str(tmp_path / "s.zarr"), "--config", str(cfg_file)]
    for doc, needle in [
        ({"vision": {"num_pointz": 5}}, f"{cfg_file}: unknown config field 'vision.num_pointz'"),
        ({"workerz": 2}, f"{cfg_file}: unknown config field 'workerz'"),
        ({"zarr_format": 4}, f"{cfg_file}: config field 'zarr_format' must be one of [2, 3], got 4"),
        ({"workers": 0}, f"{cfg_file}: ReplayConfig.workers must be >= 1"),
    ]:
        cfg_file.write_text(json.dumps(doc))
        assert cli_main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err
    cfg_file.write_text("{not json")
    assert cli_main(argv) == 1 and f"{cfg_file}: not JSON" in capsys.readouterr().err
    assert cli_main([*argv[:-1], str(tmp_path / "missing.json")]) == 1
    assert "missing.json: config file not found" in capsys.readouterr().err
    assert cli_main([*argv[:-2], "--executor", "ray", "--workers", "2"]) == 1  # a value the dataclass refuses
    err = capsys.readouterr().err
    assert "--workers is for the process executor" in err and "ReplayConfig" not in err
    assert not (tmp_path / "s.zarr").exists()


def test_a_config_file_sets_nested_fields_and_options_override_it(tmp_path):
    traj = tmp_path / "rl.h5"
    rollout(RolloutConfig(object="cube", episodes=1, steps=6, seed=3), traj, progress=False)
    cfg_file = tmp_path / "replay.json"
    cfg_file.write_text(json.dumps({"vision": {"num_points": 64, "goal_points": 32}, "contact": {"d_hat": 0.002},
                                    "sensor": {"noise_std": 0.0}, "write_frames": 3, "cameras": [CAMERA]}))
    out = tmp_path / "s.zarr"
    args = _replay_parser().parse_args(["--traj", str(traj), "--out", str(out), "--config", str(cfg_file),
                                        "--points", "48", "--quiet"])
    cfg = replay_config(args)
    assert (cfg.vision.num_points, cfg.vision.goal_points, cfg.contact.d_hat, cfg.write_frames) == (48, 32, 0.002, 3)
    assert cfg.contact.kappa == _default("contact.kappa") and cfg.cameras[0].width == 80
    assert cli_main(["replay", "--traj", str(traj), "--out", str(out), "--config", str(cfg_file),
                     "--points", "48", "--quiet"]) == 0
    root = zarr.open_group(str(out), mode="r")
    assert root["data/point_cloud"].shape[1] == 48 and root["data/goal_point_cloud"].shape[1] == 32
    assert root.attrs["contact"]["d_hat"] == 0.002 and root.attrs["vision"]["goal_points"] == 32
