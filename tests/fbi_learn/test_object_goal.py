"""The object's motion to its goal from a partial cloud (policy.object_goal) and the policy's goal inputs."""

import numpy as np
import pytest
import torch

from fbi_data.transforms import quat_from_axis_angle, quat_to_matrix
from fbi_learn.object_goal import N_FEATURES, object_to_goal


def _cube_surface(rng, n, half=0.0125):
    """Points on a cube's surface (m), uniform over the faces."""
    p = rng.uniform(-half, half, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = half * rng.choice([-1.0, 1.0], n)
    return p


def test_a_partial_view_fitted_onto_the_goal_gives_the_motion_of_its_centroid():
    rng = np.random.default_rng(0)
    goal_rot, goal_pos = quat_to_matrix(quat_from_axis_angle([0, 0, 1], 0.3)), np.array([0.02, -0.01, 0.05])
    full = _cube_surface(rng, 4000)
    goal = full[rng.choice(4000, 256, replace=False)] @ goal_rot.T + goal_pos  # the whole goal surface
    now_pos = np.array([0.005, 0.003, 0.05])
    now = full @ quat_to_matrix(quat_from_axis_angle([0, 0, 1], 0.1)).T + now_pos
    seen = now[(now[:, 2] > now_pos[2] + 0.012) | (now[:, 0] > now_pos[0] + 0.012)][:120]  # top and one side
    hand = rng.uniform(-0.05, 0.05, (136, 3))  # other bodies' points: segment 1
    cloud = np.concatenate([seen, hand])
    segment = np.r_[np.zeros(len(seen)), np.ones(len(hand))]
    f = object_to_goal(torch.tensor(cloud[None], dtype=torch.float32), torch.tensor(segment[None]),
                       torch.tensor(goal[None], dtype=torch.float32))[0].numpy()
    assert f.shape == (N_FEATURES,)
    # truth: the rigid motion now -> goal applied to the visible centroid
    r = goal_rot @ quat_to_matrix(quat_from_axis_angle([0, 0, 1], 0.1)).T
    c = seen.mean(0)
    truth = (r @ (c - now_pos) + goal_pos) - c
    assert np.linalg.norm(f[:3] / 100.0 - truth) < 0.001  # within 1 mm
    c0, c1 = f[3:6], f[6:9]
    np.testing.assert_allclose([c0 @ c0, c1 @ c1, c0 @ c1], [1, 1, 0], atol=1e-5)  # two columns of a rotation
    # the 0.2 rad yaw is found only in part (about 0.09 rad: point-to-point ICP onto 43 goal points a face
    # stops early, docs/learning.md), but on the right side
    assert 0.05 < np.arctan2(f[4], f[3]) <= 0.2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_the_fit_on_cuda_is_the_cpu_fit():  # a CUDA fit's cache runs the ICP there (cache_object_goal)
    rng = np.random.default_rng(3)
    goal = torch.tensor(_cube_surface(rng, 256)[None].repeat(8, 0) + [0.01, 0.0, 0.05], dtype=torch.float32)
    cloud = torch.tensor(_cube_surface(rng, 200)[None].repeat(8, 0) + rng.uniform(-0.01, 0.01, (8, 1, 3)),
                         dtype=torch.float32)
    segment = torch.tensor(rng.integers(0, 2, (8, 200)))
    cpu = object_to_goal(cloud, segment, goal)
    torch.testing.assert_close(object_to_goal(cloud.cuda(), segment.cuda(), goal.cuda()).cpu(), cpu, atol=1e-3, rtol=0)


def test_a_frame_without_object_points_gives_no_motion():
    cloud, goal = torch.rand(2, 64, 3) * 0.05, torch.rand(2, 32, 3) * 0.05
    segment = torch.ones(2, 64, dtype=torch.int64)
    segment[1, :10] = 0
    f = object_to_goal(cloud, segment, goal)
    np.testing.assert_array_equal(f[0].numpy(), [0, 0, 0, 1, 0, 0, 0, 1, 0])
    assert torch.isfinite(f).all() and f[1, :3].abs().sum() > 0


def test_the_policy_trains_and_predicts_with_every_goal_input(tiny_store, tmp_path, fit_tiny):
    from fbi_learn.evaluate import evaluate
    from fbi_learn.train import load_run

    sets = ["policy.goal_frame=true", "policy.object_tag=true", "policy.object_goal=true"]
    run = fit_tiny(tiny_store, tmp_path / "goal", "policy", 6, sets)
    model, cfg, meta = load_run(run)
    assert cfg.policy.uses_segment and model.goal_enc is not None
    assert model.point_enc.per_point[0].in_features == 7  # xyz, three cloud tags, the object flag
    report = evaluate(run, tiny_store)
    reliance = report["summary"]["visuotactile"]["input_reliance"]
    assert set(reliance) == {"clouds and goal", "state", "tactile"} and all(np.isfinite(list(reliance.values())))


def test_true_features_are_the_true_motion_and_the_fit_comes_within_a_mm_of_them():
    from fbi_learn.object_goal import true_object_to_goal

    rng = np.random.default_rng(0)
    yaw_now, yaw_goal = 0.1, 0.3
    now_pos, goal_pos = np.array([0.005, 0.003, 0.05]), np.array([0.02, -0.01, 0.05])
    full = _cube_surface(rng, 4000)
    goal = full[rng.choice(4000, 256, replace=False)] @ quat_to_matrix(quat_from_axis_angle([0, 0, 1], yaw_goal)).T + goal_pos
    now = full @ quat_to_matrix(quat_from_axis_angle([0, 0, 1], yaw_now)).T + now_pos
    seen = now[(now[:, 2] > now_pos[2] + 0.012) | (now[:, 0] > now_pos[0] + 0.012)][:120]
    cloud = torch.tensor(np.concatenate([seen, rng.uniform(-0.05, 0.05, (136, 3))])[None], dtype=torch.float32)
    segment = torch.tensor(np.r_[np.zeros(len(seen)), np.ones(136)][None])
    pose = lambda p, yaw: torch.tensor(np.r_[p, quat_from_axis_angle([0, 0, 1], yaw)][None], dtype=torch.float32)  # noqa: E731
    f = true_object_to_goal(cloud, segment, pose(now_pos, yaw_now), pose(goal_pos, yaw_goal))[0].numpy()
    c = seen.mean(0)
    r = quat_to_matrix(quat_from_axis_angle([0, 0, 1], yaw_goal - yaw_now))
    np.testing.assert_allclose(f[:3] / 100.0, r @ (c - now_pos) + goal_pos - c, atol=1e-6)
    np.testing.assert_allclose(np.c_[f[3:6], f[6:9]], r[:, :2], atol=1e-6)
    fit = object_to_goal(cloud, segment, torch.tensor(goal[None], dtype=torch.float32))[0].numpy()
    assert np.linalg.norm((fit[:3] - f[:3]) / 100.0) < 0.001
    empty = true_object_to_goal(cloud, torch.ones_like(segment), pose(now_pos, yaw_now), pose(goal_pos, yaw_goal))
    np.testing.assert_array_equal(empty[0].numpy(), [0, 0, 0, 1, 0, 0, 0, 1, 0])


def test_the_policy_trains_its_goal_input_on_the_true_poses_and_runs_it_on_the_fit(replayed_store, tiny_store,
                                                                                    tmp_path, fit_tiny):
    from fbi_learn.config import make_config
    from fbi_learn.dataset import WindowDataset, open_store, required_keys
    from fbi_learn.object_goal import true_object_to_goal
    from fbi_learn.train import load_run

    with pytest.raises(ValueError, match="object_goal_truth' needs 'policy.object_goal"):
        make_config("tiny", ["policy.object_goal_truth=true"], model="policy")
    sets = ["policy.object_goal=true", "policy.object_goal_truth=true"]
    run = fit_tiny(replayed_store, tmp_path / "truth", "policy", 4, sets)
    model, cfg, _ = load_run(run)
    store = open_store(replayed_store, required_keys("policy", cfg.policy.tactile, True, poses=True))
    batch = WindowDataset(store, np.arange(store.n_episodes), cfg.data.horizon).batch(np.arange(8))
    true = true_object_to_goal(batch["point_cloud"][:, 1], batch["segment"][:, 1], batch["object_pose"], batch["goal_pose"])
    fit = object_to_goal(batch["point_cloud"][:, 1], batch["segment"][:, 1], batch["goal"])
    torch.testing.assert_close(model.train().preprocess(batch)["object_goal"], true)
    torch.testing.assert_close(model.eval().preprocess(batch)["object_goal"], fit)
    assert not torch.equal(true, fit)
    with pytest.raises(ValueError, match="lacks required key 'data/goal_pose'"):
        fit_tiny(tiny_store, tmp_path / "old", "policy", 2, sets)


def test_a_window_s_fit_is_made_once_and_served_to_the_policy_as_made(tiny_store, tmp_path, fit_tiny, monkeypatch):
    from fbi_learn import policy as policy_module
    from fbi_learn.dataset import WindowDataset, open_store, required_keys
    from fbi_learn.policy import cache_object_goal
    from fbi_learn.train import load_run

    run = fit_tiny(tiny_store, tmp_path / "goal", "policy", 2, ["policy.object_goal=true"])
    model, cfg, _ = load_run(run)
    store = open_store(tiny_store, required_keys("policy", cfg.policy.tactile, True))
    ds = WindowDataset(store, np.arange(store.n_episodes), cfg.data.horizon)
    cache_object_goal(ds)
    first = ds.batch(np.arange(6))
    fit = object_to_goal(first["point_cloud"][:, 1], first["segment"][:, 1], first["goal"])
    torch.testing.assert_close(first["object_goal"], fit)
    calls = []  # the policy's ICP, counted
    monkeypatch.setattr(policy_module, "object_to_goal", lambda *a: calls.append(1) or object_to_goal(*a))
    again = ds.batch(np.array([5, 2, 0]))
    assert model.eval().preprocess(again)["object_goal"].equal(fit[[5, 2, 0]]) and not calls
    uncached = WindowDataset(store, np.arange(store.n_episodes), cfg.data.horizon).batch(np.array([5, 2, 0]))
    assert model.eval().preprocess(uncached)["object_goal"].equal(fit[[5, 2, 0]]) and calls == [1]
    # filled for every window at once (as a CUDA fit does before training), in chunks: the same features
    whole = WindowDataset(store, np.arange(store.n_episodes), cfg.data.horizon)
    cache_object_goal(whole)
    assert not whole._is_cached.any()  # lazy on the CPU
    whole.fill_cache(chunk=4)
    assert whole._is_cached.all() and len(calls) == 1 + -(-len(whole) // 4)
    torch.testing.assert_close(torch.from_numpy(whole.cached["object_goal"][:6]), fit)


def test_torch_quat_to_matrix_is_the_numpy_one_batched():
    from fbi_data.rotation import quat_to_matrix as quat_to_matrix_torch

    q = np.random.default_rng(1).normal(size=(2, 5, 4))  # not unit: both normalise first
    np.testing.assert_allclose(quat_to_matrix_torch(torch.tensor(q)).numpy(), quat_to_matrix(q), atol=1e-12)
