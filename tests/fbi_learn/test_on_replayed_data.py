"""fbi_learn on a tiny dataset made by the real pipeline: rollout -> fbi-data replay -> fit / eval."""

import csv
import json

import numpy as np
import pytest
import torch

from fbi_learn.evaluate import evaluate
from fbi_learn.train import load_run


def _losses(run):
    rows = list(csv.DictReader(open(run / "log.csv")))
    return [float(r["value"]) for r in rows if r["split"] == "train" and r["name"] == "loss"]


@pytest.mark.parametrize("model", ["flow2tactile", "policy"])
def test_fit_and_eval_on_a_replayed_store(replayed_store, tmp_path, fit_tiny, model):
    run = fit_tiny(replayed_store, tmp_path / model, model, 40)
    losses = _losses(run)
    assert np.isfinite(losses).all() and min(losses[-3:]) < losses[0]
    report = evaluate(run, replayed_store, device="cpu")
    text = json.dumps(report, default=str)
    assert ("f1" in text) if model == "flow2tactile" else ("mse" in text)
    # the saved run reloads to the same weights
    a, _, _ = load_run(run)
    b, _, _ = load_run(run)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)


def test_closed_loop_observes_like_replay_and_reports_success(replayed_store, tmp_path, fit_tiny):
    from fbi_data.dataset import open_dataset
    from fbi_data.envs import make_env
    from fbi_learn.closed_loop import FBIPolicy, ReplayObserver, closed_loop

    ds = open_dataset(replayed_store)
    obs_fn = ReplayObserver(dict(ds.attrs))
    env = make_env("inhand-push")
    env.reset(seed=0)
    obs_fn.observe_step(env)
    env.step(env.action_space.sample() * 0)
    obs_fn.observe_step(env)
    obs = obs_fn(env)
    K = ds.get("keypoints").shape[1]
    assert obs["point_cloud"].shape == (2, 96, 3) and obs["state"].shape == (2, 24)
    assert obs["tactile"].shape == (2, K) and obs["goal"].shape == (32, 3) and obs["keypoints"].shape == (2, K, 3)
    # the goal cloud is the object at the env's goal pose
    assert np.linalg.norm(obs["goal"].mean(0) - env.goal_pose[:3]) < 0.01

    run = fit_tiny(replayed_store, tmp_path / "policy", "policy", 10)
    chunk = FBIPolicy(run, "visuotactile")(obs)
    assert chunk.shape == (8, 20) and np.all(np.isfinite(chunk))
    # action_steps: the first k of the same prediction (the same sampling noise), up to the horizon after t-1
    np.testing.assert_array_equal(FBIPolicy(run, "visuotactile", action_steps=3)(obs), chunk[:3])
    assert FBIPolicy(run, "visuotactile", action_steps=15)(obs).shape == (15, 20)
    with pytest.raises(ValueError, match=r"action_steps must be in \[1, data.horizon - 1 = 15\]"):
        FBIPolicy(run, "visuotactile", action_steps=16)
    res = closed_loop(run, "inhand-push", episodes=1, seeds=(0,))
    r = res["visuotactile"]
    assert 0.0 <= r["success_mean"] <= 1.0 and r["seeds"] == [0]


def test_closed_loop_starts_every_episode_with_its_own_first_frame(replayed_store):
    """Regression (issue 34): the observer detected a new episode by ``env.data.time == 0``, which is
    never true after the reset's settle time, so every episode after the first saw the previous
    episode's last frame as its t-1."""
    from fbi_data.dataset import open_dataset
    from fbi_data.envs.closed_loop import SmoothingConfig, run_episode
    from fbi_data.envs.inhand import InHandEnv
    from fbi_learn.closed_loop import ReplayObserver

    firsts = []

    class FirstStates:
        def reset(self, seed):
            self.first = True

        def __call__(self, obs):
            if self.first:
                firsts.append(obs["state"].copy())
                self.first = False
            return np.zeros((1, 20))

    env = InHandEnv(task="push", max_steps=3)
    obs_fn = ReplayObserver(dict(open_dataset(replayed_store).attrs))
    for seed in (7, 8):
        run_episode(env, FirstStates(), seed, obs_fn, SmoothingConfig())
    env.reset(seed=8)
    assert env.data.time > 0  # the settle time: what the old test for a reset missed
    for state in firsts:  # (2, J): t-1 and t of the first observation are the same settled frame
        np.testing.assert_array_equal(state[0], state[1])
    np.testing.assert_allclose(firsts[1][1], env.hand_qpos, atol=1e-6)


