"""In-hand environments: API, determinism, success math, drop, randomisation."""

from __future__ import annotations

import numpy as np
import pytest

from fbi_data.envs import list_envs, make_env
from fbi_data.envs.inhand import InHandConfig, task_error
from fbi_data.transforms import quat_from_axis_angle, quat_mul


@pytest.fixture(scope="module")
def reorient():
    return make_env("inhand-reorient")


@pytest.fixture(scope="module")
def push():
    return make_env("inhand-push")


def test_registry_lists_all_tasks():
    assert set(list_envs()) == {"inhand-reorient", "inhand-push", "adroit-door", "adroit-hammer", "adroit-pen"}
    with pytest.raises(KeyError, match="unknown environment"):
        make_env("inhand-juggle")
    with pytest.raises(ValueError, match="bad options"):
        make_env("inhand-push", no_such_option=1)


@pytest.mark.parametrize("name", ["reorient", "push"])
def test_reset_step_shapes(name, request):
    env = request.getfixturevalue(name)
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape and obs.dtype == np.float32
    assert env.action_space.shape == (env.model.nu,)
    obs, r, term, trunc, info = env.step(np.zeros(env.model.nu))
    assert obs.shape == env.observation_space.shape and np.all(np.isfinite(obs))
    assert isinstance(r, float) and np.isfinite(r)
    assert {"error", "min_error", "is_success", "dropped"} <= set(info)
    assert all(f"success@{t:g}" in info for t in env.config.report_thresholds)


def test_same_seed_same_episode():
    a, b = make_env("inhand-reorient"), make_env("inhand-reorient")
    actions = np.random.default_rng(1).uniform(-1, 1, size=(5, a.model.nu))
    runs = []
    for env in (a, b):
        obs = [env.reset(seed=7)[0]]
        obs += [env.step(act)[0] for act in actions]
        runs.append(np.stack(obs))
    np.testing.assert_array_equal(runs[0], runs[1])
    other = a.reset(seed=8)[0]
    assert not np.allclose(other, runs[0][0])


def test_action_mapping_is_anchored_at_base_pose(reorient):
    env = reorient
    np.testing.assert_allclose(env.action_to_ctrl(np.zeros(env.model.nu)), env.ctrl_base)
    np.testing.assert_allclose(env.action_to_ctrl(np.ones(env.model.nu)), env.ctrl_hi)
    np.testing.assert_allclose(env.action_to_ctrl(-np.ones(env.model.nu)), env.ctrl_lo)
    a = np.random.default_rng(0).uniform(-1, 1, env.model.nu)
    np.testing.assert_allclose(env.ctrl_to_action(env.action_to_ctrl(a)), a, atol=1e-9)


def test_error_math():
    q0 = quat_from_axis_angle([0, 0, 1], 0.3)
    pose = np.concatenate([[1.0, 0.9, 0.2], q0])
    goal = pose.copy()
    goal[3:] = quat_mul(quat_from_axis_angle([1, 0, 0], 0.09), q0)
    assert task_error("reorient", pose, goal) == pytest.approx(0.09, abs=1e-9)
    goal[:3] = pose[:3] + [0.003, 0.004, 0.05]  # height does not count for push
    assert task_error("push", pose, goal) == pytest.approx(0.005, abs=1e-12)


@pytest.mark.parametrize("name", ["reorient", "push"])
def test_goals_start_unsolved_and_z_goals_rotate_about_palm_normal(name, request):
    env = request.getfixturevalue(name)
    for seed in range(4):
        _, info = env.reset(seed=seed)
        assert info["error"] > max(env.config.report_thresholds)
        assert not info["is_success"]
        if name == "reorient":
            rel = quat_mul(env.goal_pose[3:], env.object_pose[3:] * [1, -1, -1, -1])
            assert np.abs(rel[1:3]).max() < 1e-9  # no x/y component: a yaw
            np.testing.assert_allclose(env.goal_pose[:3], env.object_pose[:3])


