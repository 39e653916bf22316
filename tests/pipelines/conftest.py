"""A tiny PPO run made once per session (pipelines/ is a folder of scripts, not a package)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipelines.ppo_train import Args, train  # noqa: E402

TINY_ENV = {"max_steps": 8}


def tiny_args(run_dir: Path, **kw) -> Args:
    base = dict(env="inhand-reorient", env_options=TINY_ENV, run_dir=str(run_dir), num_envs=2, num_steps=16,
                total_steps=64, update_epochs=2, minibatch_size=16, hidden=32, save_every=1, progress=False)
    base.update(kw)
    return Args(**base)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("ppo") / "run"
    stats = train(tiny_args(run_dir))
    return run_dir, stats
