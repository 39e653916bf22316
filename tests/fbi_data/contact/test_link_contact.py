"""Link-level contact from the links' collision geometry, against analytic cases and MuJoCo."""

from pathlib import Path

import mujoco
import numpy as np
import pytest
import warp as wp

from fbi_data.contact import ContactMeshes, box_mesh
from fbi_data.contact.link_contact import (
    LinkContactConfig,
    link_contact,
    link_spheres,
)
from fbi_data.mjmodel.files import compile_model_xml
from fbi_data.replay import EpisodeReplayer, ReplayConfig, plan
from fbi_data.trajectory import TrajectoryReader
from fbi_data.transforms import matrix_to_pose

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


def _tilted_cube(corner_z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 10 mm cube standing on one corner, the corner at (x, y) = (0.3, 0.2) mm and height ``corner_z``:
    mesh (vertices, faces) in its own frame and its pose (1, 1, 7)."""
    v, f = box_mesh([0.01, 0.01, 0.01])
    v = v - v.min(axis=0)  # the cube spans [0, 10 mm]^3, a corner at the origin
    # rotate the body diagonal onto +z so the corner at the origin points down
    a = np.array([1.0, 1.0, 1.0]) / np.sqrt(3)
    axis = np.cross(a, [0, 0, 1.0])
    angle = np.arccos(a[2])
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, [0.0003, 0.0002, corner_z]
    return v, f, matrix_to_pose(M)[None, None]


@pytest.mark.parametrize("depth", [0.0001, 0.0004])
def test_object_corner_between_box_samples_is_found(two_links, depth):
    """A cube's corner pressing into the top face of the box link off the sampling grid: its
    penetration is the analytic box distance of the corner, whatever the grid spacing."""
    _, sp = two_links
    v, f, pose = _tilted_cube(0.01 - depth)
    links = np.stack([np.eye(4), np.eye(4)], 0)[None]
    # the box link turned so its 10 mm half-size axis (y) points up: its top face is at z = 10 mm
    links[0, 1, :3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    links[0, 0, :3, 3] = [0.0, 0.0, -1.0]  # the capsule far away
    meshes = ContactMeshes.build([(v, f)])
    coarse = LinkContactConfig(box_spacing=0.004, tolerance=0.0)
    dist, touch = link_contact(links, sp, pose, meshes, coarse)
    assert dist[0, 1] == pytest.approx(-depth, abs=1e-6)
    assert touch[0, 1] == 1 and touch[0, 0] == 0


def test_deep_box_penetration_is_measured(two_links):
    """Box face points 3 mm inside a slab (beyond radius + tolerance) still count."""
    _, sp = two_links
    slab = ContactMeshes.build([box_mesh([0.2, 0.2, 0.01])])
    links = np.stack([np.eye(4), np.eye(4)], 0)[None]
    links[0, 0, :3, 3] = [0.0, 0.0, 1.0]
    # box bottom at z = -0.02; slab top at -0.017
    pose = np.array([[[0.0, 0.1, -0.017 - 0.01, 1, 0, 0, 0]]])
    dist, touch = link_contact(links, sp, pose, slab)
    assert dist[0, 1] == pytest.approx(-0.003, abs=2e-5) and touch[0, 1] == 1


def _crossing_cube(gap: float) -> np.ndarray:
    """(4, 4) pose of a 10 mm cube whose edge crosses the box link's top edge (x direction, at y = 0.11,
    z = 0.02) at right angles, ridge against ridge, ``gap`` m apart along their common normal (< 0: inside)."""
    n = np.array([0.0, 1.0, 1.0]) / np.sqrt(2)  # the link edge's outward bisector
    d = np.cross([1.0, 0.0, 0.0], n)  # the cube's edge direction, across the link's edge
    b0 = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)  # the cube's edge along z at corner (+h, +h) points along b0
    source = np.stack([[0, 0, 1.0], b0, np.cross([0, 0, 1.0], b0)], axis=1)
    target = np.stack([d, -n, np.cross(d, -n)], axis=1)
    M = np.eye(4)
    M[:3, :3] = target @ source.T
    M[:3, 3] = np.array([0.0, 0.11, 0.02]) + gap * n - M[:3, :3] @ [0.005, 0.005, 0.0]
    return M


@pytest.mark.parametrize("gap", [-2e-5, -5e-6, 2e-5])
def test_object_edge_across_a_box_edge_agrees_with_mujoco(two_links, gap):
    """A cube's edge across the box link's edge, ridge against ridge, penetrating by microns (MuJoCo's soft
    contacts): no point of either sampling lies inside the other; the edge test finds the penetration.
    Its distance is the deepest edge point's depth under the nearest face, gap / sqrt(2) here, where
    MuJoCo (mj_geomDistance) gives the gap itself."""
    _, sp = two_links
    links = np.stack([np.eye(4), np.eye(4)], 0)[None]
    links[0, 1, :3, 3] = [0.0, 0.1, 0.0]
    links[0, 0, :3, 3] = [0.0, 0.0, -1.0]  # the capsule far away
    M = _crossing_cube(gap)
    pose = matrix_to_pose(M)
    dist, touch = link_contact(links, sp, pose[None, None], ContactMeshes.build([box_mesh([0.005] * 3)]),
                               LinkContactConfig(tolerance=0.0))
    m = mujoco.MjModel.from_xml_string(f"""<mujoco><worldbody>
      <body pos="0 0.1 0"><geom type="box" size="0.03 0.01 0.02"/></body>
      <body pos="{' '.join(map(str, pose[:3]))}" quat="{' '.join(map(str, pose[3:]))}">
        <geom type="box" size="0.005 0.005 0.005"/></body></worldbody></mujoco>""")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    theirs = mujoco.mj_geomDistance(m, d, 0, 1, 0.01, None)
    assert theirs == pytest.approx(gap, abs=1e-6)
    if gap < 0:
        assert touch[0, 1] == 1 and dist[0, 1] == pytest.approx(theirs / np.sqrt(2), abs=1e-6)
    else:
        assert touch[0, 1] == 0


def _agreement(traj: Path, surfaces_of=None) -> tuple[float, float]:
    """Link contact precision and recall against MuJoCo's contact list, on replay's contact surfaces
    or on ``surfaces_of(replayer, episode)``."""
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
            links = rep.kin.link_poses(ep.hand_qpos).numpy()[:, rep._sparse_cols]
            # as replay measures contact by default: on the collision surface MuJoCo simulated
            surfaces = rep.object_contact_surfaces(ep) if surfaces_of is None else surfaces_of(rep, ep)
            meshes = ContactMeshes.build(surfaces)
            poses = np.repeat(ep.object_pose[:, None], len(surfaces), axis=1)
            ours = link_contact(links, rep.spheres, poses, meshes)[1].astype(bool)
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
    return tp / max(tp + fp, 1), tp / max(tp + fn, 1)


@pytest.mark.parametrize("example", ["shadow_cube.h5", "shadow_torus.h5"])
def test_link_contact_agrees_with_mujoco_on_the_example_rollouts(example):
    """Every frame of the example rollouts, default config. Measured: cube (600 frames) precision
    0.987, recall 0.996; torus (400 frames, its 10 coacd parts) precision 0.972, recall 1.000."""
    precision, recall = _agreement(EXAMPLES / example)
    assert precision >= 0.95 and recall >= 0.95, (precision, recall)


def test_link_contact_agrees_with_mujoco_on_an_envpool_object(tmp_path):
    """The duck, whose shipped convex parts enclose its visual mesh by a median 1.5 mm. Measured
    (3 x 60 frames): on the parts precision 0.967, recall 0.991; on the visual mesh recall 0.002."""
    from fbi_data.objects import list_objects
    from fbi_data.sim.rollout import RolloutConfig, rollout

    if "duck" not in list_objects():
        pytest.skip("envpool-assets-mujoco-large is not installed")
    traj = tmp_path / "duck.h5"
    rollout(RolloutConfig(object="duck", episodes=3, steps=60, seed=2), traj, progress=False)
    precision, recall = _agreement(traj)
    assert precision >= 0.95 and recall >= 0.95, (precision, recall)


def test_contact_surface_comes_from_the_files_model(tmp_path):
    """A rollout simulated with a 6 cm cube whose file names the registry's 5 cm ``cube``: replay
    takes the object's collision geoms from ``model_xml`` (what MuJoCo simulated), and agrees with
    MuJoCo; the registry's parts, 5 mm inside the simulated faces, miss the touches. Measured
    (2 x 40 frames): precision 0.987, recall 0.967; on the registry's parts no touch at all."""
    import h5py

    from fbi_data.sim.rollout import RolloutConfig, rollout

    traj = tmp_path / "cube6.h5"
    rollout(RolloutConfig(object="cube(size=0.06)", episodes=2, steps=40, seed=3), traj, progress=False)
    with h5py.File(traj, "r+") as f:
        for ep in f["data"].values():
            ep.attrs["object"] = "cube"
    p = plan(ReplayConfig(traj=traj, out=tmp_path / "unused.zarr"))
    assert p.contact_parts == "model_xml" and p.attrs()["contact_parts"] == "model_xml"
    (v, _), = p.model_object_parts
    np.testing.assert_allclose(np.abs(v), 0.03, atol=1e-9)
    precision, recall = _agreement(traj)
    assert precision >= 0.95 and recall >= 0.95, (precision, recall)

    def registry_parts(rep, ep):
        return [(x.vertices, x.faces) for x in rep._object(ep).convex_parts]

    _, recall_registry = _agreement(traj, registry_parts)
    assert recall_registry < 0.5, recall_registry


