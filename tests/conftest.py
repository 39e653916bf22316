"""Session fixtures shared by the whole suite: small real data made once."""

from __future__ import annotations

import pytest

from fbi_data.sim.rollout import RolloutConfig, rollout


@pytest.fixture(scope="session")
def rollout_file(tmp_path_factory):
    """A small real MuJoCo rollout (Shadow + cube): 2 episodes x 40 frames, full state."""
    path = tmp_path_factory.mktemp("rollout") / "shadow_cube.h5"
    summary = rollout(RolloutConfig(object="cube", episodes=2, steps=40, seed=3), path, progress=False)
    return path, summary


@pytest.fixture(scope="session")
def torus_rollout_file(tmp_path_factory):
    """A small real MuJoCo rollout with a non-convex object (torus, coacd parts)."""
    path = tmp_path_factory.mktemp("rollout") / "shadow_torus.h5"
    summary = rollout(RolloutConfig(object="torus", episodes=1, steps=30, seed=5), path, progress=False)
    return path, summary


@pytest.fixture(scope="session")
def cuda_cubin(tmp_path_factory):
    """Compile a Warp module to CUDA machine code for an H100 (sm_90) with NVRTC, which needs no GPU:
    CPU-only CI still catches kernels that would fail to build on CUDA. Returns the cubin's path."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    out = tmp_path_factory.mktemp("cubin")

    def compile_module(module):
        paths = [p for p in wp.compile_aot_module(module, arch=90, module_dir=out) if str(p).endswith(".cubin")]
        assert len(paths) == 1, paths
        return paths[0]
    return compile_module


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder this process cannot write into: a chmod 555 folder, or for root (whom permissions do
    not stop) a folder of the read-only sysfs."""
    import os
    from pathlib import Path

    if os.geteuid() == 0:
        yield Path("/sys/kernel")
        return
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    yield folder
    folder.chmod(0o755)
