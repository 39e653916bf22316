"""PPO trainer: finite losses, logs, checkpoints that round trip, resume."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from pipelines.ppo_train import Args, RunningMeanStd, SetupError, load_agent, parse_args, save_agent, train
from tests.pipelines.conftest import tiny_args


def test_training_runs_and_losses_are_finite(tiny_run):
    run_dir, stats = tiny_run
    assert stats["global_step"] == 64 and stats["iteration"] == 2
    for k in ("pg_loss", "v_loss", "approx_kl"):
        assert np.isfinite(stats[k]), k
    rows = list(csv.DictReader((run_dir / "progress.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    assert any(p.name.startswith("events.out.tfevents") for p in run_dir.iterdir())
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["args"]["env"] == "inhand-reorient" and cfg["obs_dim"] > 0


def test_checkpoint_round_trip(tiny_run, tmp_path):
    run_dir, _ = tiny_run
    agent, cfg = load_agent(run_dir)
    obs = np.random.default_rng(0).normal(size=(5, cfg["obs_dim"])).astype(np.float32)
    assert agent.obs_rms.count.item() > 1  # statistics travel with the weights
    save_agent(tmp_path, agent, tiny_args(tmp_path), cfg["obs_dim"], cfg["act_dim"])
    again, _ = load_agent(tmp_path)
    np.testing.assert_array_equal(agent.act(obs), again.act(obs))
    a = agent.act(obs)
    assert a.shape == (5, cfg["act_dim"]) and np.all(np.abs(a) <= 1)
    s1, s2 = agent.act(obs, np.random.default_rng(3)), agent.act(obs, np.random.default_rng(3))
    np.testing.assert_array_equal(s1, s2)  # sampled actions are reproducible for a seed
    assert not np.allclose(s1, a) and np.all(np.abs(s1) <= 1)
    with pytest.raises(FileNotFoundError, match="not a PPO checkpoint"):
        load_agent(tmp_path / "nowhere")


def test_resume_continues_the_run(tmp_path):
    run_dir = tmp_path / "run"
    train(tiny_args(run_dir, total_steps=32))
    before = torch.load(run_dir / "agent.pt", weights_only=True)
    args, resume = parse_args(["--resume", str(run_dir), "--total-steps", "64"])
    assert resume and args.total_steps == 64 and args.num_steps == 16
    stats = train(args, resume=True)
    assert stats["iteration"] == 2 and stats["global_step"] == 64
    rows = list(csv.DictReader((run_dir / "progress.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    after = torch.load(run_dir / "agent.pt", weights_only=True)
    assert not torch.equal(before["actor.0.weight"], after["actor.0.weight"])


def test_init_from_starts_from_another_runs_agent(tiny_run, tmp_path):
    """A warm start carries the weights and observation statistics, not the counters; a checkpoint
    without train_state.pt (as shipped) refuses --resume and names --init-from."""
    src, _ = tiny_run
    init, _ = load_agent(src)
    run_dir = tmp_path / "stage2"
    stats = train(tiny_args(run_dir, total_steps=32, init_from=str(src), lr=0.0))
    assert stats["iteration"] == 1 and stats["global_step"] == 32
    after, _ = load_agent(run_dir)
    # lr 0: the policy is the source's; the observation statistics continued from the source's
    torch.testing.assert_close(after.actor[0].weight, init.actor[0].weight)
    assert after.obs_rms.count.item() > init.obs_rms.count.item()
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    for name in ("agent.pt", "config.json"):
        (shipped / name).write_bytes((src / name).read_bytes())
    with pytest.raises(SetupError, match="no train_state.pt.*--init-from"):
        train(tiny_args(shipped), resume=True)
    with pytest.raises(SetupError, match="hidden 32, this run 64"):
        train(tiny_args(tmp_path / "wide", init_from=str(src), hidden=64))


def test_running_mean_std_matches_numpy():
    rms = RunningMeanStd((3,))
    x = np.random.default_rng(0).normal(2.0, 3.0, size=(400, 3))
    for chunk in np.split(x, 4):
        rms.update(torch.as_tensor(chunk))
    np.testing.assert_allclose(rms.mean.numpy(), x.mean(0), rtol=1e-3)
    np.testing.assert_allclose(rms.var.numpy(), x.var(0), rtol=1e-3)


def test_flags_default_to_the_fields_and_a_saved_run_loads_strictly(tmp_path, capsys):
    assert parse_args([]) == (Args(), False)
    args, _ = parse_args(["--no-anneal-lr", "--env-options", '{"object": "cube"}', "--lr", "0.001"])
    assert args == Args(anneal_lr=False, env_options={"object": "cube"}, lr=0.001)
    (tmp_path / "config.json").write_text(json.dumps({"args": {**dataclasses.asdict(Args()), "num_envz": 3}}))
    with pytest.raises(SystemExit):
        parse_args(["--resume", str(tmp_path)])
    assert f"{tmp_path / 'config.json'}: unknown config field 'num_envz'" in capsys.readouterr().err


def test_bad_flags_exit_with_one_line(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--num-envs", "0"])
    assert "--num-envs must be >= 1" in capsys.readouterr().err


def test_warp_backend_trains_and_saves_a_cpu_loadable_agent(tmp_path):
    """PPO on the batched MuJoCo Warp env (Warp's CPU device, 4 worlds); the checkpoint is the
    same format the CPU tools load."""
    pytest.importorskip("mujoco_warp")
    args = tiny_args(tmp_path / "run", env="inhand-push", backend="warp", num_envs=4, num_steps=8, total_steps=64,
                      warp_bank_size=4)
    stats = train(args)
    assert stats["global_step"] == 64 and stats["episodes"] > 0  # max_steps 8: every world ended once
    assert np.isfinite(stats["pg_loss"]) and np.isfinite(stats["v_loss"])
    agent, cfg = load_agent(tmp_path / "run")
    assert cfg["args"]["backend"] == "warp" and agent.act(np.zeros((1, cfg["obs_dim"]), np.float32)).shape == (1, cfg["act_dim"])
    with pytest.raises(SystemExit):
        parse_args(["--backend", "jax"])




@pytest.mark.parametrize("damage", ["runs_code", "truncated"])
def test_resume_refuses_a_train_state_that_is_not_plain_tensors(tiny_run, tmp_path, damage, runs_code):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run[0], run_dir)
    marker = tmp_path / "ran"
    state = run_dir / "train_state.pt"
    if damage == "runs_code":
        torch.save({"optimizer": runs_code(marker), "ret_rms": {}, "state": {}}, state)
    else:
        state.write_bytes(state.read_bytes()[:200])
    with pytest.raises(SetupError) as info:
        train(tiny_args(run_dir), resume=True)
    assert str(info.value).startswith(f"--resume: {state}: not a readable checkpoint") and "\n" not in str(info.value)
    assert not marker.exists()
