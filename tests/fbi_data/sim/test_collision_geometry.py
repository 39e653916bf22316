"""The simulated collision surface of a body, read from a compiled MuJoCo model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from fbi_data.hands import get_hand
from fbi_data.objects import get_object
from fbi_data.sim.collision_geometry import body_collision_meshes
from fbi_data.sim.scene import OBJECT_BODY, SceneConfig, build_scene

# posed primitives of one body; the visual-only geom (contype = conaffinity = 0) is not collision
PRIMITIVES = """<mujoco><worldbody><body name="object" pos="0.3 0 0.1" quat="0.8 0.6 0 0">
  <freejoint/>
  <geom name="box" type="box" size="0.01 0.02 0.03" pos="0.01 0 0" quat="0.9238795 0 0.3826834 0"/>
  <geom name="ball" type="sphere" size="0.015" pos="0 0.05 0"/>
  <geom name="cap" type="capsule" size="0.01 0.02" pos="0 0 0.05" quat="0.7071068 0.7071068 0 0"/>
  <geom name="can" type="cylinder" size="0.012 0.018" pos="-0.05 0 0"/>
  <geom name="egg" type="ellipsoid" size="0.01 0.015 0.02" pos="0 -0.05 0" quat="0.7071068 0 0 0.7071068"/>
  <geom name="look" type="sphere" size="0.5" contype="0" conaffinity="0"/>
  <body name="handle" pos="0 0 -0.04" quat="0.7071068 0 0 0.7071068">
    <geom name="bar" type="box" size="0.03 0.005 0.005" pos="0.01 0 0"/>
  </body>
  <body name="flap" pos="0 0 0.1"><joint type="hinge"/><geom type="box" size="0.01 0.01 0.01"/></body>
</body>
<body name="shelf"><geom name="board" type="box" size="0.1 0.1 0.01"/></body>
</worldbody></mujoco>"""


def _local(model, g, points):
    """Points of the object body's frame in geom ``g``'s frame (at qpos0)."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    b = model.body("object").id
    world = points @ data.xmat[b].reshape(3, 3).T + data.xpos[b]
    return (world - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)


def test_primitives_lie_on_their_analytic_surfaces():
    model = mujoco.MjModel.from_xml_string(PRIMITIVES)
    meshes = body_collision_meshes(model, OBJECT_BODY)
    # the visual-only geom, the jointed flap and the world's shelf are left out; the welded handle is in
    assert len(meshes) == 6
    ids = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g): g for g in range(model.ngeom)}
    for mesh, name in zip(meshes, ["box", "ball", "cap", "can", "egg", "bar"]):
        assert mesh.is_watertight and mesh.volume > 0, name
        g = ids[name]
        size = model.geom_size[g]
        p = _local(model, g, mesh.sample(2000, seed=0))
        if name in ("box", "bar"):  # every point on a face, none outside
            assert np.all(np.abs(p) <= size + 1e-9)
            assert np.allclose(np.max(np.abs(p) / size, axis=1), 1.0, atol=1e-9)
        elif name == "ball":
            np.testing.assert_allclose(np.linalg.norm(p, axis=1), size[0], rtol=2e-3)
        elif name == "cap":  # distance to the axis segment is the radius
            axis = np.clip(p[:, 2], -size[1], size[1])
            d = np.linalg.norm(p - np.stack([0 * axis, 0 * axis, axis], 1), axis=1)
            np.testing.assert_allclose(d, size[0], rtol=2e-3)
        elif name == "can":
            r, z = np.linalg.norm(p[:, :2], axis=1), np.abs(p[:, 2])
            on_side, on_cap = np.isclose(r, size[0], rtol=2e-3), np.isclose(z, size[1], atol=1e-9)
            assert np.all(on_side | on_cap) and np.all(r <= size[0] + 1e-9)
        else:
            np.testing.assert_allclose(np.linalg.norm(p / size, axis=1), 1.0, rtol=2e-3)
    assert body_collision_meshes(model, "no_such_body") is None


def test_the_scene_builders_parts_come_back_in_the_object_frame():
    """MuJoCo recentres mesh geoms on their inertial frame; undone by the geom pose, the parts in a
    compiled scene are the registry's parts (torus: coacd's 10)."""
    obj = get_object("torus")
    scene = build_scene(get_hand("shadow"), obj, SceneConfig(table=False))
    meshes = body_collision_meshes(scene.model, OBJECT_BODY)
    assert len(meshes) == len(obj.convex_parts)
    for ours, theirs in zip(meshes, obj.convex_parts):
        np.testing.assert_allclose(np.sort(ours.bounds, axis=0), np.sort(theirs.bounds, axis=0), atol=1e-9)
        assert ours.volume == pytest.approx(theirs.convex_hull.volume, rel=1e-9)


def test_a_body_fixed_to_the_world_keeps_only_its_own_geoms():
    xml = """<mujoco><worldbody><geom name="floor" type="plane" size="1 1 1"/>
      <body name="object" pos="0 0 0.1"><geom type="sphere" size="0.02"/></body></worldbody></mujoco>"""
    (mesh,) = body_collision_meshes(mujoco.MjModel.from_xml_string(xml), OBJECT_BODY)
    np.testing.assert_allclose(mesh.bounds, [[-0.02] * 3, [0.02] * 3], atol=1e-9)


def test_a_plane_on_the_object_is_refused_by_name():
    xml = '<mujoco><worldbody><body name="object"><geom name="floor" type="plane" size="1 1 1"/></body></worldbody></mujoco>'
    with pytest.raises(ValueError, match="'floor'.*PLANE"):
        body_collision_meshes(mujoco.MjModel.from_xml_string(xml), OBJECT_BODY)
