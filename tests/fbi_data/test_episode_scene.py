"""The scene of a stored episode: the hand posed by FK lies on the stored keypoints, the object mesh on its points."""

import shutil

import numpy as np
import trimesh

from fbi_data.episode_scene import load_episode_scene, rigid_fit


def test_rigid_fit_recovers_a_known_motion():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    b = a @ R.T + [0.1, -0.2, 0.3]
    R_fit, p_fit = rigid_fit(a, b)
    assert np.allclose(R_fit, R, atol=1e-9) and np.allclose(p_fit, [0.1, -0.2, 0.3], atol=1e-9)


def test_hand_and_object_are_posed_where_the_store_saw_them(small_store):
    scene = load_episode_scene(small_store, 1)
    assert scene.notes == [] and scene.hand_fit_error < 1e-5  # m: FK of the stored state on the stored keypoints
    assert scene.link_world.shape == (scene.num_frames, len(scene.link_meshes), 4, 4)
    assert np.allclose(np.linalg.norm(scene.keypoint_normals, axis=-1), 1.0, atol=1e-6)
    for t in (0, scene.num_frames - 1):
        v, f = scene.object_world(t)
        mesh = trimesh.Trimesh(v, f, process=False)
        pts = scene.arrays["point_cloud"][t][scene.arrays["point_segment"][t] == 0]
        assert len(pts) > 10
        assert np.abs(trimesh.proximity.signed_distance(mesh, pts)).max() < 1e-3  # the object's points on its mesh
        hand = trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False) for _, v, f in scene.hand_meshes(t)])
        hand_pts = scene.arrays["point_cloud"][t][scene.arrays["point_segment"][t] > 0]
        assert np.median(hand.nearest.on_surface(hand_pts)[1]) < 1e-3


def test_without_its_source_file_the_store_still_shows_the_hand(small_store, tmp_path):
    import zarr

    copy = tmp_path / "moved.zarr"
    shutil.copytree(small_store, copy)
    zarr.open_group(str(copy), mode="r+").attrs["source_file"] = str(tmp_path / "gone.h5")
    scene = load_episode_scene(copy, 0)
    assert scene.object_mesh is None and "not found" in scene.notes[0]
    assert scene.hand_fit_error < 1e-5 and scene.hand_meshes(0)


def test_a_store_whose_hand_is_a_pickle_that_would_run_code_draws_no_hand(small_store, tmp_path, runs_code):
    import pickle
    import shutil

    import zarr

    from fbi_data.episode_scene import load_episode_scene

    store = tmp_path / "shared.zarr"
    shutil.copytree(small_store, store)
    marker = tmp_path / "ran"
    (tmp_path / "hand.pkl").write_bytes(pickle.dumps(runs_code(marker), protocol=2))
    attrs = zarr.open_group(str(store), mode="r+").attrs
    attrs["hand"] = str(tmp_path / "hand.pkl")
    scene = load_episode_scene(store, 0)
    assert not marker.exists() and scene.hand_meshes(0)  # refused; the store's own hand model is drawn
    del attrs["hand_model"]  # a store without one (written before 2026-12-24)
    scene = load_episode_scene(store, 0)
    assert not marker.exists()
    assert any("hand" in note and "not available" in note for note in scene.notes), scene.notes
