"""pipelines/evaluate.py: the PPO comparison's command line (zero-shot tables, their JSON, bad flags)."""

from __future__ import annotations

import json

import pytest

from fbi_data.envs.closed_loop import zero_shot_objects
from pipelines.evaluate import main


def test_zero_shot_tables_are_printed_and_saved(tiny_run, tmp_path, capsys):
    out_json = tmp_path / "eval.json"
    argv = ["--checkpoint", str(tiny_run[0]), "--episodes", "1", "--seeds", "0", "--no-baselines", "--zero-shot",
            "--env-options", '{"max_steps": 3}', "--json", str(out_json)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    labels = [v.label for v in zero_shot_objects()]
    assert out.count("zero-shot objects") == 2 and all(label in out for label in labels)
    results = json.loads(out_json.read_text())["results"]
    assert set(results) == {"PPO (mean action)", "PPO (sampled)", "PPO (mean action), zero-shot", "PPO (sampled), zero-shot"}
    assert list(results["PPO (sampled), zero-shot"]["objects"]) == labels


def test_zero_shot_needs_a_checkpoint(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--env", "inhand-push", "--zero-shot"])
    assert exc.value.code == 2 and "--zero-shot need --checkpoint" in capsys.readouterr().err
