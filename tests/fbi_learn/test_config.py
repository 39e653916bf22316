import json

import pytest

from fbi_learn.config import RunConfig, apply_overrides, make_config


def test_defaults_are_valid_and_round_trip_through_json(tmp_path):
    cfg = RunConfig()
    cfg.save(tmp_path / "c.json")
    again = RunConfig.load(tmp_path / "c.json")
    assert again == cfg
    assert again.policy.unet_dims == (128, 256, 384)  # lists come back as tuples


@pytest.mark.parametrize("field", ["flow_keypoints", "rigid_object_flow"])
def test_a_run_saved_before_a_field_existed_loads_with_its_old_behaviour(tmp_path, field):
    d = RunConfig().to_dict()
    assert d["flow2tactile"][field] is True  # the default for new runs
    del d["flow2tactile"][field]
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert getattr(RunConfig.load(tmp_path / "old.json").flow2tactile, field) is False
    # a config file given to fit (partial by design) takes the defaults, not the old values
    assert getattr(make_config(tmp_path / "old.json").flow2tactile, field) is True


def test_overrides_and_file_are_applied_in_order(tmp_path):
    (tmp_path / "f.json").write_text(json.dumps({"train": {"steps": 7, "lr": 0.01}, "policy": {"fusion": "mlp"}}))
    cfg = make_config(tmp_path / "f.json", ["train.steps=9", "policy.unet_dims=[8,16]"], model="flow2tactile")
    assert (cfg.train.steps, cfg.train.lr, cfg.policy.fusion) == (9, 0.01, "mlp")
    assert cfg.policy.unet_dims == (8, 16) and cfg.model == "flow2tactile"


@pytest.mark.parametrize("override, field", [
    (["train.stepz=3"], "train.stepz"),
    (["train.steps=-1"], "train.steps"),
    (["policy.fusion=concat"], "policy.fusion"),
    (["gen.objective=ddpm"], "gen.objective"),
    (["gen.sample_steps=3"], "gen.sample_steps"),
    (["train.steps=abc"], "train.steps"),
    (["policy.tactile=none"], "policy.tactile"),
    (["flow2tactile.calibration_windows=0"], "flow2tactile.calibration_windows"),
    (["flow2tactile.search_layers=-1"], "flow2tactile.search_layers"),
    (["flow2tactile.search_mix_stride=0"], "flow2tactile.search_mix_stride"),
    (["flow2tactile.input_hidden=0"], "flow2tactile.input_hidden"),
])
def test_bad_fields_are_named(override, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        make_config(None, override)


def test_set_needs_key_value():
    with pytest.raises(ValueError, match="key=value"):
        apply_overrides(RunConfig().to_dict(), ["train.steps"])


@pytest.mark.parametrize("preset", ["paper", "tiny"])
def test_presets_are_valid(preset):
    cfg = make_config(preset)
    assert cfg.policy.unet_dims == ((512, 1024, 2048) if preset == "paper" else (16, 32))


def test_the_default_preset_is_the_dataclass_defaults_and_the_cpu_preset_is_named_in_one_line():
    from fbi_learn.config import CPU_PRESET, PRESETS, cpu_preset_note, default_preset

    assert make_config("default") == RunConfig()
    assert default_preset(gpu=True) is None and default_preset(gpu=False) == CPU_PRESET
    cpu = make_config(CPU_PRESET)
    assert cpu.train.batch_size == PRESETS["cpu"]["train"]["batch_size"]
    assert cpu.flow2tactile.flow_width < RunConfig().flow2tactile.flow_width
    note = cpu_preset_note(cpu)
    assert note.startswith("no GPU: using the 'cpu' preset (batch 8, 300 steps") and "--config default" in note
    assert "\n" not in note
    assert "(batch 8, 20 steps" in cpu_preset_note(make_config(CPU_PRESET, ["train.steps=20"]))


def test_the_benchmarks_former_tiny_is_tiny_with_the_wide_input_networks_and_two_search_heads():
    """benchmarks/presets/tiny_wide.json: the tiny preset before its Flow2Tactile was narrowed (issue 19);
    tiny_third_pass.json: before its input networks lost their LayerNorms and half their flow neighbours;
    tiny_fourth_pass.json: before its keypoint mixing attended to every fourth keypoint."""
    from pathlib import Path

    presets = Path(__file__).parents[2] / "benchmarks" / "presets"
    fourth = make_config(presets / "tiny_fourth_pass.json")
    assert fourth == make_config("tiny", ["flow2tactile.search_mix_stride=1"]) != make_config("tiny")
    wide = make_config(presets / "tiny_wide.json")
    third = ["flow2tactile.input_norm=true", "flow2tactile.flow_knn=8", "flow2tactile.search_mix_stride=1"]
    assert wide == make_config("tiny", ["flow2tactile.input_hidden=64", "flow2tactile.search_heads=2", *third])
    assert make_config("tiny").flow2tactile.input_hidden < wide.flow2tactile.input_hidden
    before = make_config(presets / "tiny_third_pass.json")
    assert before == make_config("tiny", third) != make_config("tiny")
