import json

import pytest
import torch

from fbi_data.config import config_from_arguments
from fbi_learn.cli import BENCH_OPTIONS, EVAL_OPTIONS, build_parser, main
from fbi_learn.config import BenchConfig, EvalConfig


def _run(argv, capsys):
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("argv, needle", [
    (["fit", "--model", "policy", "--out", "x"], "--data"),
    (["fit", "--data", "d", "--model", "vae", "--out", "x"], "invalid choice"),
    (["fit", "--data", "d", "--model", "policy", "--out", "x", "--episodes", "0"], "positive integer"),
    (["bench"], "run_dir"),
    (["eval", "r", "--batch-size", "0"], "argument --batch-size: expected a positive integer"),
    ([], "command"),
])
def test_bad_arguments_give_one_line_and_exit_2(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_eval_and_bench_options_default_to_their_configs():
    import inspect

    from fbi_learn.bench import bench, make_untrained_runs
    from fbi_learn.closed_loop import closed_loop
    from fbi_learn.evaluate import evaluate

    p = build_parser()
    assert config_from_arguments(EvalConfig, p.parse_args(["eval", "r"]), EVAL_OPTIONS) == EvalConfig()
    assert config_from_arguments(BenchConfig, p.parse_args(["bench", "r"]), BENCH_OPTIONS) == BenchConfig()
    given = p.parse_args(["bench", "r", "--warmup", "3", "--iters", "4", "--config", "tiny"])
    assert config_from_arguments(BenchConfig, given, BENCH_OPTIONS) == BenchConfig(warmup=3, iters=4, preset="tiny")

    def default(fn, name):
        return inspect.signature(fn).parameters[name].default

    assert (default(bench, "warmup"), default(bench, "iters"), default(make_untrained_runs, "preset")) == \
        (BenchConfig().warmup, BenchConfig().iters, BenchConfig().preset)
    assert (default(evaluate, "batch_size"), default(closed_loop, "episodes")) == \
        (EvalConfig().batch_size, EvalConfig().episodes)


def test_errors_from_the_api_are_one_clear_line(tmp_path, tiny_store, capsys):
    code, _, err = _run(["fit", "--data", str(tmp_path / "none.zarr"), "--model", "policy", "--out",
                         str(tmp_path / "r")], capsys)
    assert code == 1 and "none.zarr does not exist" in err and "Traceback" not in err
    code, _, err = _run(["fit", "--data", str(tiny_store), "--model", "policy", "--out", str(tmp_path / "r"),
                         "--set", "train.nope=1"], capsys)
    assert code == 1 and "unknown config field 'train.nope'" in err
    code, _, err = _run(["eval", str(tmp_path)], capsys)
    assert code == 1 and "not a finished fbi-learn run" in err
    code, _, err = _run(["fit", "--data", str(tiny_store), "--model", "policy", "--out", str(tmp_path / "r"),
                         "--resume"], capsys)
    assert code == 1 and "is not an fbi-learn run (it has no fbi-learn-run.json" in err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_without_cuda_is_a_clear_error(tmp_path, tiny_store, capsys):
    code, _, err = _run(["fit", "--data", str(tiny_store), "--model", "policy", "--out", str(tmp_path / "r"),
                         "--device", "cuda"], capsys)
    assert code == 1 and "CUDA is not available" in err


def test_unknown_env_is_a_clear_error(policy_run, capsys):
    code, _, err = _run(["eval", str(policy_run), "--env", "shadow-reorient"], capsys)
    assert code == 1 and "unknown environment 'shadow-reorient'" in err


def test_fit_eval_bench_flow2tactile_through_the_cli(tiny_store, tmp_path, tiny_overrides, capsys):
    run = tmp_path / "f2t"
    sets = [a for o in tiny_overrides + ["train.steps=4"] for a in ("--set", o)]
    code, out, _ = _run(["fit", "--data", str(tiny_store), "--model", "flow2tactile", "--out", str(run),
                         "--no-progress", "--seed", "2", *sets], capsys)
    assert code == 0 and (run / "model.pt").exists()
    assert json.loads((run / "config.json").read_text())["seed"] == 2
    code, out, _ = _run(["eval", str(run)], capsys)
    assert code == 0
    for row in ("Flow2Tactile (vision-only)", "Flow2Tactile (GT flow, oracle)", "PC->Tactile",
                "nearest neighbour", "all-zero"):
        assert row in out
    res = json.loads((run / "eval.json").read_text())
    # the tiny store has point_segment: the object's points get their own end-point error
    assert "on the object's points" in out and 0 < res["object_flow_zero_epe_mm"] < 10 and res["object_flow_epe_mm"] > 0
    table = res["table"]
    zero = next(r for r in table if r["method"] == "all-zero")
    assert zero["recall"] == 0.0 and zero["accuracy"] == pytest.approx(1 - zero["contact_rate"])
    assert (run / "eval.csv").read_text().startswith("method,threshold,accuracy,precision,recall,f1,iou")
    assert (run / "eval.png").stat().st_size > 10_000
    code, out, _ = _run(["bench", str(run), "--warmup", "1", "--iters", "2"], capsys)
    assert code == 0 and "flow (1-step shortcut)" in out and "tactile search" in out


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the preset chosen on a machine without a GPU")
def test_fit_without_config_and_without_gpu_takes_the_cpu_preset_and_says_so(tiny_store, tmp_path, capsys):
    from fbi_learn.config import PRESETS

    fast = ["--set", "train.steps=2", "--set", "flow2tactile.calibrate=false", "--no-progress", "--threads", "1"]
    code, out, _ = _run(["fit", "--data", str(tiny_store), "--model", "flow2tactile", "--out", str(tmp_path / "cpu"),
                         *fast], capsys)
    assert code == 0
    assert [ln for ln in out.splitlines() if "preset" in ln] == [
        "no GPU: using the 'cpu' preset (batch 8, 2 steps, smaller networks); pass --config default to override"]
    saved = json.loads((tmp_path / "cpu" / "config.json").read_text())
    assert saved["train"]["batch_size"] == PRESETS["cpu"]["train"]["batch_size"]
    assert saved["flow2tactile"]["flow_width"] == PRESETS["cpu"]["flow2tactile"]["flow_width"]
    code, out, _ = _run(["fit", "--data", str(tiny_store), "--model", "flow2tactile", "--out", str(tmp_path / "default"),
                         "--config", "default", *fast], capsys)
    assert code == 0 and "preset" not in out
    assert json.loads((tmp_path / "default" / "config.json").read_text())["train"]["batch_size"] == 64