def _gymnasium_robotics_rollout(task: str, path: Path, episodes: int = 2, steps: int = 40) -> Path:
    """Random-walk actuator targets in gymnasium-robotics' own ``manipulate_<task>.xml`` (its world,
    its object body), written as an ``fbi-rl`` file with the model (includes resolved by MuJoCo)
    and an object name the registry does not know."""
    import tempfile

    from fbi_data.hands import get_hand
    from fbi_data.mjmodel.files import gymnasium_robotics_assets
    from fbi_data.trajectory.format import Episode, TrajectoryHeader
    from fbi_data.trajectory.io import write_trajectory

    m = mujoco.MjModel.from_xml_path(str(gymnasium_robotics_assets() / "hand" / f"manipulate_{task}.xml"))
    d = mujoco.MjData(m)
    with tempfile.TemporaryDirectory() as tmp:
        mujoco.mj_saveLastXML(str(Path(tmp) / "model.xml"), m)
        xml = (Path(tmp) / "model.xml").read_text()
    joints = list(get_hand("shadow").joint_names)
    hand_adr = [m.jnt_qposadr[m.joint(n).id] for n in joints]
    obj_adr = m.jnt_qposadr[m.joint("object:joint").id]
    lo, hi = m.actuator_ctrlrange.T
    rng = np.random.default_rng(0)
    eps = []
    for e in range(episodes):
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        ctrl, qpos = (lo + hi) / 2, []
        for _ in range(steps):
            qpos.append(d.qpos.copy())
            ctrl = np.clip(ctrl + rng.normal(0, 0.05, m.nu) * (hi - lo), lo, hi)
            d.ctrl[:] = ctrl
            for _ in range(20):  # 25 Hz at gymnasium-robotics' 2 ms step
                mujoco.mj_step(m, d)
        qpos = np.array(qpos)
        eps.append(Episode(name=f"episode_{e:05d}", object=f"gym_{task}", hand_qpos=qpos[:, hand_adr],
                           object_pose=qpos[:, obj_adr:obj_adr + 7], qpos=qpos))
    header = TrajectoryHeader(hand="shadow", control_hz=1.0 / (20 * m.opt.timestep), joint_names=joints, model_xml=xml)
    return write_trajectory(path, header, eps)


