"""Object registry: procedural meshes, envpool meshes, files, repair/refusal, coacd cache."""

import numpy as np
import pytest
import trimesh

from fbi_data.hands import get_hand
from fbi_data.objects import PROCEDURAL_OBJECTS, ObjectError, get_object, list_objects, procedural_object
from fbi_data.objects.decompose import convex_decomposition
from fbi_data.objects.registry import check_mesh
from fbi_data.sim.scene import build_scene


@pytest.mark.parametrize("name", sorted(PROCEDURAL_OBJECTS))
def test_procedural_objects_are_watertight_metric_and_compile_in_a_scene(name):
    obj = get_object(name)
    assert obj.mesh.is_watertight and obj.mesh.volume > 0
    assert 0.02 < obj.extent < 0.2
    np.testing.assert_allclose(obj.mesh.bounds.mean(axis=0), 0, atol=1e-9)  # object frame at bbox centre
    scene = build_scene(get_hand("shadow"), obj)
    assert scene.model.body("object").id > 0 and scene.object_qpos_adr is not None
    assert scene.model.ngeom > get_hand("shadow").model.ngeom


def test_cube_is_five_centimetres_and_scaling_applies():
    assert get_object("cube").extent == pytest.approx(0.05)
    assert get_object("cube", scale=0.75).extent == pytest.approx(0.0375)


def test_chamfer_parameter_changes_geometry_and_is_checked():
    a = get_object("chamfered_cube(chamfer=0.002)").mesh.volume
    b = get_object("chamfered_cube(chamfer=0.008)").mesh.volume
    assert 0.05**3 > a > b
    with pytest.raises(ObjectError, match="chamfer"):
        get_object("chamfered_cube(chamfer=0.03)")
    with pytest.raises(ObjectError, match="not a number"):
        get_object("chamfered_cube(chamfer=big)")


def test_envpool_objects_load_with_their_convex_parts():
    names = list_objects()
    if "duck" not in names:
        pytest.skip("envpool-assets-mujoco-large is not installed")
    duck = get_object("duck")
    assert duck.mesh.is_watertight and len(duck.convex_parts) >= 2
    assert 0.05 < duck.extent < 0.15


def test_every_registry_object_loads():
    """Every name list_objects() offers gives a usable object; envpool's nearly closed meshes (bowl,
    camera, ...: a few holes or non-manifold edges trimesh cannot repair) load with closed=False."""
    names = list_objects()
    if "bowl" not in names:
        pytest.skip("envpool-assets-mujoco-large is not installed")
    for name in names:
        obj = get_object(name)
        assert obj.closed == obj.mesh.is_watertight, name
        assert obj.mesh.volume > 0 and obj.convex_parts, name
    bowl = get_object("bowl")
    assert not bowl.closed and bowl.mesh.is_winding_consistent


def test_mesh_file_path_relative_to_base_dir(tmp_path):
    trimesh.creation.icosphere(radius=0.02).export(tmp_path / "ball.stl")
    obj = get_object("ball.stl", base_dir=tmp_path)
    assert obj.extent == pytest.approx(0.04, rel=1e-3)


def test_millimetre_mesh_is_refused(tmp_path):
    trimesh.creation.box(extents=[50, 50, 50]).export(tmp_path / "mm.stl")
    with pytest.raises(ObjectError, match="metres"):
        get_object(str(tmp_path / "mm.stl"))


def test_open_mesh_is_repaired_or_refused(tmp_path):
    box = trimesh.creation.box(extents=[0.04] * 3)
    holed = trimesh.Trimesh(box.vertices, box.faces[:-1])  # one triangle missing: fill_holes repairs it
    holed.export(tmp_path / "holed.stl")
    assert get_object(str(tmp_path / "holed.stl")).mesh.is_watertight
    plane = trimesh.Trimesh([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0.05, 0.05, 0]], [[0, 1, 2], [1, 3, 2]])
    plane.export(tmp_path / "sheet.stl")
    with pytest.raises(ObjectError, match="watertight"):
        get_object(str(tmp_path / "sheet.stl"))
    # a sphere with a hole trimesh cannot fill (a 5-triangle fan gone, 0.4 % of its edges open): accepted, not closed
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.02)
    fan = np.flatnonzero(np.any(ball.faces == 0, axis=1))
    ball.update_faces(np.setdiff1d(np.arange(len(ball.faces)), fan))
    ball.remove_unreferenced_vertices()
    kept = check_mesh(ball, "holed_ball")  # (get_object would also run coacd on it: minutes)
    assert not kept.is_watertight and kept.volume == pytest.approx(4 / 3 * np.pi * 0.02**3, rel=0.02)
    # a tube without its caps (a third of its edges open) is refused
    cyl = trimesh.creation.cylinder(radius=0.02, height=0.05, sections=32)
    tube = trimesh.Trimesh(cyl.vertices, cyl.faces[np.abs(cyl.face_normals[:, 2]) < 0.5])
    tube.export(tmp_path / "tube.stl")
    with pytest.raises(ObjectError, match="open or non-manifold"):
        get_object(str(tmp_path / "tube.stl"))


def test_unknown_object_error_lists_names():
    with pytest.raises(ObjectError, match="unknown object 'unicorn'.*cube"):
        get_object("unicorn")


def test_coacd_decomposition_is_cached_by_mesh_hash(tmp_path, monkeypatch):
    monkeypatch.setenv("FBI_CACHE_DIR", str(tmp_path))
    torus = procedural_object("torus", major_radius=0.025, minor_radius=0.008)
    parts, cached = convex_decomposition(torus)
    assert not cached and len(parts) >= 4
    assert all(p.is_convex for p in parts)
    assert len(list((tmp_path / "coacd").glob("*.npz"))) == 1
    again, cached = convex_decomposition(torus)
    assert cached and len(again) == len(parts)
    assert get_object("torus(major_radius=0.025, minor_radius=0.008)").parts_from_cache
    np.testing.assert_allclose(again[0].vertices, parts[0].vertices)
    # the parts cover the torus: the summed hull volume is close to (at least) the torus volume
    assert sum(p.volume for p in parts) > 0.9 * torus.volume


def test_a_mesh_of_collinear_triangles_is_one_clear_error(tmp_path):
    mesh = tmp_path / "flat.obj"
    mesh.write_text("v 0 0 0\nv 0.01 0 0\nv 0.02 0 0\nv 0.03 0 0\nf 1 2 3\nf 1 3 4\n")
    with pytest.raises(ObjectError, match="'flat.obj': every face of the mesh is degenerate"):
        get_object("flat.obj", base_dir=tmp_path)
