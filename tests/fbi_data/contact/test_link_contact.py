"""Link-level contact from the links' collision geometry, against analytic cases and MuJoCo."""

from pathlib import Path

import mujoco
import numpy as np
import pytest

from fbi_data.contact import ContactMeshes, box_mesh
from fbi_data.contact.link_contact import LinkContactConfig, link_contact, link_spheres
from fbi_data.replay import EpisodeReplayer, ReplayConfig, plan
from fbi_data.sim.scene import compile_model_xml
from fbi_data.trajectory import TrajectoryReader

EXAMPLES = Path(__file__).resolve().parents[3] / "examples"

TWO_LINKS = """<mujoco><compiler angle="radian"/><worldbody>
  <body name="cap"><geom type="capsule" size="0.01 0.02" euler="0 1.5707963 0"/></body>
  <body name="box" pos="0 0.1 0"><geom type="box" size="0.03 0.01 0.02"/></body>
</worldbody></mujoco>"""


@pytest.fixture(scope="module")
def two_links():
    m = mujoco.MjModel.from_xml_string(TWO_LINKS)
    return m, link_spheres(m, ["cap", "box"])


def test_sphere_cover_of_capsule_and_box(two_links):
    _, sp = two_links
    cap, box = sp.link == 0, sp.link == 1
    np.testing.assert_allclose(sp.radius[cap], 0.01)
    # capsule axis along world x after the geom rotation, spanning +-20 mm
    assert np.ptp(sp.centre[cap, 0]) == pytest.approx(0.04) and np.allclose(sp.centre[cap, 1:], 0, atol=1e-6)
    # box points lie on its faces, cover them and include its corners
    c = sp.centre[box]
    on_face = np.isclose(np.abs(c), [0.03, 0.01, 0.02]).any(axis=1)
    assert on_face.all() and np.all(np.abs(c) <= [0.03 + 1e-12, 0.01 + 1e-12, 0.02 + 1e-12])
    assert any(np.allclose(np.abs(p), [0.03, 0.01, 0.02]) for p in c)


@pytest.mark.parametrize("gap", [-0.0005, 0.00005, 0.0003])
def test_distance_to_a_plane_object_is_exact(two_links, gap):
    """A slab below both links at a known gap: the capsule's and the box's distance equal the gap."""
    _, sp = two_links
    slab = box_mesh([0.2, 0.2, 0.01])
    meshes = ContactMeshes.build([slab])
    eye = np.eye(4)
    links = np.stack([eye, eye], 0)[None]
    links[0, 1, :3, 3] = [0, 0.1, 0.0]
    # capsule bottom at z=-0.01, box bottom at z=-0.02; put the slab top at -0.01 - gap for the capsule
    for li, bottom in ((0, -0.01), (1, -0.02)):
        pose = np.array([[[0.0, 0.0, bottom - gap - 0.01, 1, 0, 0, 0]]])
        dist, touch = link_contact(links, sp, pose, meshes, LinkContactConfig(tolerance=0.001))
        assert dist[0, li] == pytest.approx(gap, abs=2e-5)
        assert touch[0, li] == 1


def _agreement(traj: Path) -> tuple[float, float]:
    p = plan(ReplayConfig(traj=traj, out=traj.with_suffix(".unused.zarr")))
    rep = EpisodeReplayer(p)
    m = compile_model_xml(p.model_xml)
    d = mujoco.MjData(m)
    obj = m.body("object").id
    body_of = {m.body(n).id: i for i, n in enumerate(p.sparse.link_names)}
    tp = fp = fn = 0
    with TrajectoryReader(traj) as r:
        for name in r.episode_names:
            ep = r.load_episode(name)
            o = rep._object(ep)
            links = rep.kin.link_poses(ep.hand_qpos).numpy()[:, rep._sparse_cols]
            meshes = ContactMeshes.build([(o.mesh.vertices, o.mesh.faces)])
            ours = link_contact(links, rep.spheres, ep.object_pose[:, None], meshes)[1].astype(bool)
            for t in range(ep.num_frames):
                d.qpos[:] = ep.qpos[t]
                mujoco.mj_forward(m, d)
                mj = np.zeros(len(body_of), bool)
                for c in d.contact[: d.ncon]:
                    b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
                    other = b2 if b1 == obj else b1 if b2 == obj else None
                    if other in body_of:
                        mj[body_of[other]] = True
                tp += np.sum(mj & ours[t])
                fp += np.sum(~mj & ours[t])
                fn += np.sum(mj & ~ours[t])
    return tp / (tp + fp), tp / (tp + fn)


def test_link_contact_agrees_with_mujoco_on_the_cube_rollout():
    """600 rollout frames (examples/shadow_cube.h5): measured precision 0.957, recall 0.971."""
    precision, recall = _agreement(EXAMPLES / "shadow_cube.h5")
    assert precision >= 0.95 and recall >= 0.95, (precision, recall)


def test_link_contact_agrees_with_mujoco_on_the_torus_rollout():
    """400 frames (examples/shadow_torus.h5): recall 1.000, precision 0.934. MuJoCo collides with
    the torus's coacd parts, which bulge beyond the true surface we test against, so near-misses
    of the true torus count as MuJoCo contacts."""
    precision, recall = _agreement(EXAMPLES / "shadow_torus.h5")
    assert recall >= 0.95 and precision >= 0.9, (precision, recall)
