"""collect.py writes fbi-rl files that validate and replay in their own model_xml."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from fbi_data.mjmodel.files import compile_model_xml
from fbi_data.trajectory import read_trajectory, validate_file
from pipelines.collect import collect, main
from pipelines.ppo_train import load_agent

ZERO = lambda obs: np.zeros(20)  # noqa: E731


def test_collect_from_checkpoint_writes_a_valid_file(tiny_run, tmp_path):
    run_dir, _ = tiny_run
    out = tmp_path / "rl.h5"
    assert main(["--checkpoint", str(run_dir), "--episodes", "2", "--out", str(out), "--no-progress"]) == 0
    report = validate_file(out)
    assert report.ok, report.format()
    header, eps = read_trajectory(out)
    agent, _ = load_agent(run_dir)
    assert len(eps) == 2 and header.model_xml and header.control_hz == 25
    for ep in eps:
        assert ep.num_frames == 9  # 8 steps + the terminal state
        assert ep.qpos.shape[1] == 31 and ep.ctrl.shape[1] == 20 and ep.goal_pose.shape == (7,)
        assert np.all(np.abs(ep.actions) <= 1)


def test_recorded_states_replay_in_model_xml(tmp_path):
    out = tmp_path / "rl.h5"
    collect(ZERO, "inhand-push", out, episodes=1, env_options={"max_steps": 5}, progress=False)
    header, (ep,) = read_trajectory(out)
    m = compile_model_xml(header.model_xml)
    d = mujoco.MjData(m)
    adr = [m.jnt_qposadr[m.joint(n).id] for n in header.joint_names]
    np.testing.assert_array_equal(ep.hand_qpos, ep.qpos[:, adr])
    for t in range(ep.num_frames - 1):  # state t + ctrl t for 20 x 2 ms gives state t+1
        d.qpos[:], d.qvel[:], d.ctrl[:] = ep.qpos[t], ep.qvel[t], ep.ctrl[t]
        for _ in range(20):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(d.qpos, ep.qpos[t + 1], atol=1e-4)


def test_only_success_keeps_successful_episodes(tmp_path):
    solved = {"max_steps": 4, "goal_angle": (0.0, 0.0)}  # goal = start: success on the first step
    s = collect(ZERO, "inhand-reorient", tmp_path / "a.h5", 2, solved, only_success=True, progress=False)
    assert s["episodes"] == 2 and s["attempts"] == 2
    _, eps = read_trajectory(tmp_path / "a.h5")
    assert all(ep.success for ep in eps) and all(ep.step_success[-1] for ep in eps)
    s = collect(ZERO, "inhand-reorient", tmp_path / "b.h5", 2, {"max_steps": 4}, only_success=True,
                max_attempts=2, progress=False)
    assert s["episodes"] == 0 and s["attempts"] == 2 and s["success@0.1"] == 0.0


def test_early_success_holds_the_last_target_until_min_frames(tmp_path):
    solved = {"max_steps": 4, "goal_angle": (0.0, 0.0), "success_hold_steps": 1}  # success on the first step
    seq = iter(np.linspace(-0.2, 0.2, 20)[None].repeat(50, 0))  # a new action per policy call
    s = collect(lambda obs: next(seq), "inhand-reorient", tmp_path / "h.h5", 1, solved, only_success=True,
                progress=False, min_frames=16)
    assert s["episodes"] == 1
    _, (ep,) = read_trajectory(tmp_path / "h.h5")
    # 1 policy step, 14 held steps, the terminal state; max_steps does not cut the hold
    assert ep.num_frames == 16 and ep.extra_attrs["hold_steps"] == 14 and ep.success
    np.testing.assert_array_equal(ep.actions, np.repeat(ep.actions[:1], 16, 0))
    assert not np.allclose(ep.qpos[1], ep.qpos[-1])  # the physics ran on: states are recorded, not copied
    collect(ZERO, "inhand-reorient", tmp_path / "n.h5", 1, solved, progress=False, min_frames=0)
    _, (ep,) = read_trajectory(tmp_path / "n.h5")
    assert ep.num_frames == 2 and ep.extra_attrs["hold_steps"] == 0
    collect(ZERO, "inhand-reorient", tmp_path / "t.h5", 1, {"max_steps": 4}, progress=False, min_frames=16)
    _, (ep,) = read_trajectory(tmp_path / "t.h5")
    assert ep.num_frames == 5 and not ep.success  # a failed (truncated) episode is not extended


def test_action_ema_runs_and_records_a_moving_average_of_the_policy(tmp_path):
    signs = iter(np.tile([1.0, -1.0], 10))  # a bang-bang policy: +1, -1, +1, ...
    bang = lambda obs: np.full(20, next(signs))  # noqa: E731
    collect(bang, "inhand-push", tmp_path / "s.h5", 1, {"max_steps": 5}, progress=False, action_ema=0.5)
    _, (ep,) = read_trajectory(tmp_path / "s.h5")
    # a_0 = +1, a_t = 0.5 * policy_t + 0.5 * a_{t-1}; the terminal frame repeats the last action
    want = [1.0, 0.0, 0.5, -0.25, 0.375]
    np.testing.assert_allclose(ep.actions[:5, 0], want)
    np.testing.assert_allclose(ep.actions[5], ep.actions[4])
    assert ep.extra_attrs["action_ema"] == 0.5
    env_ctrl = ep.ctrl[:5, 0]  # the env ran the averaged actions, not the policy's
    assert len(np.unique(np.round(env_ctrl, 6))) == 5
    with pytest.raises(ValueError, match="action_ema"):
        collect(ZERO, "inhand-push", tmp_path / "x.h5", 1, progress=False, action_ema=0.0)
    assert not (tmp_path / "x.h5").exists()


def test_execution_noise_runs_noisy_actions_and_records_the_labels(tmp_path):
    from fbi_data.envs import make_env

    half = lambda obs: np.full(20, 0.5)  # noqa: E731
    opts = {"max_steps": 6}
    for name, noise in (("a", 0.3), ("b", 0.3), ("c", 0.0)):
        collect(half, "inhand-push", tmp_path / f"{name}.h5", 2, opts, progress=False, execution_noise=noise)
    (_, eps_a), (_, eps_b), (_, eps_c) = (read_trajectory(tmp_path / f"{n}.h5") for n in "abc")
    env = make_env("inhand-push", **opts)
    label_ctrl = env.action_to_ctrl(np.full(20, 0.5))
    for ep_a, ep_b, ep_c in zip(eps_a, eps_b, eps_c):
        np.testing.assert_array_equal(ep_a.actions, 0.5)  # the file holds the labels, not what ran
        ran = ep_a.ctrl[:-1]  # the env ran label + noise: every step's ctrl differs from the label's
        assert np.all(np.abs(ran - label_ctrl).max(1) > 0)
        np.testing.assert_array_equal(ep_a.ctrl, ep_b.ctrl)  # the noise is drawn from the episode's seed
        assert not np.allclose(ep_a.qpos, ep_c.qpos)  # and it moved the hand off the noise-free path
        np.testing.assert_allclose(ep_c.ctrl[:-1], np.broadcast_to(label_ctrl, ep_c.ctrl[:-1].shape))
        assert ep_a.extra_attrs["execution_noise"] == 0.3
    assert not np.array_equal(eps_a[0].ctrl, eps_a[1].ctrl)  # each episode its own noise
    with pytest.raises(ValueError, match="execution_noise"):
        collect(ZERO, "inhand-push", tmp_path / "x.h5", 1, progress=False, execution_noise=-0.1)
    assert not (tmp_path / "x.h5").exists()
