"""The writer's own chunk encoding (format 2) against zarr's: the same files, byte for byte."""

from __future__ import annotations

import numcodecs
import numpy as np
import zarr

from fbi_data.dataset import DatasetWriter
from fbi_data.dataset.format import chunk_codecs, compressor
from fbi_data.dataset.writer import ARRAY_CONFIG

from .test_dataset_store import ATTRS, make_episode

# group sizes that leave chunks of 100 frames half filled between groups, and an episode longer than a chunk
GROUPS = [[37], [100, 64], [250], [1], [99, 3]]


def chunk_files(path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted((path / "data").rglob("*"))
            if p.is_file() and not p.name.startswith(".")}


def zarr_reference(path, episodes: list[dict[str, np.ndarray]], codecs: dict | None = None) -> None:
    """The same frames written through zarr's own array writes, one group at a time, with the format's codecs
    (Blosc, then the checksum) or ``codecs``."""
    codecs = codecs or chunk_codecs(2)
    data = zarr.open_group(str(path), mode="w", zarr_format=2).create_group("data")
    start = 0
    arrays = {}
    for group in episodes:
        for key in group[0]:
            value = np.concatenate([e[key] for e in group])
            if key not in arrays:
                arrays[key] = data.create_array(key, shape=(0,) + value.shape[1:], chunks=(100,) + value.shape[1:],
                                                dtype=value.dtype, fill_value=0, config=ARRAY_CONFIG, **codecs)
            arrays[key].resize((start + len(value),) + value.shape[1:])
            arrays[key][start:] = value
        start += sum(len(e["state"]) for e in group)


def test_chunks_equal_zarr_writes(tmp_path):
    groups = [[make_episode(10 * g + i, n) for i, n in enumerate(sizes)] for g, sizes in enumerate(GROUPS)]
    with DatasetWriter(tmp_path / "ours.zarr", ATTRS) as writer:
        for g, group in enumerate(groups):
            writer.write_episodes([(f"g{g}e{i}", e) for i, e in enumerate(group)])
    zarr_reference(tmp_path / "zarr.zarr", groups)
    ours, theirs = chunk_files(tmp_path / "ours.zarr"), chunk_files(tmp_path / "zarr.zarr")
    assert [k for k in ours if not k.endswith((".zarray", ".zattrs"))] == [k for k in theirs if not k.endswith((".zarray", ".zattrs"))]
    for key, blob in theirs.items():
        if not key.endswith((".zarray", ".zattrs")):
            assert ours[key] == blob, key
    assert not list((tmp_path / "ours.zarr").rglob(".*.tmp"))  # no temporary file left behind


def test_resumed_store_equals_one_run(tmp_path):
    """A writer resumed after a group that ended mid-chunk reads the chunk's frames back from the store."""
    groups = [[make_episode(10 * g + i, n) for i, n in enumerate(sizes)] for g, sizes in enumerate(GROUPS)]
    named = [[(f"g{g}e{i}", e) for i, e in enumerate(group)] for g, group in enumerate(groups)]
    with DatasetWriter(tmp_path / "one.zarr", ATTRS) as writer:
        for group in named:
            writer.write_episodes(group)
    for cut in range(1, len(named)):
        path = tmp_path / f"resumed{cut}.zarr"
        writer = DatasetWriter(path, ATTRS)
        for group in named[:cut]:
            writer.write_episodes(group)
        writer.close()
        with DatasetWriter(path, ATTRS, resume=True) as writer:
            for group in named[cut:]:
                writer.write_episodes(group)
        assert chunk_files(path) == chunk_files(tmp_path / "one.zarr"), cut


def test_filters_are_applied(tmp_path):
    """A filter on the array (a checksum, say) goes into every chunk the writer encodes, as zarr would."""
    groups = [[make_episode(g, n)] for g, n in enumerate([130, 70])]
    path = tmp_path / "crc.zarr"
    writer = DatasetWriter(path, ATTRS)
    for key, value in groups[0][0].items():  # the arrays made beforehand, with a CRC32C filter
        writer.arrays[key] = writer.data.create_array(
            key, shape=(0,) + value.shape[1:], chunks=(100,) + value.shape[1:], dtype=value.dtype, fill_value=0,
            filters=[numcodecs.CRC32C()], compressors=compressor(2), config=ARRAY_CONFIG)
    for g, group in enumerate(groups):
        writer.write_episodes([(f"e{g}", group[0])])
    writer.finalize()
    zarr_reference(tmp_path / "zarr.zarr", groups, {"filters": [numcodecs.CRC32C()], "compressors": compressor(2)})
    theirs = chunk_files(tmp_path / "zarr.zarr")
    for key, blob in chunk_files(path).items():
        if not key.endswith((".zarray", ".zattrs")):
            assert blob == theirs[key], key
    np.testing.assert_array_equal(zarr.open_group(str(path), mode="r")["data/state"][:],
                                  np.concatenate([g[0]["state"] for g in groups]))
