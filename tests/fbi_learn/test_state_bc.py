"""The state-MLP behaviour-cloning baseline: features, training on an fbi-rl file, closed loop."""

import json

import numpy as np
import pytest

from fbi_data.envs import make_env
from fbi_data.envs.closed_loop import evaluate
from fbi_data.trajectory import read_trajectory
from fbi_learn.state_bc import (
    StateBCConfig,
    StateBCPolicy,
    StateObserver,
    degrade,
    demo_windows,
    fit_state_bc,
    position_columns,
    state_features,
)
from pipelines.collect import collect


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    rng = np.random.default_rng(0)
    out = tmp_path_factory.mktemp("bc") / "rl.h5"
    collect(lambda o: rng.uniform(-0.3, 0.3, 20), "inhand-push", out, episodes=3, env_options={"max_steps": 6},
            progress=False)
    return out


def test_features_say_where_the_goal_is():
    q0, q1 = np.zeros(3), np.array([0.1, 0.2, 0.3])
    pose, goal = np.r_[0.0, 0, 0.05, 1, 0, 0, 0], np.r_[0.01, -0.02, 0.05, 0, 0, 0, 1]
    f = state_features(q0, q1, pose, goal)
    assert f.shape == (2 * 3 + 11,)
    np.testing.assert_allclose(f[:6], [0.1, 0.2, 0.3, 0.1, 0.2, 0.3], atol=1e-7)
    np.testing.assert_allclose(f[6:9], [1.0, -2.0, 0.0], atol=1e-6)  # goal minus object, cm
    np.testing.assert_allclose(f[13:], [0, 0, 0, 1], atol=1e-7)  # the goal is a half turn about z


def test_windows_hold_the_next_actions_of_each_frame(demos):
    _, eps = read_trajectory(demos)
    x, y = demo_windows(demos, 3)
    assert len(x) == sum(ep.num_frames for ep in eps) and y.shape == (len(x), 3, 20)
    first = eps[0]
    np.testing.assert_array_equal(y[0], first.actions[:3])
    np.testing.assert_array_equal(y[first.num_frames - 1], np.repeat(first.actions[-1:], 3, 0))  # past the end


def test_fit_learns_the_demos_and_runs_in_closed_loop(demos, tmp_path):
    run = fit_state_bc(demos, tmp_path / "bc", StateBCConfig(n_action_steps=2, steps=400, batch_size=32))
    meta = json.loads((run / "config.json").read_text())
    x, y = demo_windows(demos, 2)
    policy = StateBCPolicy(run)
    pred = np.stack([policy({"features": xi}) for xi in x])
    assert np.mean((pred - y) ** 2) < 0.5 * np.mean((y - y.mean(0)) ** 2)  # better than the mean action
    assert meta["kind"] == "fbi-state-bc" and meta["frames"] == len(x)
    res = evaluate(policy, "inhand-push", episodes=1, seeds=(0,), obs_fn=StateObserver(), env_options={"max_steps": 4})
    assert 0.0 <= res["success_mean"] <= 1.0 and "success_held_mean" in res
    with pytest.raises(ValueError, match="not a state-BC run"):
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "config.json").write_text("{}")
        StateBCPolicy(tmp_path / "other")


def test_fbi_learn_eval_runs_a_state_bc_run_in_closed_loop(demos, tmp_path, capsys):
    """``fbi-learn eval RUN --env`` takes a state-BC run too: its closed loop on the simulator's state, the
    same episodes as :func:`evaluate` gives it, beside the random-action row."""
    from fbi_learn.cli import main

    run = fit_state_bc(demos, tmp_path / "bc", StateBCConfig(n_action_steps=2, steps=50, batch_size=16))
    assert main(["eval", str(run), "--env", "inhand-push", "--episodes", "2", "--seeds", "3", "--action-steps", "1"]) == 0
    out = capsys.readouterr().out
    assert "state-bc: success over 1 seeds x 2 episodes in inhand-push" in out and "random actions:" in out
    saved = json.loads((run / "closed_loop_inhand-push.json").read_text())
    direct = evaluate(StateBCPolicy(run, action_steps=1), "inhand-push", episodes=2, seeds=(3,), obs_fn=StateObserver())
    assert saved["state-bc"]["objects"] == json.loads(json.dumps(direct["objects"]))  # rates at every tolerance
    assert saved["state-bc"]["seeds"] == [3] and saved["random actions"]["episodes"] == 2
    assert main(["eval", str(run), "--env", "inhand-push", "--episodes", "1", "--seeds", "3", "--zero-shot"]) == 0
    unseen = json.loads((run / "closed_loop_inhand-push_zero_shot.json").read_text())
    assert len(unseen["state-bc"]["objects"]) == 7  # the scaled and chamfered cubes, in a file of their own
    assert json.loads((run / "closed_loop_inhand-push.json").read_text()) == saved
    capsys.readouterr()
    assert main(["eval", str(run)]) == 1  # held-out windows are a policy run's: one line says what to run instead
    assert "a state-BC run has no held-out windows to evaluate; run it in closed loop with --env" in capsys.readouterr().err


def test_degraded_features_hide_the_object_or_blur_only_its_position():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20000, 2 * 5 + 11)).astype(np.float32)
    cols = position_columns(x.shape[1])
    assert (cols.start, cols.stop) == (10, 13)
    assert degrade(x, StateBCConfig(), rng) is x
    hidden = degrade(x, StateBCConfig(object_features="none"), rng)
    np.testing.assert_array_equal(hidden[:, :10], x[:, :10])
    assert not hidden[:, 10:].any()
    relative = degrade(x, StateBCConfig(object_features="relative"), rng)  # no quaternion of the object's own
    assert not relative[:, 13:17].any()
    np.testing.assert_array_equal(np.delete(relative, np.s_[13:17], 1), np.delete(x, np.s_[13:17], 1))
    noisy = degrade(x, StateBCConfig(position_noise=0.002), rng)  # 2 mm = 0.2 in the features' cm
    np.testing.assert_array_equal(np.delete(noisy, np.s_[10:13], 1), np.delete(x, np.s_[10:13], 1))
    np.testing.assert_allclose((noisy - x)[:, cols].std(0), 0.2, rtol=0.05)
    with pytest.raises(ValueError, match="position_noise"):
        StateBCConfig(position_noise=-1.0)
    with pytest.raises(ValueError, match="object_features"):
        StateBCConfig(object_features="all")


def test_a_noisy_baseline_trains_on_noisy_positions_and_observes_them(demos, tmp_path):
    cfg = StateBCConfig(n_action_steps=2, steps=50, batch_size=16, position_noise=0.004)
    policy = StateBCPolicy(fit_state_bc(demos, tmp_path / "noisy", cfg))
    assert policy.config == cfg
    env = make_env("inhand-push", max_steps=4)
    env.reset(seed=0)
    exact, seen = StateObserver()(env)["features"], StateObserver(policy.config, seed=3)(env)["features"]
    cols = position_columns(len(exact))
    np.testing.assert_array_equal(np.delete(seen, np.s_[cols], 0), np.delete(exact, np.s_[cols], 0))
    assert np.abs(seen[cols] - exact[cols]).max() > 0
    blind = StateBCPolicy(fit_state_bc(demos, tmp_path / "blind", StateBCConfig(n_action_steps=2, steps=50,
                                                                                 object_features="none")))
    assert not StateObserver(blind.config)(env)["features"][cols.start:].any()
