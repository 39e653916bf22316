import numpy as np
import pytest
import torch
import zarr

from fbi_learn.dataset import WindowDataset, fit_normalizer, open_store, required_keys, split_episodes
from fbi_learn.normalize import MinMaxNormalizer

ALL = required_keys("flow2tactile") + required_keys("policy")


def test_windows_pair_consecutive_frames_of_one_episode(tiny_store):
    store = open_store(tiny_store, tuple(dict.fromkeys(ALL)))
    ds = WindowDataset(store, np.array([1, 3]), horizon=16)
    assert len(ds) == 2 * 29  # every frame but the first of each 30-frame episode
    b = ds.batch(np.arange(len(ds)))
    t = b["frame"].numpy()
    assert set(np.unique(t // 30)) == {1, 3} and np.all(t % 30 >= 1)
    a = store.arrays
    np.testing.assert_array_equal(b["point_cloud"][:, 0].numpy(), a["point_cloud"][t - 1])
    np.testing.assert_array_equal(b["point_cloud"][:, 1].numpy(), a["point_cloud"][t])
    np.testing.assert_array_equal(b["flow"].numpy(), a["point_flow"][t - 1])  # f(t-1 -> t)
    np.testing.assert_array_equal(b["keypoints"][:, 0].numpy(), a["keypoints"][t - 1])  # K(t-1): joint state
    np.testing.assert_array_equal(b["keypoints"][:, 1].numpy(), a["keypoints"][t])
    assert not torch.equal(b["keypoints"][:, 0], b["keypoints"][:, 1])  # the fingers move in the tiny store
    np.testing.assert_array_equal(b["tactile"][:, 1].numpy(), a["tactile"][t])
    assert b["state"].shape == (58, 2, 6) and b["action"].shape == (58, 16, 6) and b["goal"].shape == (58, 16, 3)


def test_action_horizon_starts_at_t_minus_1_and_repeats_the_last_action(tiny_store):
    store = open_store(tiny_store, ("action", "state"))
    ds = WindowDataset(store, np.array([0]), horizon=16)
    acts = store.arrays["action"]
    first = ds[0]["action"].numpy()  # t = 1
    np.testing.assert_array_equal(first, acts[0:16])
    last = ds[len(ds) - 1]["action"].numpy()  # t = 29, the episode's last frame
    np.testing.assert_array_equal(last[0], acts[28])
    np.testing.assert_array_equal(last[1:], np.repeat(acts[29:30], 15, 0))


def test_split_is_episode_wise_disjoint_and_seeded():
    tr, va = split_episodes(10, 0.2, seed=3)
    assert len(va) == 2 and len(tr) == 8 and not set(tr) & set(va) and set(tr) | set(va) == set(range(10))
    np.testing.assert_array_equal(split_episodes(10, 0.2, seed=3)[1], va)
    assert any(not np.array_equal(split_episodes(10, 0.2, seed=s)[1], va) for s in range(4, 10))
    with pytest.raises(ValueError, match="at least 2 episodes"):
        split_episodes(1, 0.2, 0)


def test_normaliser_maps_train_range_to_unit_box_and_round_trips(tiny_store, tmp_path):
    store = open_store(tiny_store, ("state", "action", "point_cloud", "goal_point_cloud", "point_flow",
                                   "tactile_force"))
    ds = WindowDataset(store, np.array([0, 2, 4]), horizon=16)
    norm = fit_normalizer(ds)
    b = ds.batch(np.arange(len(ds)))
    y = norm.normalize("state", b["state"])
    assert y.min() >= -1 - 1e-5 and y.max() <= 1 + 1e-5 and y.max() > 0.99
    norm.save(tmp_path / "n.json")
    back = MinMaxNormalizer.load(tmp_path / "n.json")
    for key, x in (("state", b["state"]), ("point_cloud", b["point_cloud"]), ("point_flow", b["flow"])):
        torch.testing.assert_close(back.unnormalize(key, norm.normalize(key, x)), x, atol=1e-6, rtol=1e-5)
    const = MinMaxNormalizer()
    const.fit("c", np.ones((5, 2), np.float32))
    assert torch.all(const.normalize("c", torch.ones(3, 2)) == 0)


def test_missing_key_error_names_store_and_key(tmp_path, store_factory):
    path = store_factory(tmp_path / "s.zarr", n_episodes=2, frames=5)
    root = zarr.open_group(str(path), mode="a")
    del root["data/tactile"]
    with pytest.raises(ValueError, match=r"s\.zarr.*'data/tactile'"):
        open_store(path, required_keys("flow2tactile"))
    with pytest.raises(ValueError, match="does not exist"):
        open_store(tmp_path / "nope.zarr", ("state",))
    path = store_factory(tmp_path / "seg.zarr", n_episodes=2, frames=5)
    del zarr.open_group(str(path), mode="a")["data/point_segment"]  # only the rigid object flow trains on it
    assert open_store(path, required_keys("flow2tactile")).n_episodes == 2
    with pytest.raises(ValueError, match=r"seg\.zarr.*'data/point_segment'"):
        open_store(path, required_keys("flow2tactile", object_segment=True))


def test_reads_zarr_format_3(tmp_path, store_factory):
    path = store_factory(tmp_path / "v3.zarr", n_episodes=2, frames=6, zarr_format=3)
    store = open_store(path, ("keypoints", "tactile"))
    assert store.arrays["keypoints"].shape == (12, 24, 3) and list(store.episode_ends) == [6, 12]


def test_all_zero_goal_clouds_do_not_stretch_the_point_range(tiny_store):
    store = open_store(tiny_store, ("point_cloud", "goal_point_cloud"))
    ds = WindowDataset(store, np.array([0, 1]), horizon=16)
    a = store.arrays
    a["point_cloud"] = a["point_cloud"] + 1.0  # the scene away from the world origin, as for the Shadow Hand
    a["goal_point_cloud"] = a["goal_point_cloud"] + 1.0
    a["goal_point_cloud"][:30] = 0.0  # episode 0 has no goal
    lo, hi = fit_normalizer(ds).stats["point_cloud"]
    frames = slice(0, 60)
    expect_lo = np.minimum(a["point_cloud"][frames].reshape(-1, 3).min(0), a["goal_point_cloud"][30:60].reshape(-1, 3).min(0))
    np.testing.assert_array_equal(lo, expect_lo)
    assert np.all(lo > 0.5)  # the zero goal (the origin) is not in the range


def test_cache_with_computes_each_window_once_from_its_first_batch(tiny_store):
    store = open_store(tiny_store, ("keypoints", "tactile"))
    ds = WindowDataset(store, np.array([0, 1]), horizon=16)
    seen = []

    def first_keypoint_index(raw):  # an integer array of the windows' own data
        seen.append(raw["frame"].numpy().copy())
        return {"nn_x": np.stack([raw["frame"].numpy(), 2 * raw["frame"].numpy()], 1).astype(np.int16)}

    ds.cache_with(first_keypoint_index)
    b = ds.batch(np.array([3, 1, 3]))  # a window twice in a batch is computed once
    assert sorted(seen[0]) == sorted(ds.frames[[1, 3]]) and len(seen) == 1
    assert b["nn_x"].dtype == torch.int16 and b["nn_x"][:, 0].tolist() == ds.frames[[3, 1, 3]].tolist()
    b = ds.batch(np.array([1, 2]))
    assert len(seen) == 2 and seen[1].tolist() == ds.frames[[2]].tolist()
    assert b["nn_x"][:, 1].tolist() == (2 * ds.frames[[1, 2]]).tolist()
    ds.batch(np.array([2, 3, 1]))
    assert len(seen) == 2  # all cached: nothing computed again
