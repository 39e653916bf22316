"""Link contact's near-pair cull as a Warp kernel, against the numpy version it replaced."""

from pathlib import Path

import numpy as np
import pytest
import warp as wp

from fbi_data.contact import ContactMeshes
from fbi_data.contact.link_contact import LinkContactConfig, LinkContactEngine
from fbi_data.replay import EpisodeReplayer, ReplayConfig, plan
from fbi_data.trajectory import TrajectoryReader
from fbi_data.transforms import quat_to_matrix

EXAMPLES = Path(__file__).resolve().parents[3] / "examples"
DEVICES = ["cpu"] + (["cuda"] if wp.is_cuda_available() else [])


def numpy_near(engine: LinkContactEngine, link_world: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """``LinkContactEngine._near`` as it was at 79db959 (numpy on the host), the reference."""
    lc_world = np.einsum("tlij,lj->tli", link_world[..., :3, :3], engine.bound_centre) + link_world[..., :3, 3]
    near = np.zeros(link_world.shape[:2], dtype=bool)
    for m, (lo, hi) in enumerate(zip(engine.box_lo, engine.box_hi, strict=True)):
        rot = quat_to_matrix(poses[:, m, 3:7])
        lc_obj = np.einsum("tji,tlj->tli", rot, lc_world - poses[:, None, m, :3])
        gap = np.maximum(np.maximum(lo - lc_obj, lc_obj - hi), 0.0)
        near |= np.linalg.norm(gap, axis=-1) <= engine.bound_radius + engine.cfg.tolerance
    return near


@pytest.fixture(scope="module")
def torus_episode():
    traj = EXAMPLES / "shadow_torus.h5"
    rep = EpisodeReplayer(plan(ReplayConfig(traj=traj, out=traj.with_suffix(".unused.zarr"))))
    with TrajectoryReader(traj) as r:
        ep = r.load_episode(r.episode_names[0])
    links = rep.kin.link_poses(ep.hand_qpos).numpy()[:, rep._sparse_cols].astype(np.float64)
    return rep, rep._object(ep).mesh, links, ep.object_pose.astype(np.float64)


@pytest.mark.parametrize("device", DEVICES)
def test_near_cull_kernel_finds_the_numpy_pairs(torus_episode, device):
    """The replayed torus episode, then the same links against two objects (the torus and a slab) at random
    poses, some near the hand: the kernel's (frame, link) pairs are the numpy version's, pair for pair."""
    rep, mesh, links, obj_pose = torus_episode
    slab = (np.array([[x, y, z] for x in (-0.2, 0.2) for y in (-0.2, 0.2) for z in (-0.005, 0.005)]),
            np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]))
    meshes = ContactMeshes.build([(mesh.vertices, mesh.faces), slab], device=device)
    engine = LinkContactEngine(rep.spheres, meshes, LinkContactConfig(tolerance=1e-3))
    rng = np.random.default_rng(0)
    q = rng.normal(size=(len(links), 2, 4))
    poses = np.concatenate([obj_pose[:, None, :3] + rng.normal(0, 0.03, (len(links), 2, 3)),
                            q / np.linalg.norm(q, axis=-1, keepdims=True)], -1)
    poses[:, 0] = np.where(rng.random((len(links), 1)) < 0.5, obj_pose, poses[:, 0])  # half the frames as replayed
    near = engine._near(links, poses)
    np.testing.assert_array_equal(near, numpy_near(engine, links, poses))
    assert 0 < near.sum() < near.size  # some pairs culled, some kept
