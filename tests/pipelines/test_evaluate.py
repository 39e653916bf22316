"""pipelines/evaluate.py: the PPO comparison's command line (zero-shot tables, their JSON, bad flags)."""

from __future__ import annotations

import json

import numpy as np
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


def test_the_expert_planner_plans_on_a_twin_of_the_live_object(tiny_run):
    """A planner made for the cube, run on a zero-shot object, plans on a twin of that object: the same
    actions as a planner made for it (before, the twin's state copy failed in MuJoCo)."""
    from fbi_data.envs import make_env
    from pipelines.evaluate import ExpertPlanner, simulator_state
    from pipelines.ppo_train import load_agent

    agent, acfg = load_agent(tiny_run[0])
    env_name = acfg["args"]["env"]
    variant = zero_shot_objects()[-1]  # a chamfered cube: another mesh, so another model size
    options = {"object": variant.object, "object_scale": variant.scale, "max_steps": 10}
    live = make_env(env_name, **options)
    live.reset(seed=3)
    for _ in range(2):
        live.step(live.action_space.sample() * 0.1)
    made_for_cube = ExpertPlanner(agent, env_name, 3, {"max_steps": 10})
    made_for_it = ExpertPlanner(agent, env_name, 3, options)
    state = simulator_state(live)
    np.testing.assert_array_equal(made_for_cube(state), made_for_it(state))
    assert made_for_cube.twin.config == live.config
