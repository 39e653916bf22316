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
def small_store(tmp_path_factory):
    """A small real replay store to look at (pictures, video, viewer): Shadow + cube, 2 episodes x 12 frames,
    a 160 x 144 camera and 256 points; returns its path."""
    import json

    from fbi_data.cli import main as cli_main

    work = tmp_path_factory.mktemp("small_store")
    traj = work / "cube.h5"
    rollout(RolloutConfig(object="cube", episodes=2, steps=12, seed=11), traj, progress=False)
    camera = json.dumps({"width": 160, "height": 144, "fx": 126.0, "fy": 126.0, "cx": 80.0, "cy": 72.0})
    out = work / "cube.zarr"
    assert cli_main(["replay", "--traj", str(traj), "--out", str(out), "--camera", camera, "--points", "256",
                     "--quiet"]) == 0
    return out
