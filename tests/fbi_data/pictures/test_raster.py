"""The numpy drawing of the video and the viewer's panels: triangles cover what they should, nearest on top, with no
holes between small triangles; discs; a mesh clustered to a pixel keeps its outline."""

import numpy as np
import trimesh

from fbi_data.pictures.raster import ClusteredMesh, draw_discs, draw_triangles

BOX = (0, 0, 64, 48)


def _image():
    return np.full((48, 64, 3), 255, np.uint8)


def test_a_triangle_covers_its_area_and_the_nearer_one_wins():
    img = _image()
    far = np.array([[[4.0, 4, 0], [60, 4, 0], [4, 44, 0]]])  # (column, row, depth)
    near = np.array([[[10.0, 10, 1], [40, 10, 1], [10, 40, 1]]])
    draw_triangles(img, BOX, np.concatenate([near, far]), np.array([[1.0, 0, 0], [0, 0, 1.0]]))
    red = (img[..., 0] == 255) & (img[..., 2] == 0)
    blue = (img[..., 2] == 255) & (img[..., 0] == 0)
    assert abs(red.sum() - 0.5 * 30 * 30) < 0.12 * 450  # the near triangle whole, on top
    assert abs((red | blue).sum() - 0.5 * 56 * 40) < 0.1 * 1120  # the far one around it
    assert red[20, 15] and blue[6, 50] and not (red | blue)[40, 50]


def test_many_small_triangles_leave_no_holes():
    img = _image()
    mesh = trimesh.creation.box((1, 1, 1)).subdivide().subdivide().subdivide().subdivide()  # 3 k triangles
    front = mesh.vertices[mesh.faces][:, :, 2].min(1) > 0.49  # the +z face, 512 triangles of about 1 px
    tri = mesh.vertices[mesh.faces[front]] * [30, 30, 1] + [32, 24, 0]
    draw_triangles(img, BOX, tri, np.tile([0.0, 0.0, 0.0], (len(tri), 1)))
    assert (img[10:38, 18:46] == 0).all()  # a 30 x 30 px square, solid inside
    assert (img[:8] == 255).all() and (img[:, :16] == 255).all()  # and nothing outside it


def test_triangles_and_discs_stay_in_their_box():
    img = _image()
    tri = np.array([[[-50.0, -50, 0], [200, -50, 0], [-50, 200, 0]]])
    draw_triangles(img, (10, 10, 20, 20), tri, np.array([[0.0, 0, 0]]))
    draw_discs(img, (30, 30, 40, 40), np.array([[30.0, 30.0]]), 5.0, (0, 0, 0))
    dark = (img == 0).all(-1)
    assert dark[10:20, 10:20].all() and dark.sum() == 100 + 26  # and the quarter of the disc inside its box


def test_a_clustered_mesh_keeps_its_outline_with_fewer_triangles():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)  # 20 k triangles
    c = ClusteredMesh(sphere.vertices, sphere.faces, cell=0.004)
    v = c.vertices(np.asarray(sphere.vertices))
    assert len(c.faces) < len(sphere.faces) / 4
    assert np.abs(np.linalg.norm(v, axis=1) - 0.05).max() < 0.004  # still on the sphere, within a cell
    moved = c.vertices(np.asarray(sphere.vertices) + [1.0, 0, 0])  # a new pose moves the merged vertices with it
    assert np.allclose(moved - v, [1.0, 0, 0])
