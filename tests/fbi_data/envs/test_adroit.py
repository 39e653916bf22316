"""Adroit tasks rebuilt on the gymnasium-robotics assets."""

from __future__ import annotations

import numpy as np
import pytest

from fbi_data.envs import make_env
from fbi_data.envs.adroit import AdroitConfig

#: observation and action widths of the gymnasium-robotics originals
SHAPES = {"adroit-door": (39, 28), "adroit-hammer": (46, 26), "adroit-pen": (45, 24)}


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_loads_and_steps(name):
    env = make_env(name)
    obs, info = env.reset(seed=0)
    assert obs.shape == (SHAPES[name][0],) and env.action_space.shape == (SHAPES[name][1],)
    for _ in range(3):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert np.all(np.isfinite(obs)) and np.isfinite(r)
    assert info["goal_achieved"] is False and not term


def test_door_success_needs_more_than_25_achieved_steps():
    env = make_env("adroit-door")
    env.reset(seed=0)
    hinge = env.model.jnt_qposadr[env.model.joint("door_hinge").id]
    for k in range(26):
        env.data.qpos[hinge], env.data.qvel[:] = 1.5, 0.0  # hold the door open
        _, r, _, _, info = env.step(np.zeros(env.action_space.shape))
        assert info["goal_achieved"]
        assert info["is_success"] == (k == 25)
    assert r > 10  # the dense reward's opening bonuses


def test_reset_randomises_the_task():
    env = make_env("adroit-pen")
    env.reset(seed=0)
    q0 = env.model.body_quat[env.target_body].copy()
    env.reset(seed=1)
    assert not np.allclose(q0, env.model.body_quat[env.target_body])
    with pytest.raises(ValueError, match="AdroitConfig.task"):
        AdroitConfig(task="relocate")
