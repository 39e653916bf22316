"""Evaluation seeds are disjoint from every training episode's seed (issue 34)."""

import pytest

from fbi_data.envs import seeds
from fbi_data.envs.closed_loop import evaluate


def test_evaluation_seeds_are_disjoint_from_demo_and_dagger_seeds():
    evaluation = {seeds.eval_seed(s, i) for s in range(10) for i in range(1000)}
    demos = set(range(seeds.DEMO_SEED, seeds.DEMO_SEED + 100_000))  # collect: DEMO_SEED + attempt
    dagger = {seeds.dagger_seed(r, i) for r in range(20) for i in range(1000)}
    assert not evaluation & demos and not evaluation & dagger and not demos & dagger
    assert len(evaluation) == 10_000  # no two (seed, episode) pairs share an env seed


def test_training_seeds_that_reach_the_evaluation_range_are_refused():
    seeds.check_training_seeds(seeds.DEMO_SEED, 1000, "collect")
    with pytest.raises(ValueError, match="collect: seeds .* reach the evaluation seeds"):
        seeds.check_training_seeds(seeds.EVAL_SEED - 10, 20, "collect")
    with pytest.raises(ValueError, match="episode"):
        seeds.eval_seed(0, seeds.SEED_BLOCK)


def test_evaluate_runs_episodes_on_evaluation_seeds():
    used = []

    class Recorder:
        def reset(self, seed):
            used.append(seed)

        def __call__(self, obs):
            return [[0.0] * 20]

    evaluate(Recorder(), "inhand-push", episodes=2, seeds=(0, 1), env_options={"max_steps": 1})
    assert used == [seeds.eval_seed(s, i) for s in (0, 1) for i in range(2)]
    assert min(used) >= seeds.EVAL_SEED
