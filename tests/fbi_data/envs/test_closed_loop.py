"""fbi_data.envs.closed_loop: the closed loop's blocks of (object, seed) episodes in worker processes."""

from __future__ import annotations

from functools import partial

from fbi_data.envs.closed_loop import evaluate, evaluate_in_processes, random_actions, zero_shot_objects


def test_blocks_in_worker_processes_give_the_one_process_result():
    """Two spawned processes run the (object, seed) blocks of three objects and two seeds; the result, its
    per-object entries in the objects' order and their per-seed rates in the seeds' order, is evaluate()'s."""
    objects = zero_shot_objects()[::3]  # two scaled cubes and a chamfered one
    # a loose success, so that the rates differ between seeds and objects (a merge in the wrong order shows)
    options = {"max_steps": 6, "success_threshold": 0.4, "report_thresholds": (0.3, 0.7)}
    protocol = dict(episodes=4, seeds=(1, 0), objects=objects, env_options=options)
    make = partial(random_actions, 20, 3)
    policy, obs_fn = make()
    here = evaluate(policy, "inhand-reorient", obs_fn=obs_fn, **protocol)
    there = evaluate_in_processes(make, "inhand-reorient", 2, **protocol)
    assert there == here
    assert list(there["objects"]) == [v.label for v in objects] and there["seeds"] == [1, 0]
    assert len(set(here["objects"]["cube x0.75"]["per_seed"])) == 2  # the seeds differ
    assert here["objects"]["cube x0.75"]["success@0.3_mean"] != here["objects"]["chamfered cube 12 mm"]["success@0.3_mean"]
