"""Closed-loop evaluation: protocol, smoothing math, PPO as a chunk policy, object variants."""

from __future__ import annotations

import numpy as np
import pytest

from fbi_data.envs import make_env
from fbi_data.envs.closed_loop import (
    ActionSmoother,
    ObjectVariant,
    SmoothingConfig,
    evaluate,
    format_table,
    zero_shot_objects,
)
from fbi_data.envs.seeds import eval_seed
from pipelines.evaluate import RAW, PPOPolicy, ScriptedChunkPolicy
from pipelines.ppo_train import load_agent

OPTS = {"max_steps": 6}


def test_ppo_chunk_policy_matches_direct_rollout(tiny_run):
    agent, _ = load_agent(tiny_run[0])
    res = evaluate(PPOPolicy(agent), "inhand-push", episodes=2, seeds=(0, 1), smoothing=RAW, env_options=OPTS)
    env = make_env("inhand-push", **OPTS)
    errors = []
    for s in (0, 1):
        for i in range(2):
            obs, _ = env.reset(seed=eval_seed(s, i))
            done = False
            while not done:
                obs, _, term, trunc, info = env.step(agent.act(obs[None])[0])
                done = term or trunc
            errors.append(info["min_error"])
    direct = np.array([e <= 0.005 for e in errors]).reshape(2, 2).mean(1)
    entry = res["objects"]["cube"]
    assert entry["success@0.005_mean"] == pytest.approx(direct.mean())
    assert len(entry["per_seed"]) == 2 and res["seeds"] == [0, 1]
    assert {"success_mean", "success_std", "success@0.005_mean"} <= set(res)
    assert "| cube |" in format_table(res)


class _Env:
    """Just what the smoother touches: an actuated pose and the absolute action mapping."""

    def __init__(self, q):
        self.data = type("D", (), {"actuator_length": np.asarray(q, float)})()

    action_to_ctrl = staticmethod(lambda a: np.asarray(a, float))
    ctrl_to_action = staticmethod(lambda c: np.asarray(c, float))


def test_smoothing_is_ema_then_interpolation():
    sm = ActionSmoother(SmoothingConfig(ema=0.5, interp=0.25, execute_steps=2))
    env = _Env([0.0, 0.0])
    sm.push(np.array([[1.0, -1.0], [1.0, -1.0], [9.0, 9.0]]))  # only 2 executed
    np.testing.assert_allclose(sm.next_action(env), [0.25, -0.25])  # first: no history, then 1/4 of the way
    np.testing.assert_allclose(sm.next_action(env), [0.25, -0.25])  # EMA of (1, 1) = 1
    assert sm.needs_chunk()
    sm.push(np.array([[-1.0, 1.0]]))
    np.testing.assert_allclose(sm.next_action(env), [0.0, 0.0])  # EMA (1 + -1) / 2 = 0
    with pytest.raises(ValueError, match="SmoothingConfig.ema"):
        SmoothingConfig(ema=0.0)


def test_object_variants_and_scripted_baseline():
    variants = zero_shot_objects()
    assert any(v.scale == 0.75 for v in variants) and any("chamfered" in v.object for v in variants)
    env = make_env("inhand-reorient", **OPTS)
    res = evaluate(ScriptedChunkPolicy(env), "inhand-reorient", episodes=1, seeds=(0,),
                   objects=[ObjectVariant("small", "cube", 0.75), variants[-1]], env_options=OPTS)
    assert set(res["objects"]) == {"small", variants[-1].label}
    assert 0.0 <= res["success_mean"] <= 1.0