@pytest.mark.parametrize("task, least", [("block", 0.95), ("egg", 0.9)])
def test_link_contact_agrees_with_mujoco_in_gymnasium_robotics_own_scene(task, least, tmp_path):
    """A trajectory simulated in gymnasium-robotics' MJCF, not the toolkit's scene: its object body
    (box or ellipsoid, plus a hidden inner copy) defines contact and camera; the episode's object
    name is a label. Measured (2 x 40 frames): block precision 0.986 to 0.992, recall 0.995 or
    more; egg precision 1.000, recall 0.948 to 0.963 (the ellipsoid's curved face against the
    links' sphere cover misses a few grazing touches)."""
    traj = _gymnasium_robotics_rollout(task, tmp_path / f"{task}.h5")
    p = plan(ReplayConfig(traj=traj, out=tmp_path / "unused.zarr"))
    assert (p.contact_parts, p.object_geometry, p.needs_registry_object) == ("model_xml", "model_xml", False)
    precision, recall = _agreement(traj)
    assert precision >= least and recall >= least, (precision, recall)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
def test_link_contact_on_cuda_equals_cpu():
    """Both tests (spheres against the BVH, object samples against the primitives) on CUDA give the
    CPU's distances on the torus rollout's first episode."""
    traj = EXAMPLES / "shadow_torus.h5"
    p = plan(ReplayConfig(traj=traj, out=traj.with_suffix(".unused.zarr")))
    rep = EpisodeReplayer(p)
    with TrajectoryReader(traj) as r:
        ep = r.load_episode(r.episode_names[0])
    o = rep._object(ep)
    links = rep.kin.link_poses(ep.hand_qpos).numpy()[:, rep._sparse_cols]
    tol = 1e-3
    out = {}
    for device in ("cpu", "cuda"):
        meshes = ContactMeshes.build([(o.mesh.vertices, o.mesh.faces)], device=device)
        out[device] = link_contact(links, rep.spheres, ep.object_pose[:, None], meshes, LinkContactConfig(tolerance=tol))[0]
    cpu, cuda = out["cpu"], out["cuda"]
    # float32 arithmetic differs slightly between the devices: compare away from the tolerance edge
    edge = np.abs(np.where(np.isfinite(cpu), cpu, cuda) - tol) < 1e-6
    assert np.isfinite(cpu).sum() > 50
    np.testing.assert_array_equal(np.isfinite(cpu)[~edge], np.isfinite(cuda)[~edge])
    both = np.isfinite(cpu) & np.isfinite(cuda)
    np.testing.assert_allclose(cuda[both], cpu[both], atol=1e-6)


def test_link_contact_kernels_compile_to_cuda_code(cuda_cubin):
    import fbi_data.contact.link_contact

    assert cuda_cubin(fbi_data.contact.link_contact).stat().st_size > 1000