def test_an_episodes_observations_depend_on_its_seed_alone(replayed_store):
    """The observer's noise (depth noise, point sampling) is drawn from the episode's seed and step, so an
    episode observes the same clouds whether other episodes ran before it or not (what lets the closed loop
    run its blocks in several processes)."""
    from fbi_data.dataset import open_dataset
    from fbi_data.envs.closed_loop import SmoothingConfig, run_episode
    from fbi_data.envs.inhand import InHandEnv
    from fbi_learn.closed_loop import ReplayObserver

    clouds: list = []

    class Clouds:
        def __call__(self, obs):
            clouds.append(obs["point_cloud"].copy())
            return np.zeros((1, 20))

    env, attrs = InHandEnv(task="push", max_steps=3), dict(open_dataset(replayed_store).attrs)
    run_episode(env, Clouds(), 11, ReplayObserver(attrs), SmoothingConfig())
    alone = list(clouds)
    clouds.clear()
    after_another = ReplayObserver(attrs)
    run_episode(env, Clouds(), 10, after_another, SmoothingConfig())
    before = len(clouds)
    run_episode(env, Clouds(), 11, after_another, SmoothingConfig())
    assert len(alone) == len(clouds) - before == 3
    for a, b in zip(alone, clouds[before:], strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(clouds[0], alone[0])  # another seed: other noise


def test_closed_loop_in_worker_processes_gives_the_one_process_result(replayed_store, tmp_path, fit_tiny):
    """``closed_loop(workers=2)``: the (object, seed) blocks in two spawned processes, the result equal to the
    one-process run's in every field (both with one torch thread)."""
    from fbi_learn.closed_loop import closed_loop

    run = fit_tiny(replayed_store, tmp_path / "policy", "policy", 10)
    protocol = dict(episodes=2, seeds=(0, 1), env_options={"max_steps": 4}, reference=True, action_steps=2)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = closed_loop(run, "inhand-push", **protocol)
    finally:
        torch.set_num_threads(threads)
    two = closed_loop(run, "inhand-push", workers=2, **protocol)
    assert list(two) == list(one) == ["visuotactile", "random actions"]
    assert two == one
    assert one["visuotactile"]["seeds"] == [0, 1] and len(one["visuotactile"]["objects"]["cube"]["per_seed"]) == 2


def test_eval_env_from_the_command_line_prints_each_seed_and_a_random_reference(replayed_store, tmp_path, fit_tiny,
                                                                                  capsys):
    from fbi_learn.cli import main

    run = fit_tiny(replayed_store, tmp_path / "policy", "policy", 4)
    assert main(["eval", str(run), "--env", "inhand-push", "--seeds", "3", "4", "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "visuotactile: success over 2 seeds x 1 episodes in inhand-push (first touch / held)" in out
    assert "cube, seed 3:" in out and "cube, seed 4:" in out and out.count("mean ± std:") == 2
    assert "random actions: success over 2 seeds" in out
    saved = json.loads((run / "closed_loop_inhand-push.json").read_text())
    assert set(saved) == {"visuotactile", "random actions"} and saved["visuotactile"]["seeds"] == [3, 4]
    with pytest.raises(SystemExit):
        main(["eval", str(run), "--env", "inhand-push", "--action-steps", "0"])
    assert "--action-steps" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", str(run), "--env", "inhand-push", "--workers", "0"])
    assert "--workers" in capsys.readouterr().err


def test_cloud_state_observer_estimates_the_goal_from_the_rendered_clouds(replayed_store):
    """The rigid fit of the rendered object points onto the goal cloud gives the state baseline its
    goal-minus-object position and relative rotation: within a few mm and degrees of the true ones."""
    from fbi_data.dataset import open_dataset
    from fbi_data.envs.inhand import InHandEnv
    from fbi_learn.closed_loop import CloudStateObserver
    from fbi_learn.state_bc import StateBCConfig, StateObserver, position_columns

    attrs = dict(open_dataset(replayed_store).attrs)
    with pytest.raises(ValueError, match="object_features 'relative'"):
        CloudStateObserver(StateBCConfig(), attrs)
    # the tables' camera resolution and points (the fixture's small camera and 96 points see the cube coarsely)
    attrs["cameras"] = [{**attrs["cameras"][0], "width": 320, "height": 288, "fx": 252.0, "fy": 252.0, "cx": 160.0, "cy": 144.0}]
    attrs["vision"], attrs["num_points"] = {**attrs["vision"], "num_points": 256, "goal_points": 256}, 256
    cfg = StateBCConfig(object_features="relative")
    env = InHandEnv(task="push", max_steps=3)
    for seed in (3, 4, 5):
        env.reset(seed=seed)
        cloud, exact = CloudStateObserver(cfg, attrs), StateObserver(cfg)
        for obs_fn in (cloud, exact):
            obs_fn.reset()
            obs_fn.observe_step(env)
        seen, truth = cloud(env)["features"], exact(env)["features"]
        pos, rel = position_columns(len(seen)), slice(len(seen) - 4, len(seen))  # the relative rotation, last
        assert 1.0 < np.linalg.norm(truth[pos][:2]) and np.linalg.norm((seen - truth)[pos][:2]) < 0.4  # cm: the goal is 12-25 mm away
        assert abs(float(seen[rel] @ truth[rel])) > np.cos(np.radians(8) / 2)  # relative rotations within 8 degrees
        np.testing.assert_array_equal(np.delete(seen, np.r_[pos, rel]), np.delete(truth, np.r_[pos, rel]))
        assert cloud.position_errors_mm[-1] == pytest.approx(10 * np.linalg.norm((seen - truth)[pos][:2]))


def test_replay_writes_the_goal_pose_and_the_closed_loop_never_observes_it(replayed_store):
    import zarr

    from fbi_data.dataset import open_dataset
    from fbi_data.envs.inhand import InHandEnv
    from fbi_data.trajectory import read_trajectory
    from fbi_learn.closed_loop import ReplayObserver

    _, eps = read_trajectory(replayed_store.parent / "rl.h5")
    root = zarr.open_group(str(replayed_store), mode="r")
    np.testing.assert_allclose(root["data/goal_pose"][:], np.concatenate([e.goal_pose_per_frame() for e in eps]), atol=1e-6)
    env = InHandEnv(task="push", max_steps=2)
    env.reset(seed=0)
    obs_fn = ReplayObserver(dict(open_dataset(replayed_store).attrs))
    obs_fn.observe_step(env)
    obs = obs_fn(env)
    assert {"goal", "point_cloud", "state"} <= set(obs) and not {"object_pose", "goal_pose", "action"} & set(obs)
