"""Writer / reader of the fbi-dataset Zarr store: round trip, resume, refuse, overwrite, format 3."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from fbi_data.dataset import CHUNK_FRAMES, DatasetError, DatasetWriter, open_dataset

ATTRS = {"hand": "shadow", "layout_name": "shadow_456", "layout_hash": "abc123", "source_sha256": "f00d",
         "num_points": 8, "cameras": [{"name": "cam0", "fx": 252.0}], "source_file": "rl.h5"}


def make_episode(index: int, length: int) -> dict[str, np.ndarray]:
    """Deterministic episode data, distinct per index."""
    rng = np.random.default_rng(index)
    return {
        "point_cloud": rng.normal(size=(length, 8, 3)).astype(np.float32),
        "point_segment": rng.integers(-1, 5, size=(length, 8)).astype(np.int16),
        "tactile": rng.integers(0, 2, size=(length, 6)).astype(np.uint8),
        "state": rng.normal(size=(length, 4)).astype(np.float32),
    }


LENGTHS = [130, 70, 45]


def write_store(path, lengths=LENGTHS, **kwargs) -> None:
    with DatasetWriter(path, ATTRS, **kwargs) as writer:
        for i, length in enumerate(lengths):
            writer.write_episode(f"ep{i}", make_episode(i, length))


def assert_store_equals(path, lengths=LENGTHS) -> None:
    reader = open_dataset(path)
    assert reader.complete
    assert reader.episode_names == [f"ep{i}" for i in range(len(lengths))]
    np.testing.assert_array_equal(reader.episode_ends, np.cumsum(lengths))
    for i, length in enumerate(lengths):
        expected = make_episode(i, length)
        got = reader.episode(i)
        assert set(got) == set(expected)
        for key in expected:
            assert got[key].dtype == expected[key].dtype
            np.testing.assert_array_equal(got[key], expected[key])


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_round_trip(tmp_path, zarr_format):
    path = tmp_path / "ds.zarr"
    write_store(path, zarr_format=zarr_format)
    assert_store_equals(path)
    reader = open_dataset(path)
    assert reader.zarr_format == zarr_format
    assert reader.attrs["layout_hash"] == "abc123" and reader.attrs["format"] == "fbi-dataset"
    assert reader.attrs["format_version"] == 3 and reader.attrs["toolkit_version"]
    assert reader.keys == ["point_cloud", "point_segment", "state", "tactile"]
    summary = reader.summary()
    assert summary["episodes"] == 3 and summary["frames"] == sum(LENGTHS)
    expected = {"shape": [245, 8, 3], "dtype": "float32", "chunks": [CHUNK_FRAMES, 8, 3]}
    assert summary["arrays"]["point_cloud"] == expected
    assert summary["episode_length"] == {"min": 45, "mean": 245 / 3, "max": 130}
    np.testing.assert_array_equal(reader.get("state", 1), make_episode(1, 70)["state"])
    assert reader.get("tactile").shape == (245, 6)
    assert reader.episode_slice(-1) == slice(200, 245)


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_grouped_writes_equal_episode_writes(tmp_path, zarr_format):
    """write_episodes (one write per array for a group, arrays in parallel) stores exactly what
    one write_episode per episode does, whatever the grouping; a group is checked as a whole."""
    lengths = [130, 70, 45, 55, 100]
    one = tmp_path / "one.zarr"
    write_store(one, lengths, zarr_format=zarr_format)
    grouped = tmp_path / "grouped.zarr"
    with DatasetWriter(grouped, ATTRS, zarr_format=zarr_format) as writer:
        writer.write_episodes([(f"ep{i}", make_episode(i, lengths[i])) for i in (0, 1)])
        writer.write_episodes([(f"ep{i}", make_episode(i, lengths[i])) for i in (2, 3, 4)])
        assert writer.num_episodes == 5 and writer.num_frames == sum(lengths)
        with pytest.raises(DatasetError, match="'ep3' is already in the store"):
            writer.write_episodes([("ep5", make_episode(5, 10)), ("ep3", make_episode(3, 10))])
        with pytest.raises(DatasetError, match="'ep6'.*data/state has trailing shape"):
            writer.write_episodes([("ep5", make_episode(5, 10)), ("ep6", {**make_episode(6, 10), "state": np.zeros((10, 5))})])
        assert writer.num_episodes == 5  # a refused group writes none of its episodes
    assert_store_equals(grouped, lengths)
    a, b = open_dataset(one), open_dataset(grouped)
    for key in a.keys:
        np.testing.assert_array_equal(a.get(key), b.get(key))


def test_zarr2_codecs_blosc_then_crc32_and_chunks_on_disk(tmp_path):
    path = tmp_path / "ds.zarr"
    write_store(path)
    meta = json.loads((path / "data" / "point_cloud" / ".zarray").read_text())
    assert meta["zarr_format"] == 2 and meta["chunks"] == [100, 8, 3] and meta["dtype"] == "<f4"
    assert meta["filters"] == [{"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 1, "blocksize": 0}]
    assert meta["compressor"] == {"id": "crc32"}  # the last codec: a checksum of the compressed bytes
    ends = json.loads((path / "meta" / "episode_ends" / ".zarray").read_text())
    assert ends["dtype"] == "<i8" and ends["compressor"] == {"id": "crc32"}


def test_zarr3_codecs_blosc_then_crc32c(tmp_path):
    path = tmp_path / "ds.zarr"
    write_store(path, zarr_format=3)
    meta = json.loads((path / "data" / "point_cloud" / "zarr.json").read_text())
    blosc = [c for c in meta["codecs"] if c["name"] == "blosc"]
    assert blosc and blosc[0]["configuration"]["cname"] == "lz4" and blosc[0]["configuration"]["clevel"] == 5
    assert blosc[0]["configuration"]["shuffle"] == "shuffle"
    assert meta["codecs"][-1] == {"name": "crc32c"}
    assert meta["chunk_grid"]["configuration"]["chunk_shape"] == [100, 8, 3]


def test_incomplete_until_finalize(tmp_path):
    path = tmp_path / "ds.zarr"
    writer = DatasetWriter(path, ATTRS)
    writer.write_episode("ep0", make_episode(0, 30))
    reader = open_dataset(path)
    assert not reader.complete and reader.episode_names == ["ep0"] and reader.num_frames == 30
    writer.finalize()
    assert open_dataset(path).complete


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_the_root_metadata_is_written_once_per_commit(tmp_path, zarr_format, monkeypatch):
    """The root's JSON (the replay's provenance, the layout among it) is written once at the store's creation
    and once per commit, not once per attribute; what it holds reads back the same."""
    from zarr.storage import LocalStore

    root_files = {2: ".zattrs", 3: "zarr.json"}[zarr_format]
    writes = []
    real_set = LocalStore.set

    async def counting_set(self, key, value):
        if key == root_files:
            writes.append(key)
        return await real_set(self, key, value)

    monkeypatch.setattr(LocalStore, "set", counting_set)
    path = tmp_path / "ds.zarr"
    writer = DatasetWriter(path, ATTRS, zarr_format=zarr_format)
    created = len(writes)
    assert created <= 2  # zarr's empty group, then all provenance, episode_names and complete in one write
    writer.write_episodes([("ep0", make_episode(0, 30)), ("ep1", make_episode(1, 5))])
    writer.write_episode("ep2", make_episode(2, 7))
    assert len(writes) == created + 2
    writer.finalize()
    assert len(writes) == created + 3
    reader = open_dataset(path)
    assert reader.complete and reader.episode_names == ["ep0", "ep1", "ep2"]
    assert all(reader.attrs[key] == value for key, value in ATTRS.items())


def test_exception_in_with_leaves_incomplete(tmp_path):
    path = tmp_path / "ds.zarr"
    with pytest.raises(RuntimeError):
        with DatasetWriter(path, ATTRS) as writer:
            writer.write_episode("ep0", make_episode(0, 30))
            raise RuntimeError("replay failed")
    assert not open_dataset(path).complete


def test_refuses_existing_store_without_resume_or_overwrite(tmp_path):
    path = tmp_path / "ds.zarr"
    write_store(path)
    with pytest.raises(DatasetError, match="already exists; rerun with --resume .* or --overwrite"):
        DatasetWriter(path, ATTRS)
    assert_store_equals(path)  # untouched


def test_overwrite_recreates(tmp_path):
    path = tmp_path / "ds.zarr"
    write_store(path)
    write_store(path, lengths=[20], overwrite=True)
    assert_store_equals(path, lengths=[20])


def test_overwrite_refuses_a_directory_that_is_not_a_store(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="is not an fbi-dataset store .*precious.txt.*refusing to write into"):
        DatasetWriter(tmp_path, ATTRS, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["precious.txt"]  # not even a lock file left


def test_resume_of_missing_store_creates_it(tmp_path):
    path = tmp_path / "ds.zarr"
    write_store(path, resume=True)
    assert_store_equals(path)


def _resume_and_finish(path, lengths=LENGTHS):
    with DatasetWriter(path, ATTRS, resume=True) as writer:
        done = set(writer.episode_names)
        for i, length in enumerate(lengths):
            if f"ep{i}" not in done:
                writer.write_episode(f"ep{i}", make_episode(i, length))


@pytest.mark.parametrize("killed_at", ["arrays", "names", "ends_resized"])
def test_resume_after_partial_episode(tmp_path, killed_at):
    """Simulate a kill at each step of the commit protocol of episode 2, then resume."""
    path = tmp_path / "ds.zarr"
    writer = DatasetWriter(path, ATTRS)
    for i in range(2):
        writer.write_episode(f"ep{i}", make_episode(i, LENGTHS[i]))
    writer.close()  # the kill: the lock dies with its process
    # Step 1 of episode 2, cut half-way: some arrays grown and filled with garbage.
    root = zarr.open_group(str(path), mode="r+")
    for key in ("point_cloud", "state"):
        arr = root["data"][key]
        arr.resize((arr.shape[0] + 33,) + arr.shape[1:])
        arr[-33:] = 7
    if killed_at in ("names", "ends_resized"):
        root.attrs["episode_names"] = ["ep0", "ep1", "ep2"]
    if killed_at == "ends_resized":
        root["meta/episode_ends"].resize((3,))  # the new end never written: reads as fill 0
    reader = open_dataset(path)
    assert reader.episode_names == ["ep0", "ep1"] and reader.num_frames == 200 and not reader.complete
    assert reader.get("point_cloud").shape == (200, 8, 3)

    writer = DatasetWriter(path, ATTRS, resume=True)
    assert writer.episode_names == ["ep0", "ep1"] and writer.num_frames == 200
    assert open_dataset(path).array("point_cloud").shape[0] == 200  # garbage truncated
    writer.close()
    _resume_and_finish(path)
    assert_store_equals(path)


def test_resume_before_first_commit_recreates_arrays(tmp_path):
    path = tmp_path / "ds.zarr"
    writer = DatasetWriter(path, ATTRS)
    writer.data.create_array("point_cloud", shape=(5, 8, 3), dtype="float32")  # half-made first episode
    writer.close()
    _resume_and_finish(path)
    assert_store_equals(path)


def test_resume_refuses_different_provenance(tmp_path):
    path = tmp_path / "ds.zarr"
    write_store(path)
    changed = {**ATTRS, "layout_hash": "zzz", "source_sha256": "beef"}
    with pytest.raises(DatasetError, match="provenance differs.*layout_hash: store has 'abc123', this run has 'zzz'"):
        DatasetWriter(path, changed, resume=True)
    with pytest.raises(DatasetError, match="source_sha256"):
        DatasetWriter(path, {**ATTRS, "source_sha256": "beef"}, resume=True)
    with pytest.raises(DatasetError, match="cameras"):
        DatasetWriter(path, {**ATTRS, "cameras": [{"name": "cam0", "fx": 504.0}]}, resume=True)
    # a path that is only a provenance-neutral detail may differ
    DatasetWriter(path, {**ATTRS, "source_file": "/elsewhere/rl.h5"}, resume=True).finalize()
    with pytest.raises(DatasetError, match="Zarr format 2, zarr_format=3"):
        DatasetWriter(path, ATTRS, resume=True, zarr_format=3)


def test_episode_validation_errors_name_the_field(tmp_path):
    writer = DatasetWriter(tmp_path / "ds.zarr", ATTRS)
    writer.write_episode("ep0", make_episode(0, 10))
    with pytest.raises(DatasetError, match="already in the store"):
        writer.write_episode("ep0", make_episode(0, 10))
    bad = make_episode(1, 10)
    bad["point_cloud"] = bad["point_cloud"][:, :4]
    with pytest.raises(DatasetError, match=r"data/point_cloud has trailing shape \(4, 3\)"):
        writer.write_episode("ep1", bad)
    missing = make_episode(1, 10)
    del missing["tactile"]
    with pytest.raises(DatasetError, match=r"missing keys \['tactile'\]"):
        writer.write_episode("ep1", missing)
    ragged = make_episode(1, 10)
    ragged["state"] = ragged["state"][:9]
    with pytest.raises(DatasetError, match="one common length"):
        writer.write_episode("ep1", ragged)
    assert open_dataset(tmp_path / "ds.zarr").episode_names == ["ep0"]


def test_reader_rejects_foreign_store(tmp_path):
    zarr.open_group(str(tmp_path / "x.zarr"), mode="w", zarr_format=2).attrs["format"] = "other"
    with pytest.raises(DatasetError, match="'format' is 'other'"):
        open_dataset(tmp_path / "x.zarr")
    with pytest.raises(DatasetError, match="not a Zarr store"):
        open_dataset(tmp_path / "missing.zarr")


def test_writer_memory_does_not_grow_with_episodes(tmp_path):
    """Peak traced memory while writing episode 30 is that of episode 3, far below the data written."""
    import tracemalloc

    writer = DatasetWriter(tmp_path / "ds.zarr", ATTRS)
    episode = {"point_cloud": np.random.default_rng(0).normal(size=(100, 1024, 3)).astype(np.float32)}
    peaks = []
    tracemalloc.start()
    for i in range(30):
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        writer.write_episode(f"ep{i}", episode)
        peaks.append(tracemalloc.get_traced_memory()[1] - before)
    tracemalloc.stop()
    assert peaks[-1] < 1.5 * peaks[2] + 1e6
    assert max(peaks) < 3 * episode["point_cloud"].nbytes  # about one episode, never the 30 written
