"""flow2tactile_scale.py at the smoke size: collect, replay, fits that resume one another, the F1 table."""

from __future__ import annotations

import json

import torch

from pipelines.flow2tactile_scale import main

ARGS = ["--config", "smoke", "--task", "inhand-push", "--demos", "4", "--preset", "tiny", "--steps", "3", "6",
        "--set", "train.log_every=1"]


def test_each_fit_resumes_the_last_and_a_rerun_skips_every_stage(tmp_path, capsys):
    work = tmp_path / "scale"
    assert main(ARGS + ["--work", str(work)]) == 0
    rows = (work / "f1_tiny.md").read_text().splitlines()
    assert rows[0].startswith("| push, `tiny` | vision-only | GT-flow oracle | PC->Tactile | lead |")
    assert [r.split("|")[1].strip() for r in rows[2:]] == ["3 steps", "6 steps"]
    for r in rows[2:]:
        f1 = [float(c) for c in r.split("|")[2:6]]
        assert all(0.0 <= v <= 1.0 for v in f1[:3]) and abs(f1[3] - (f1[0] - f1[2])) < 2e-3
    run = work / "run_tiny"
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 6
    assert json.loads((run / "config.json").read_text())["train"]["log_every"] == 1  # --set reached the fit
    logged = [line.split(",")[0] for line in (run / "log.csv").read_text().splitlines()[1:] if ",train,loss," in line]
    assert logged == ["1", "2", "3", "4", "5", "6"]  # the second fit went on from the first's step 3
    stages = {p.stem for p in (work / "stages").glob("*.json")}
    assert stages == {"collect_inhand-push", "replay_inhand-push", "fit_tiny_3", "eval_tiny_3", "fit_tiny_6", "eval_tiny_6"}
    capsys.readouterr()
    assert main(ARGS + ["--work", str(work)]) == 0
    assert capsys.readouterr().out.count("done before") == 6
