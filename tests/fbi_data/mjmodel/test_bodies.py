"""The surfaces of a body (simulated and drawn), read from a compiled MuJoCo model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from fbi_data.hands import get_hand
from fbi_data.mjmodel.bodies import OBJECT_BODY, body_collision_meshes, body_visual_meshes
from fbi_data.objects import get_object
from fbi_data.sim.scene import SceneConfig, build_scene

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


@pytest.mark.parametrize("task, half_extent", [("block", [0.025] * 3), ("egg", [0.03, 0.03, 0.04]),
                                               ("pen", [0.008, 0.008, 0.108])])
def test_gymnasium_robotics_objects_are_seen_as_they_collide(task, half_extent):
    """gymnasium-robotics' manipulation objects: a drawn, colliding primitive with a drawn but
    non-colliding ``object_hidden`` copy inside it (block, egg), which a camera never sees."""
    from fbi_data.mjmodel.files import gymnasium_robotics_assets

    model = mujoco.MjModel.from_xml_path(str(gymnasium_robotics_assets() / "hand" / f"manipulate_{task}.xml"))
    (collision,) = body_collision_meshes(model, OBJECT_BODY)
    (visual,) = body_visual_meshes(model, OBJECT_BODY)
    for mesh in (collision, visual):  # round geoms' tessellation lies within 0.15 % of the radius
        np.testing.assert_allclose(mesh.bounds, [[-h for h in half_extent], half_extent], atol=2e-5)
    assert visual.volume == pytest.approx(collision.volume, rel=1e-9)


DRAWN = """<mujoco><asset><material name="glass" rgba="1 1 1 0"/><material name="paint" rgba="1 0 0 1"/></asset>
<worldbody><body name="object" pos="0 0 0.1"><freejoint/>
  <geom name="shell" type="box" size="0.02 0.02 0.02" group="3"/>
  <geom name="skin" type="box" size="0.02 0.02 0.02" contype="0" conaffinity="0" group="1"/>
  <geom name="skin_again" type="box" size="0.02 0.02 0.02" contype="0" conaffinity="0" group="2" material="paint"/>
  <geom name="core" type="sphere" size="0.01" contype="0" conaffinity="0"/>
  <geom name="knob" type="sphere" size="0.01" pos="0.03 0 0" contype="0" conaffinity="0"/>
  <geom name="ghost" type="sphere" size="0.01" pos="0 0.03 0" rgba="1 1 1 0"/>
  <geom name="window" type="sphere" size="0.01" pos="0 -0.03 0" material="glass"/>
  <geom name="tinted" type="sphere" size="0.01" pos="0 0 0.03" material="glass" rgba="0 0 1 1"/>
  <geom name="sensor" type="sphere" size="0.01" pos="0 0 -0.03" group="4"/>
</body></worldbody></mujoco>"""


def test_drawn_geoms_follow_mujoco_visibility():
    """Drawn: groups 0 to 2 with non-zero opacity (a geom's own rgba, when set, before its
    material's). Of two coinciding drawn geoms one stays; a drawn geom inside another is hidden."""
    model = mujoco.MjModel.from_xml_string(DRAWN)
    visual = body_visual_meshes(model, OBJECT_BODY)
    centres = sorted(tuple(np.round(m.bounds.mean(0), 6) + 0.0) for m in visual)
    # skin (box), knob (+x), tinted (+z): not the group-3 shell, the coinciding skin_again, the
    # core inside the skin, the transparent ghost and window, the group-4 sensor
    assert centres == sorted([(0.0, 0.0, 0.0), (0.03, 0.0, 0.0), (0.0, 0.0, 0.03)])
    boxes = [m for m in visual if len(m.vertices) == 8]
    assert len(boxes) == 1
    # the collision surface is every geom that collides, drawn or not: shell, ghost, window, tinted, sensor
    assert len(body_collision_meshes(model, OBJECT_BODY)) == 5
