"""pipelines/dagger.py: the learner drives, the expert labels, rounds resume."""

import json
from functools import partial

import mujoco
import numpy as np
import pytest

from fbi_data.envs.seeds import dagger_seed
from fbi_data.mjmodel.files import compile_model_xml
from fbi_data.trajectory import read_trajectory, validate_file
from fbi_learn.state_bc import StateBCConfig, fit_state_bc
from pipelines.collect import collect
from pipelines.dagger import DaggerConfig, learner_of, main, run_dagger
from pipelines.ppo_train import load_agent


def test_state_bc_rounds_record_learner_states_with_expert_labels(tiny_run, tmp_path, capsys):
    run_dir, _ = tiny_run
    agent, acfg = load_agent(run_dir)
    demos = tmp_path / "demos.h5"
    collect(lambda o: agent.act(o[None])[0], "inhand-reorient", demos, 2, acfg["args"]["env_options"], progress=False)
    _, (demo0, _) = read_trajectory(demos)  # the first run trains on the demos' first episode only (its split)
    first = fit_state_bc(demos, tmp_path / "bc", StateBCConfig(n_action_steps=2, steps=20, batch_size=8), [demo0.name])
    work = tmp_path / "dagger"
    res = run_dagger(run_dir, first, work, DaggerConfig(rounds=2, episodes=2), demos=demos)
    assert len(res["runs"]) == 3 and all((work / f"run_round{r}" / "model.pt").exists() for r in (1, 2))
    header, eps = read_trajectory(work / "round1.h5")
    assert validate_file(work / "round1.h5").ok
    assert [ep.name for ep in eps] == ["dagger_r01_0000", "dagger_r01_0001"]
    assert [ep.extra_attrs["seed"] for ep in eps] == [dagger_seed(1, 0), dagger_seed(1, 1)]
    m = compile_model_xml(header.model_xml)
    d = mujoco.MjData(m)
    for ep in eps:
        # the states are the learner's: state t + the learner's ctrl t gives state t+1 ...
        for t in range(ep.num_frames - 1):
            d.qpos[:], d.qvel[:], d.ctrl[:] = ep.qpos[t], ep.qvel[t], ep.ctrl[t]
            for _ in range(20):
                mujoco.mj_step(m, d)
            np.testing.assert_allclose(d.qpos, ep.qpos[t + 1], atol=1e-4)  # as collect's: no warm start
        # ... and the labels the expert's, which are not what ran
        assert np.abs(ep.actions).max() <= 1 and not np.allclose(ep.actions[:-1], ep.actions[0])
    meta = json.loads((work / "run_round2" / "config.json").read_text())
    assert meta["data"] == [str(demos), str(work / "round1.h5"), str(work / "round2.h5")]
    # the rounds keep the first run's demos (its split), not every demo of the file
    rounds = [ep for r in (1, 2) for ep in read_trajectory(work / f"round{r}.h5")[1]]
    assert meta["episodes"] == [demo0.name]
    assert meta["frames"] == demo0.num_frames + sum(ep.num_frames for ep in rounds)
    # the same round collected by two processes is the same file
    from pipelines.dagger import collect_corrections

    again = collect_corrections(partial(learner_of, work / "run_round1", None), run_dir, acfg["args"]["env"],
                                acfg["args"]["env_options"], tmp_path / "round2_by_2.h5", 2, 2, workers=2)
    by_two = read_trajectory(again["file"])[1]
    for a, b in zip(read_trajectory(work / "round2.h5")[1], by_two, strict=True):
        assert a.name == b.name and a.extra_attrs["seed"] == b.extra_attrs["seed"]
        for field in ("qpos", "qvel", "ctrl", "actions", "hand_qpos", "object_pose"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    # a rerun skips every finished stage
    capsys.readouterr()
    assert main(["--expert", str(run_dir), "--run", str(first), "--demos", str(demos), "--work", str(work),
                 "--rounds", "2", "--episodes", "2"]) == 0
    assert capsys.readouterr().out.count("done before") == 4


def test_a_state_bc_learner_runs_the_first_actions_of_its_chunk(tmp_path):
    demos = tmp_path / "demos.h5"
    collect(lambda o: np.zeros(20), "inhand-push", demos, 1, {"max_steps": 20}, progress=False)
    run = fit_state_bc(demos, tmp_path / "bc", StateBCConfig(n_action_steps=3, steps=2, batch_size=4))
    obs = {"features": np.zeros(json.loads((run / "config.json").read_text())["n_features"], np.float32)}
    full, _ = learner_of(run, None)
    first, _ = learner_of(run, None, 1)
    assert full(obs).shape == (3, 20) and first(obs).shape == (1, 20)
    np.testing.assert_array_equal(first(obs), full(obs)[:1])
    with pytest.raises(ValueError, match="predicts 3 actions, fewer than action_steps 4"):
        learner_of(run, None, 4)