def test_success_terminates_once_held_and_reports_thresholds(push):
    env = push
    env.reset(seed=0)
    env.goal_pose = env.object_pose  # goal reached on the next step if the object stays put
    hold = env.config.success_hold_steps
    assert hold == 5
    for step in range(1, hold + 1):
        _, r, term, trunc, info = env.step(np.zeros(env.model.nu))
        assert info["error"] < env.config.success_threshold
        assert info["is_success"] and info["success@0.001"] and info["success@0.01"]
        assert term == info["is_success_held"] == (step == hold)  # ends once the success has held
        assert r > env.config.reward_success / 2


def test_a_pass_through_the_goal_is_a_first_touch_not_a_held_success(push):
    env = push
    env.reset(seed=0)
    env.goal_pose = env.object_pose
    _, _, term, _, info = env.step(np.zeros(env.model.nu))
    assert info["is_success"] and not info["is_success_held"] and not term
    env.goal_pose = env.object_pose + np.r_[0.01, 0, 0, 0, 0, 0, 0]  # the object is now 10 mm off
    for _ in range(6):
        _, _, term, trunc, info = env.step(np.zeros(env.model.nu))
    assert info["is_success"] and not info["is_success_held"] and not term


def test_drop_terminates_with_penalty(reorient):
    env = reorient
    env.reset(seed=0)
    oq = env.scene.object_qpos_adr
    env.data.qpos[oq + 2] -= 0.1  # object below the palm
    env.data.qpos[oq] += 0.2
    _, r, term, trunc, info = env.step(np.zeros(env.model.nu))
    assert term and info["dropped"] and not info["is_success"]
    assert r < -env.config.reward_drop / 2


def test_domain_randomisation_changes_mass_and_friction():
    env = make_env("inhand-reorient", mass_range=(2.0, 2.0), friction_range=(0.5, 0.5))
    env.reset(seed=0)
    b, g = env._obj_body, env._obj_geoms
    assert env.model.body_mass[b] == pytest.approx(2.0 * env._nominal_mass)
    np.testing.assert_allclose(env.model.geom_friction[g, 0], 0.5 * env._nominal_friction)
    env = make_env("inhand-reorient", mass_range=(0.5, 1.5), friction_range=(0.5, 1.5))
    masses = {round(float(env.model.body_mass[b]), 9) for s in range(3) if env.reset(seed=s)}
    assert len(masses) == 3
    plain = make_env("inhand-reorient")
    plain.reset(seed=0)
    assert plain.model.body_mass[b] == pytest.approx(plain._nominal_mass)


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="InHandConfig.task"):
        InHandConfig(task="spin")
    with pytest.raises(ValueError, match="InHandConfig.mass_range"):
        InHandConfig(mass_range=(0.0, 1.0))
    with pytest.raises(ValueError, match="InHandConfig.goal_angle"):
        InHandConfig(goal_angle=(1.0, 0.5))


def test_arbitrary_goals_and_relative_actions():
    env = make_env("inhand-reorient", goal_mode="arbitrary", relative_actions=True, max_steps=3)
    tilts = []
    for seed in range(3):
        env.reset(seed=seed)
        rel = quat_mul(env.goal_pose[3:], env.object_pose[3:] * [1, -1, -1, -1])
        tilts.append(np.abs(rel[1:3]).max())
    assert max(tilts) > 0.05  # not only yaws
    before = env.data.ctrl.copy()
    np.testing.assert_allclose(env.action_to_ctrl(np.zeros(env.model.nu)), before)  # zero delta holds the target
    up = env.action_to_ctrl(np.ones(env.model.nu))
    step = env.config.relative_step * (env.ctrl_hi - env.ctrl_lo)
    np.testing.assert_allclose(up, np.minimum(before + step, env.ctrl_hi))


def test_copy_state_refuses_another_object():
    from fbi_data.envs.closed_loop import zero_shot_objects

    variant = zero_shot_objects()[-1]
    src = make_env("inhand-reorient", object=variant.object, max_steps=5)
    src.reset(seed=0)
    with pytest.raises(ValueError, match="config differs.*object"):
        make_env("inhand-reorient", max_steps=5).copy_state(src)
