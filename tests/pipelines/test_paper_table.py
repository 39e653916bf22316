"""paper_table.py end to end at the smoke size: every method, ablation and data-scale row, resumable."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from fbi_data.dataset import open_dataset
from fbi_data.trajectory import read_trajectory
from pipelines.paper_table import (
    ABLATION,
    CLOUD_BC_ROW,
    CONFIGS,
    EXPERT_ROW,
    F2T_SCALE_ROWS,
    METHOD_ROWS,
    METHODS,
    RANDOM_ROW,
    REFERENCE_ROWS,
    STATE_BC_ROW,
    StageError,
    Stages,
    TableConfig,
    check_demos,
    collect_demos,
    fit_sets,
    format_table,
    main,
    policy_chunk,
    run_table,
)

SMOKE = CONFIGS["smoke"]


@pytest.fixture(scope="module")
def smoke_table(tmp_path_factory):
    work = tmp_path_factory.mktemp("table")
    assert main(["--config", "smoke", "--work", str(work)]) == 0
    return work, json.loads((work / "table.json").read_text())


def _check_rate(r: dict) -> None:
    assert len(r["per_seed"]) == len(r["per_seed_held"]) == len(SMOKE.seeds) == 3 and r["episodes"] == SMOKE.eval_episodes
    for v in (r["success_mean"], r["success_std"], *r["per_seed"], r["success_held_mean"], *r["per_seed_held"]):
        assert math.isfinite(v) and 0.0 <= v <= 1.0
    assert r["success_mean"] == pytest.approx(np.mean(r["per_seed"]))
    assert r["success_held_mean"] == pytest.approx(np.mean(r["per_seed_held"]))
    assert all(h <= f for h, f in zip(r["per_seed_held"], r["per_seed"]))  # a held success touched first


def test_table_has_every_row_with_rates_over_three_seeds(smoke_table):
    work, doc = smoke_table
    assert set(doc["main"]) == {"inhand-reorient", "inhand-push"}
    for rows in doc["main"].values():
        assert list(rows) == list(METHOD_ROWS)
        for r in rows.values():
            _check_rate(r)
    assert set(doc["references"]) == set(doc["main"])  # expert, state BC and random: the same protocol
    for rows in doc["references"].values():
        assert tuple(rows) == REFERENCE_ROWS == (EXPERT_ROW, STATE_BC_ROW, CLOUD_BC_ROW, RANDOM_ROW)
        for r in rows.values():
            _check_rate(r)
        assert rows[CLOUD_BC_ROW]["estimate_error_mm"] >= 0
    for learners in doc["dagger"].values():  # one corrective round of each learner, in closed loop
        assert list(learners) == list(SMOKE.dagger_rows)
        for d in learners.values():
            assert list(d["rows"]) == ["1"] and d["rounds"][0]["episodes"] == 1
            _check_rate(d["rows"]["1"])
    grown = open_dataset(work / "push" / "dagger_fbi-goal" / "dataset.zarr")
    assert grown.num_episodes == open_dataset(work / "push" / "dataset.zarr").num_episodes + 1
    assert list(grown.episode_names)[-1] == "dagger_r01_0000"
    assert list(doc["ablation"]) == list(ABLATION) == ["dense binary", "dense continuous", "sparse link-wise", "none"]
    for r in doc["ablation"].values():
        _check_rate(r)
    ds = doc["data_scale"]
    assert ds["method"] in METHOD_ROWS and ds["task"] == "inhand-reorient"
    assert sorted(int(n) for n in ds["rows"]) == [1, 3]  # 4 demos: 3 train, 1 held out
    for r in ds["rows"].values():
        _check_rate(r)
    for task, rows in doc["flow2tactile_scale"].items():  # F1 of Flow2Tactile and its baselines by demos
        assert sorted(int(n) for n in rows) == [1, 3]
        assert rows["3"] == {label: next(r["f1"] for r in doc["flow2tactile"][task]["table"] if r["method"] == name)
                             for label, name in F2T_SCALE_ROWS.items()}
        assert all(0.0 <= f <= 1.0 for r in rows.values() for f in r.values())
        run = work / ("reorient" if task == "inhand-reorient" else "push") / "run_flow2tactile_1ep"
        assert len(json.loads((run / "meta.json").read_text())["train_episodes"]) == 1
    text = (work / "table.md").read_text()
    for label in [*METHOD_ROWS, *ABLATION, *REFERENCE_ROWS, "Data scale", "Flow2Tactile, reorient", "Flow2Tactile, push",
                  "by training demos", "Corrective rounds (DAgger), push", "first touch / held"]:
        assert label in text
    with Image.open(work / "table.png") as im:
        assert im.format == "PNG" and im.size[0] > 800 and im.size[1] > 300


def test_flow2tactile_report_names_the_baselines(smoke_table):
    _, doc = smoke_table
    for rep in doc["flow2tactile"].values():
        methods = [r["method"] for r in rep["table"]]
        for m in ("Flow2Tactile (vision-only)", "Flow2Tactile (GT flow, oracle)", "PC->Tactile", "all-zero"):
            assert m in methods
        for r in rep["table"]:
            assert all(0.0 <= r[k] <= 1.0 for k in ("f1", "precision", "recall", "accuracy"))
        assert rep["n_windows"] > 0 and len(rep["episodes"]) == 1  # 20 % of 4 demos held out


def test_every_demo_carries_the_policy_horizon(smoke_table):
    work, doc = smoke_table
    for task in ("reorient", "push"):
        _, eps = read_trajectory(work / task / "rl.h5")
        assert len(eps) == SMOKE.demos and all(ep.success for ep in eps)
        assert min(ep.num_frames for ep in eps) >= doc["horizon"] == 16
        ends = np.asarray(open_dataset(work / task / "dataset.zarr").episode_ends)
        assert np.diff(ends, prepend=0).min() >= doc["horizon"]
    # push reaches 1 mm within a few steps: its demos are held, every one exactly the horizon long
    _, eps = read_trajectory(work / "push" / "rl.h5")
    assert any(ep.extra_attrs["hold_steps"] > 0 for ep in eps)


def test_rerun_skips_finished_stages_and_redoes_a_missing_one(smoke_table, capsys):
    work, doc = smoke_table
    (work / "stages" / "closed_loop_dp3_inhand-push.json").unlink()
    capsys.readouterr()
    assert main(["--config", "smoke", "--work", str(work), "--eval-workers", "2"]) == 0  # its blocks in 2 processes
    out = capsys.readouterr().out
    assert out.count("] done before (") == len(doc["times_s"]) - 1
    assert "[closed loop dp3 inhand-push] done before" not in out and "[closed loop dp3 inhand-push]" in out
    again = json.loads((work / "table.json").read_text())
    assert again["main"]["inhand-push"]["DP3-like"] == doc["main"]["inhand-push"]["DP3-like"]  # seeded: same rates
    assert again["config"]["eval_workers"] == 2


def test_a_work_folder_refuses_a_config_that_collects_its_demos_otherwise(smoke_table):
    work, _ = smoke_table
    records = {p.name: p.read_bytes() for p in (work / "stages").iterdir()}
    for changed, field in ((replace(SMOKE, demo_execution_noise=0.27), "execution_noise"),
                           (replace(SMOKE, demo_action_ema=0.5), "action_ema"), (replace(SMOKE, demos=5), "5")):
        with pytest.raises(StageError, match=f"rl.h5: .*{field}.*another --work"):
            run_table(changed, work)
    assert {p.name: p.read_bytes() for p in (work / "stages").iterdir()} == records  # nothing run or rewritten


def test_a_work_folder_refuses_a_config_that_fits_or_evaluates_otherwise(smoke_table):
    work, _ = smoke_table
    records = {p.name: p.read_bytes() for p in (work / "stages").iterdir()}
    with pytest.raises(StageError, match=r"fit_fbi_inhand-reorient.json: stage 'fit fbi inhand-reorient' was run with "
                                         r"train.steps=4, this run asks train.steps=5: use another work folder"):
        run_table(replace(SMOKE, policy_steps=5), work)
    with pytest.raises(StageError, match=r"closed_loop_fbi_inhand-reorient.json: .* episodes=1, this run asks episodes=2"):
        run_table(replace(SMOKE, eval_episodes=2), work)
    assert {p.name: p.read_bytes() for p in (work / "stages").iterdir()} == records  # nothing run or rewritten


def test_a_fit_without_the_flow2tactile_link_refuses_the_vision_only_row(smoke_table, tmp_path):
    from pipelines.paper_table import METHODS, fit_stage

    work, _ = smoke_table
    (tmp_path / "stages").mkdir()
    record = work / "stages" / "fit_fbi_inhand-push.json"
    (tmp_path / "stages" / record.name).write_bytes(record.read_bytes())
    config = json.loads((work / "push" / "run_fbi" / "config.json").read_text())
    link = config["policy"]["flow2tactile_run"]
    assert link  # the smoke table has the vision-only row: its FBI fit carries the link
    run = tmp_path / "run_fbi"
    run.mkdir()
    overrides = METHODS["fbi"] | {"policy.flow2tactile_run": link}

    def fit_with_link(have):
        (run / "config.json").write_text(json.dumps({**config, "policy": {**config["policy"], "flow2tactile_run": have}}))
        return fit_stage(Stages(tmp_path), "fit fbi inhand-push", work / "push" / "dataset.zarr", run, "policy", SMOKE,
                         overrides)

    assert fit_with_link(link) == json.loads(record.read_text())["result"]  # the record serves the row
    with pytest.raises(StageError, match="fitted without policy.flow2tactile_run=.*vision-only row"):
        fit_with_link(None)


def test_quick_collects_its_demos_with_execution_noise_and_its_folder_knows_it(tmp_path):
    cfg = replace(CONFIGS["quick"], demos=2, max_attempts=60)
    rl = tmp_path / "rl.h5"
    summary = collect_demos("inhand-push", rl, cfg, 16)
    _, eps = read_trajectory(rl)
    assert summary["episodes"] == 2 and all(ep.success and ep.num_frames >= 16 for ep in eps)
    assert all(ep.extra_attrs["execution_noise"] == cfg.demo_execution_noise > 0 for ep in eps)
    check_demos(rl, cfg)  # the folder's demos are this config's
    with pytest.raises(StageError, match="execution_noise is 0.27 where this config collects with 0.0"):
        check_demos(rl, replace(cfg, demo_execution_noise=0.0))


def test_a_table_of_another_execution_shares_the_fits_and_names_its_closed_loops_apart(smoke_table):
    from pipelines.paper_table import draw_table

    work, doc = smoke_table
    cfg = replace(SMOKE, action_steps=2, ablation=False, data_scale_rows=False,
                  methods=("FBI visuotactile", "FBI visuotactile, object-goal inputs", "DP3-like"),
                  dagger_rows=("FBI visuotactile, object-goal inputs",), tasks=("inhand-push",))
    again = run_table(cfg, work)
    new = set(again["times_s"]) - set(doc["times_s"])  # the stages this table ran: none of the first policies' fits
    assert new and all(k.endswith(" x2") or " x2 " in k for k in new)
    assert not any(k.startswith("fit fbi") or k.startswith("fit dp3") for k in new)
    assert {"closed loop fbi inhand-push x2", "fit state-bc inhand-push x2", "closed loop expert inhand-push x2",
            "dagger fbi-goal inhand-push x2 fit 1", "closed loop dagger fbi-goal inhand-push x2 round 1"} <= new
    # the corrective round of this execution has its own store and learner beside the first execution's
    grown = open_dataset(work / "push" / "dagger_fbi-goal_x2" / "dataset.zarr")
    assert list(grown.episode_names)[-1] == "dagger_r01_0000"
    assert (work / "push" / "dagger_fbi-goal" / "run_round1" / "model.pt").exists()
    _check_rate(again["dagger"]["inhand-push"]["FBI visuotactile, object-goal inputs"]["rows"]["1"])
    draw_table(again, work / "with_rounds.png")  # the rounds get a panel of their own
    draw_table({**again, "dagger": {}}, work / "without_rounds.png")
    with Image.open(work / "with_rounds.png") as a, Image.open(work / "without_rounds.png") as b:
        assert a.size[0] > b.size[0] + 200
    assert again["chunk"] == 2 and policy_chunk(cfg) == 2 and doc["chunk"] == policy_chunk(SMOKE)
    for rows in (*again["main"].values(), *again["references"].values()):
        for r in rows.values():
            _check_rate(r)
    assert json.loads((work / "push" / "run_state_bc_x2" / "config.json").read_text())["config"]["n_action_steps"] == 2
    assert "runs 2 actions per prediction" in format_table(again)


def test_diagnostics_measure_the_demos_and_the_policies_of_a_table(smoke_table, tmp_path):
    from pipelines.table_diagnostics import main as diagnose

    work, _ = smoke_table
    assert diagnose(["demos", "--work", str(work), "--json", str(tmp_path / "d.json")]) == 0
    demos = json.loads((tmp_path / "d.json").read_text())
    for row in demos.values():
        assert 0 < row["variance"] <= 1 and row["train-mean error"] >= row["variance"] - 1e-9
        assert 0 <= row["at the bounds"] <= 1 and row["median frames per demo"] >= 16  # the policy horizon
    assert diagnose(["samples", "--work", str(work), "--json", str(tmp_path / "s.json")]) == 0
    rows = json.loads((tmp_path / "s.json").read_text())
    assert {k.split()[-1] for k in rows} == {"fbi-no-tactile", "dp3"}
    for row in rows.values():
        for r in row.values():  # the mean of samples is never further off than a sample on average
            assert 0 <= r["mean of 8"] <= r["one sample"] + r["spread"] + 1e-6
    with pytest.raises(SystemExit):
        diagnose(["demos", "--work", str(tmp_path)])


def test_precision_diagnostic_degrades_the_state_baseline_and_measures_the_clouds(smoke_table, tmp_path):
    from pipelines.table_diagnostics import centroid_jitter
    from pipelines.table_diagnostics import main as diagnose

    work, _ = smoke_table
    assert diagnose(["precision", "--work", str(work), "--noise-mm", "3", "--episodes", "1",
                     "--json", str(tmp_path / "p.json")]) == 0
    rows = json.loads((tmp_path / "p.json").read_text())
    assert set(rows) == {f"{task} | {r}" for task in ("inhand-push", "inhand-reorient")
                         for r in ("clouds", "exact", "position noise 3 mm", "position noise 3 mm, closed loop only",
                                   "joints only (no object, no goal)", "relative pose only",
                                   "relative pose only, closed loop on the clouds' rigid-fit estimate")}
    for name, features in (("position noise 3 mm", "pose"), ("joints only", "none"), ("relative pose only", "relative")):
        cfg = json.loads((work / "push" / "diagnostics" / f"state_bc_{name.replace(' ', '_')}" / "config.json").read_text())
        assert cfg["config"]["position_noise"] == (0.003 if "noise" in name else 0.0)
        assert cfg["config"]["object_features"] == features
    jit = centroid_jitter(work / "push" / "dataset.zarr")
    clouds = rows["inhand-push | clouds"]
    assert {k: clouds[k] for k in jit} == jit and jit["object_points"] > 0 and all(v >= 0 for v in jit["jitter_rms_mm"])
    assert 0 <= clouds["estimate_error_mm"]["median"] <= clouds["estimate_error_mm"]["p90"]


def test_inputs_diagnostic_fits_an_action_predictor_per_input_set(smoke_table, tmp_path):
    import zarr

    from pipelines.table_diagnostics import INPUT_SETS, _actions, _frame_input
    from pipelines.table_diagnostics import main as diagnose

    work, _ = smoke_table
    assert diagnose(["inputs", "--work", str(work), "--steps", "300", "--fits", "2", "--json", str(tmp_path / "i.json")]) == 0
    rows = json.loads((tmp_path / "i.json").read_text())
    store = open_dataset(work / "push" / "dataset.zarr")
    widths = {k: store.array(k).shape[1] for k in ("state", "goal_pose", "object_pose", "tactile", "tactile_link", "sensor")}
    widths["tactile_change"] = widths["tactile"]
    for task in ("inhand-push", "inhand-reorient"):
        assert set(rows[task]) == {"training mean", *INPUT_SETS}
        _, train, _ = _actions(work, task)
        variance = float(np.concatenate(train).var(0).mean())
        for name, keys in INPUT_SETS.items():
            r = rows[task][name]
            assert r["inputs"] == sum(widths[k] for k in keys)
            assert 0 <= r["train"] < variance and math.isfinite(r["held_out"]) and r["held_out_std"] >= 0  # it learns
    # the contact change is the step of each keypoint's contact within an episode, none at its first frame
    data = zarr.open_group(str(work / "push" / "dataset.zarr"), mode="r")["data"]
    first = np.zeros(store.num_frames, bool)
    first[np.r_[0, np.asarray(store.episode_ends)[:-1]]] = True
    change, t = _frame_input(data, "tactile_change", first), data["tactile"][:].astype(float)
    assert (change[first] == 0).all() and np.array_equal(change[1:][~first[1:]], (t[1:] - t[:-1])[~first[1:]])
    assert np.abs(change).sum() > 0  # the demos' contacts do change


def test_the_policies_can_take_another_preset_than_flow2tactile():
    from fbi_learn.config import make_config
    from pipelines.paper_table import preset_of

    cfg = CONFIGS["medium-cpu"]
    assert preset_of(cfg, "policy") == "cpu" and preset_of(cfg, "flow2tactile") == "tiny"
    assert preset_of(CONFIGS["medium"], "policy") == "tiny"
    unet = {p: make_config(preset_of(c, "policy"), model="policy").policy.unet_dims
            for p, c in (("medium", CONFIGS["medium"]), ("medium-cpu", cfg))}
    assert list(unet["medium-cpu"]) == [64, 128, 256] and list(unet["medium"]) == [16, 32]


def test_configs_name_only_known_rows_and_quick_is_push_with_its_rows():
    quick = CONFIGS["quick"]
    assert quick.tasks == ("inhand-push",) and "FBI visuotactile" in quick.methods and "DP3-like" in quick.methods
    assert not quick.needs_flow2tactile  # no vision-only row, no F1 by demos: no Flow2Tactile fit
    # the policies' own training budget reaches their fits and the execution the rows run; Flow2Tactile keeps
    # the table's learner settings
    six = CONFIGS["quick-6k"]
    sets = fit_sets(six, "policy", METHODS["fbi"])
    assert sets["train.batch_size"] == 64 and sets["train.steps"] == 6000 and sets["train.lr_schedule"] == "cosine"
    assert fit_sets(six, "flow2tactile", {})["train.batch_size"] == six.learner["train.batch_size"]
    assert fit_sets(CONFIGS["medium-cpu"], "policy", {})["train.steps"] == 6000  # the same budget as quick-6k
    assert policy_chunk(quick) == 8 and policy_chunk(CONFIGS["quick-h4"]) == 3
    # quick-6k is quick-clean's asked rows on demos run with the agent's own noise: nothing else differs, and
    # the tables measured on quick-clean's folder keep its noise-free demos
    clean = CONFIGS["quick-clean"]
    assert six.demo_execution_noise > 0 and replace(six, demo_execution_noise=0.0, methods=clean.methods) == clean
    assert all(CONFIGS[n].demo_execution_noise == 0 for n in ("quick-clean", "quick-h4", "quick-1step", "quick-1step-dagger"))
    # quick is quick-6k on its time budget: fewer policy steps, the closed loops in 2 processes, nothing else
    assert replace(quick, policy_steps=six.policy_steps, eval_workers=six.eval_workers) == six
    assert fit_sets(quick, "policy", METHODS["fbi"])["train.steps"] == 3500
    # quick-1step-dart's FBI fit is quick-6k's (one folder serves both)
    dart1 = CONFIGS["quick-1step-dart"]
    assert fit_sets(dart1, "policy", METHODS["fbi"]) == sets and dart1.demo_execution_noise == six.demo_execution_noise
    with pytest.raises(ValueError, match="unknown rows"):
        TableConfig(methods=("FBI telepathic",))
