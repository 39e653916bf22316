"""The one configuration mechanism: attribute docstrings, the strict loader, options derived from fields."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import re
from pathlib import Path

import pytest

import fbi_data
from fbi_data.config import add_config_arguments, apply_overrides, config_from_arguments, field_docs, load_config
from fbi_data.sim.config import RolloutConfig
from fbi_learn.config import RunConfig


def _configs() -> list[type]:
    """Every config dataclass of the toolkit: each ``class ...Config`` of fbi_data and fbi_learn."""
    root = Path(fbi_data.__file__).resolve().parent.parent
    found = []
    for path in sorted([*root.glob("fbi_data/**/*.py"), *root.glob("fbi_learn/**/*.py")]):
        for name in re.findall(r"^class (\w+Config)\b", path.read_text(), re.M):
            module = importlib.import_module(".".join(path.relative_to(root).with_suffix("").parts))
            if dataclasses.is_dataclass(getattr(module, name)):
                found.append(getattr(module, name))
    return found


def test_the_configs_are_found():
    names = {cls.__name__ for cls in _configs()}
    assert {"ReplayConfig", "VisionConfig", "CameraConfig", "ContactConfig", "LinkContactConfig", "SensorModelConfig",
            "RolloutConfig", "RunConfig", "TrainConfig", "InHandConfig", "ServeConfig"} <= names, names


@pytest.mark.parametrize("cls", _configs(), ids=lambda cls: cls.__name__)
def test_every_field_is_documented_below_it(cls):
    docs = field_docs(cls)
    missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
    assert not missing, f"{cls.__name__}: fields without a docstring: {missing}"


def test_loader_is_strict_and_names_source_and_field():
    cfg = load_config(RolloutConfig, {"episodes": 3, "control_hz": 25, "freq_range": [0.1, 0.5]}, "run.json")
    assert cfg.episodes == 3 and isinstance(cfg.control_hz, float) and cfg.freq_range == (0.1, 0.5)
    with pytest.raises(ValueError, match=r"run\.json: unknown config field 'episodez'"):
        load_config(RolloutConfig, {"episodez": 3}, "run.json")
    with pytest.raises(ValueError, match=r"config field 'steps' must be int, got 'ten'"):
        load_config(RolloutConfig, {"steps": "ten"})
    with pytest.raises(ValueError, match=r"unknown config field 'train\.stepz'"):
        load_config(RunConfig, {"train": {"stepz": 1}}, "config.json")
    assert apply_overrides({"train": {"steps": 1}}, ["train.steps=5"]) == {"train": {"steps": 5}}


def test_options_come_from_the_fields():
    p = argparse.ArgumentParser()
    names = ["hand", "episodes", "freq_range", "table"]
    add_config_arguments(p, RolloutConfig, names)
    defaults = p.parse_args([])
    assert config_from_arguments(RolloutConfig, defaults, names) == RolloutConfig()
    assert "Number of episodes (default 4)" in p.format_help()
    args = p.parse_args(["--episodes", "7", "--freq-range", "0.3", "0.9", "--no-table", "--hand", "allegro"])
    cfg = config_from_arguments(RolloutConfig, args, names)
    assert (cfg.episodes, cfg.freq_range, cfg.table, cfg.hand) == (7, (0.3, 0.9), False, "allegro")
    bad = p.parse_args(["--episodes", "0"])
    with pytest.raises(ValueError, match="^--episodes must be >= 1"):  # the option's name, not RolloutConfig.episodes
        config_from_arguments(RolloutConfig, bad, names)


def _options_with_defaults(parser: argparse.ArgumentParser, prefix: str):
    """(command, option, default) of every option whose default the parser itself holds."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options_with_defaults(sub, f"{prefix} {name}")
        elif (action.option_strings and action.default is not argparse.SUPPRESS and action.default is not None
              and not isinstance(action, (argparse._HelpAction, argparse._VersionAction, argparse._StoreTrueAction,
                                          argparse._StoreFalseAction))):
            yield prefix, action.option_strings[0], action.default


def test_no_command_line_holds_a_second_copy_of_a_default():
    from fbi_data.cli import build_parser as fbi_data_parser
    from fbi_learn.cli import build_parser as fbi_learn_parser

    held = [*_options_with_defaults(fbi_data_parser(), "fbi-data"), *_options_with_defaults(fbi_learn_parser(), "fbi-learn")]
    # what is left is not a setting of a config: the first episode shown, the device of a command, an empty list
    assert {(cmd, opt) for cmd, opt, _ in held} == {
        ("fbi-data inspect", "--episode"), ("fbi-data view", "--episode"), ("fbi-learn fit", "--set"),
        ("fbi-learn fit", "--device"), ("fbi-learn eval", "--device"), ("fbi-learn bench", "--device")}, held
