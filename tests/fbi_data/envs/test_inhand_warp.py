"""Batched MuJoCo Warp in-hand env against the CPU env, on Warp's CPU device (4 worlds).

The first run in a fresh Warp kernel cache compiles mujoco_warp's kernels for the CPU
(about 65 s on a 2-core machine); later runs load them from the cache (~/.cache/warp).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco_warp")

from fbi_data.envs.inhand import InHandConfig, InHandEnv  # noqa: E402
from fbi_data.envs.inhand_warp import InHandWarpEnv, WarpConfig, make_warp_env, quat_angle_between, quat_mul  # noqa: E402
from fbi_data.transforms import quat_angle_between as np_angle  # noqa: E402
from fbi_data.transforms import quat_mul as np_mul  # noqa: E402

N = 4
CONFIG = InHandConfig(task="push", max_steps=4)


@pytest.fixture(scope="module")
def warp_env():
    return InHandWarpEnv(CONFIG, WarpConfig(num_envs=N, device="cpu", bank_size=N, seed=0))


def cpu_envs_and_start(env: InHandWarpEnv) -> list[InHandEnv]:
    """N CPU envs reset with seeds 0..N-1; the Warp worlds start from their settled states."""
    cpu = [InHandEnv(CONFIG) for _ in range(N)]
    obs = [e.reset(seed=s)[0] for s, e in enumerate(cpu)]
    f = lambda x: torch.tensor(np.stack(x), dtype=torch.float32)  # noqa: E731
    env.start_episodes(torch.ones(N, dtype=torch.bool), f([e.data.qpos for e in cpu]), f([e.data.qvel for e in cpu]),
                       f([e.goal_pose for e in cpu]), f([e.data.qacc_warmstart for e in cpu]))
    np.testing.assert_allclose(env.observation().numpy(), np.stack(obs), atol=1e-6)
    return cpu


def test_first_steps_match_cpu_mujoco(warp_env):
    """Same model, state and actions: Warp's qpos follows CPU MuJoCo's. Tolerances: with the
    hand holding its pose the two agree to float32 rounding (~1e-6); moderate actions
    (20 % of the range) move the fingers by up to ~1e-4 rad more, from float32 and the
    solvers' stopping points. The object bound, 10 um, is 1 % of the 1 mm push threshold.
    Full-range random actions drive fingers into each other, where CPU MuJoCo makes two
    contacts for parallel capsules and MJWarp one: not a parity case."""
    env = warp_env
    cpu = cpu_envs_and_start(env)
    hand, oq = env.cpu_env.hand_qpos_adr, env.cpu_env._oq
    rng = np.random.default_rng(0)
    for t in range(CONFIG.max_steps - 1):
        a = (0.2 * rng.uniform(-1, 1, (N, env.act_dim))).astype(np.float32)
        ref = [e.step(a[i]) for i, e in enumerate(cpu)]
        obs, reward, term, trunc, info = env.step(torch.from_numpy(a))
        qc, qw = np.stack([e.data.qpos for e in cpu]), env.qpos.numpy()
        np.testing.assert_allclose(qw[:, hand], qc[:, hand], atol=5e-4, err_msg=f"hand joints, step {t}")
        np.testing.assert_allclose(qw[:, oq : oq + 3], qc[:, oq : oq + 3], atol=1e-5, err_msg=f"object position, step {t}")
        np.testing.assert_allclose(qw[:, oq + 3 : oq + 7], qc[:, oq + 3 : oq + 7], atol=1e-4, err_msg=f"object quat, step {t}")
        assert obs.shape == (N, env.obs_dim) and obs.dtype == torch.float32 and reward.shape == (N,)
        # positions, poses, errors and actions tightly; velocities (rad/s, m/s) loosely
        o_cpu = np.stack([r[0] for r in ref])
        np.testing.assert_allclose(obs.numpy(), o_cpu, atol=0.05)
        np.testing.assert_allclose(info["error"].numpy(), [r[4]["error"] for r in ref], atol=1e-5)
        # push reward = 1000 x error progress (m) - action rate: 1e-5 m error -> 0.01
        np.testing.assert_allclose(reward.numpy(), [r[1] for r in ref], atol=0.02)
        assert term.tolist() == [r[2] for r in ref] and trunc.tolist() == [r[3] for r in ref]
        assert not info["is_success"].any() and not info["dropped"].any()


def test_time_limit_autoresets_from_the_bank(warp_env):
    env = warp_env
    env.reset(seed=3)
    zero = torch.zeros((N, env.act_dim))
    for _ in range(CONFIG.max_steps - 1):
        obs, _, term, trunc, info = env.step(zero)
        assert not (term | trunc).any()
    obs, _, term, trunc, info = env.step(zero)
    assert trunc.all() and not term.any()
    assert not torch.equal(info["final_obs"], obs)  # the final obs is not the new episode's
    assert (env.steps == 0).all()
    j = 2 * len(env.cpu_env.hand_qpos_adr)  # object position relative to the episode's settled start: zero at a reset
    assert torch.equal(obs[:, j : j + 3], torch.zeros((N, 3))) and info["final_obs"][:, j : j + 3].abs().max() > 0
    assert torch.equal(obs[:, -env.act_dim :], zero)  # previous action cleared


def test_resets_are_seeded_and_goals_follow_the_config(warp_env):
    env = warp_env
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    c, _ = env.reset(seed=6)
    assert torch.equal(a, b) and not torch.equal(a, c)
    dist = torch.linalg.vector_norm(env.goal_pose[:, :2] - env.object_pose[:, :2], dim=1).numpy()
    lo, hi = CONFIG.push_radius
    assert np.all((dist >= lo - 1e-6) & (dist <= hi + 1e-6))
    # settled starts: the objects rest on the palm (the CPU env's settled height, ~0.175 m)
    z, ov = env.bank_qpos[:, env.cpu_env._oq + 2].numpy(), env.cpu_env._ov
    assert np.all(np.abs(z - 0.175) < 0.005) and env.bank_qvel[:, ov : ov + 3].abs().max() < 0.05


def test_domain_randomisation_is_per_world():
    env = make_warp_env("inhand-reorient", WarpConfig(num_envs=N, device="cpu", bank_size=N),
                        mass_range=(0.5, 1.5), friction_range=(0.7, 1.3))
    env.reset(seed=0)
    b = env.cpu_env._obj_body
    k = env._body_mass[:, b].numpy() / env.cpu_env._nominal_mass
    assert env._body_mass.shape[0] == N and np.all((k >= 0.5) & (k <= 1.5)) and np.ptp(k) > 0.01
    f = env._geom_friction[:, env._obj_geoms, 0].numpy() / env.cpu_env._nominal_friction
    assert np.all((f >= 0.7 - 1e-6) & (f <= 1.3 + 1e-6)) and np.allclose(f, f[:, :1])  # one scale per world
    obs, reward, *_ = env.step(torch.zeros((N, env.act_dim)))
    assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
    with pytest.raises(KeyError, match="no MuJoCo Warp version"):
        make_warp_env("adroit-door")


def test_torch_quaternion_ops_match_numpy():
    q = np.random.default_rng(0).normal(size=(2, 16, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    a, b = torch.from_numpy(q[0]), torch.from_numpy(q[1])
    np.testing.assert_allclose(quat_mul(a, b).numpy(), np_mul(q[0], q[1]), atol=1e-12)
    np.testing.assert_allclose(quat_angle_between(a, b).numpy(), np_angle(q[0], q[1]), atol=1e-9)


def test_setup_is_timed_by_part(warp_env):
    """What benchmarks/env_throughput.py prints: the scene, model upload, kernel loads, the settled bank (no CUDA
    graph on a CPU)."""
    parts = warp_env.setup_s
    assert set(parts) == {"scene", "model", "kernels", "bank"}
    assert all(v > 0 for v in parts.values())
