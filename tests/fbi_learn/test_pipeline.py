"""fit -> eval -> bench on the tiny store, through the Python API."""

import json

import pytest
import torch

from fbi_learn.bench import bench
from fbi_learn.evaluate import evaluate
from fbi_learn.train import load_run


def test_policy_eval_reports_mse_per_horizon_step_in_both_modes(policy_run):
    res = evaluate(policy_run)
    assert res["columns"] == ["step", "visuotactile", "vision-only"]
    assert [r["step"] for r in res["table"]] == list(range(16))
    assert all(r["visuotactile"] >= 0 and r["vision-only"] >= 0 for r in res["table"])
    saved = json.loads((policy_run / "eval.json").read_text())
    assert saved["summary"]["visuotactile"]["mse_executed"] == pytest.approx(
        sum(r["visuotactile"] for r in res["table"][1:9]) / 8)
    assert (policy_run / "eval.png").stat().st_size > 5_000


def test_flow2tactile_eval_table(f2t_run):
    res = evaluate(f2t_run)
    methods = [r["method"] for r in res["table"]]
    assert methods[0] == "Flow2Tactile (vision-only)" and "PC->Tactile" in methods and "all-zero" in methods
    for r in res["table"]:
        assert 0 <= r["accuracy"] <= 1 and 0 <= r["f1"] <= 1 and r["iou"] <= r["f1"] + 1e-9
    assert res["flow_epe_mm"] > 0 and res["n_windows"] == 2 * 29  # the two held-out episodes
    assert res["flow_zero_epe_mm"] > 0  # the scene moves: no-motion is a reference, not a zero
    # thresholds chosen on the training episodes, applied on the held-out ones
    cal = json.loads((f2t_run / "calibration.json").read_text())
    assert cal["episodes"] == json.loads((f2t_run / "meta.json").read_text())["train_episodes"]
    rows = {r["method"]: r for r in res["table"]}
    for src, name in (("flow", "Flow2Tactile (vision-only)"), ("pc", "PC->Tactile")):
        assert 0 < cal["threshold"][src] < 1 and rows[f"{name}, calibrated"]["threshold"] == cal["threshold"][src]
        assert rows[name]["threshold"] == 0.5
    assert load_run(f2t_run)[0].thresholds == cal["threshold"]


def test_bench_times_every_component_and_compares_one_step_with_ddim(policy_run):
    res = bench(policy_run, warmup=1, iters=3)
    names = [r["component"] for r in res["rows"]]
    for n in ("flow (1-step shortcut)", "tactile search", "fusion (encoders + fusion)", "policy 1-step shortcut",
              "policy 10-step DDIM", "end to end visuotactile (1-step)", "end to end vision-only (1-step)",
              "end to end vision-only (10-step DDIM)"):
        assert n in names
    assert all(r["median_ms"] > 0 for r in res["rows"])
    assert "x the 1-step policy" in res["rows"][names.index("policy 10-step DDIM")]["note"]
    assert (policy_run / "bench.json").exists()


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_ddim_baseline_trains_with_the_same_trainer(tiny_store, tmp_path, tiny_overrides, device):
    from fbi_learn.config import make_config
    from fbi_learn.train import fit

    cfg = make_config(None, tiny_overrides + ["train.steps=3", "gen.objective=ddim"], model="policy")
    run = fit(tiny_store, tmp_path / "ddim", cfg, device=device, progress=False)
    res = evaluate(run, device=device, plot=False)
    assert res["objective"] == "ddim" and len(res["table"]) == 16
    rows = bench(run, device=device, warmup=1, iters=1)["rows"]
    assert all(r["median_ms"] > 0 for r in rows if "CUDA graph" not in r["component"])


@pytest.mark.parametrize("device", DEVICES)
def test_flow2tactile_fits_and_evaluates_on_device(tiny_store, tmp_path, tiny_overrides, device):
    from fbi_learn.config import make_config
    from fbi_learn.train import fit

    cfg = make_config(None, tiny_overrides + ["train.steps=3", "train.val_every=3"], model="flow2tactile")
    run = fit(tiny_store, tmp_path / "f2t", cfg, device=device, progress=False)
    assert len(evaluate(run, device=device, plot=False)["table"]) == 3 * 2 + 2  # learned x (fixed, calibrated), NN, zero


def test_untrained_shadow_sized_runs_for_latency(tmp_path, capsys):
    from fbi_learn.cli import main

    code = main(["bench", str(tmp_path / "lat"), "--make-untrained", "--config", "tiny", "--warmup", "1",
                 "--iters", "1"])
    out = capsys.readouterr().out
    assert code == 0 and "end to end vision-only (1-step)" in out
    assert json.loads((tmp_path / "lat" / "policy" / "meta.json").read_text())["shapes"]["keypoints"] == [456, 3]
