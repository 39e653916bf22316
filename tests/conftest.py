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


@pytest.fixture(scope="session")
def local_ray():
    """A real local Ray of 2 CPUs, joined by this process once for the whole session (starting one takes
    seconds). Yields the cluster's address, for drivers run in subprocesses (``--ray-address``)."""
    import logging

    ray = pytest.importorskip("ray", reason="Ray is the optional extra [ray] (part of [test])")
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
