"""``fbi-data verify`` finds each kind of damage, one line naming array and chunk; ``inspect`` points to it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from fbi_data.cli import main
from fbi_data.dataset import PROVENANCE_KEYS, DatasetWriter
from fbi_data.dataset.format import compressor
from fbi_data.dataset.verify import verify_store

K, NP = 6, 8
ATTRS = {key: f"value of {key}" for key in PROVENANCE_KEYS if key not in ("format", "format_version")}
ATTRS.update(link_names=["l0", "l1"], keypoint_link=[0, 0, 0, 1, 1, 1], num_points=NP, control_hz=30.0)


def _episode(i, n):
    rng = np.random.default_rng(i)
    return {"point_cloud": rng.normal(size=(n, NP, 3)).astype(np.float32),
            "point_flow": rng.normal(size=(n, NP, 3)).astype(np.float32),
            "keypoints": rng.normal(size=(n, K, 3)).astype(np.float32),
            "tactile": rng.integers(0, 2, size=(n, K)).astype(np.uint8),
            "tactile_force": rng.uniform(size=(n, K)).astype(np.float32),
            "tactile_link": np.zeros((n, 2), np.uint8),  # all-zero chunks are stored too
            "state": rng.normal(size=(n, 4)).astype(np.float32)}


@pytest.fixture
def store(tmp_path):
    path = tmp_path / "ds.zarr"
    with DatasetWriter(path, ATTRS, chunk_frames=10) as w:
        w.write_episodes([("e0", _episode(0, 17)), ("e1", _episode(1, 25))])
        w.write_episode("e2", _episode(2, 13))
    return path


def _verify(path, capsys):
    code = main(["verify", str(path), "--quiet"])
    out = capsys.readouterr()
    return code, out.out + out.err


def _inspect(path, capsys):
    code = main(["inspect", str(path)])
    return code, capsys.readouterr().err


def test_a_sound_store_verifies(store, capsys):
    code, text = _verify(store, capsys)
    assert code == 0 and text.strip() == f"{store}: ok, 3 episodes, 55 frames, 42 chunks read"
    assert _inspect(store, capsys)[0] == 0


def test_deleted_chunk(store, capsys):
    (store / "data" / "point_cloud" / "1.0.0").unlink()
    (store / "data" / "tactile_link" / "3.0").unlink()  # all zeros: reads back the same, still lost
    code, text = _verify(store, capsys)
    assert code == 1
    assert f"{store}: data/point_cloud chunk 1 (frames 10-19): missing" in text
    assert "data/tactile_link chunk 3 (frames 30-39): missing" in text
    assert len(text.strip().splitlines()) == 2
    code, err = _inspect(store, capsys)
    assert code == 1 and "is missing" in err and f"run fbi-data verify {store}" in err


def test_truncated_chunk(store, capsys):
    chunk = store / "data" / "tactile" / "2.0"
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) // 2])
    code, text = _verify(store, capsys)
    assert code == 1 and "data/tactile chunk 2 (frames 20-29): checksum mismatch, its bytes changed on disk" in text
    assert len(text.strip().splitlines()) == 1


@pytest.fixture
def legacy_store(tmp_path, monkeypatch):
    """A store as format version 2 wrote it: Blosc alone, no chunk checksum."""
    from fbi_data.dataset import writer

    monkeypatch.setattr(writer, "FORMAT_VERSION", 2)
    monkeypatch.setattr(writer, "chunk_codecs", lambda zarr_format: {"compressors": compressor(zarr_format)})
    path = tmp_path / "v2.zarr"
    with DatasetWriter(path, ATTRS, chunk_frames=10) as w:
        w.write_episodes([("e0", _episode(0, 17)), ("e1", _episode(1, 25))])
    monkeypatch.undo()
    return path


def test_a_store_of_version_2_still_verifies_saying_it_has_no_checksums(legacy_store, capsys):
    assert zarr.open_group(str(legacy_store), mode="r").attrs["format_version"] == 2
    code, text = _verify(legacy_store, capsys)
    assert code == 0 and text.startswith(f"{legacy_store}: ok, 2 episodes, 42 frames, 35 chunks read (format version 2:")
    assert "carry no checksum" in text and len(text.strip().splitlines()) == 1
    chunk = legacy_store / "data" / "tactile" / "2.0"
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) // 2])  # Blosc decodes this one into garbage without an error
    code, text = _verify(legacy_store, capsys)
    assert code == 1 and f"data/tactile chunk 2 (frames 20-29): truncated ({len(data) // 2} bytes on disk" in text


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_every_changed_byte_of_a_chunk_fails_verify(tmp_path, zarr_format):
    path = tmp_path / "ds.zarr"
    with DatasetWriter(path, ATTRS, chunk_frames=10, zarr_format=zarr_format) as w:  # one array: a quick verify
        w.write_episodes([(f"e{i}", {"tactile": _episode(i, 12)["tactile"]}) for i in range(2)])
    key = "1.0" if zarr_format == 2 else "c/1/0"
    chunk = path / "data" / "tactile" / key
    data = chunk.read_bytes()
    for i in range(len(data)):  # header, payload and checksum alike
        flipped = bytearray(data)
        flipped[i] ^= 0x10
        chunk.write_bytes(bytes(flipped))
        problems = verify_store(path).problems
        assert any(p.startswith("data/tactile chunk 1 (frames 10-19): ") for p in problems), (i, problems)
    chunk.write_bytes(data)
    assert verify_store(path).ok


def test_eight_flipped_bytes_inside_a_point_cloud_chunk(store, capsys):
    chunk = store / "data" / "point_cloud" / "3.0.0"
    data = bytearray(chunk.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])
    chunk.write_bytes(bytes(data))
    code, text = _verify(store, capsys)
    assert code == 1 and f"{store}: data/point_cloud chunk 3 (frames 30-39): checksum mismatch" in text
    assert len(text.strip().splitlines()) == 1


def test_an_array_stripped_of_its_checksum_is_named(store):
    meta = store / "data" / "state" / ".zarray"
    doc = json.loads(meta.read_text())
    doc["compressor"], doc["filters"] = doc["filters"][0], None
    meta.write_text(json.dumps(doc))
    problems = verify_store(store).problems
    assert any(p.startswith("data/state: its codecs end without a chunk checksum") for p in problems), problems


def test_garbled_chunk(store, capsys):
    chunk = store / "data" / "tactile" / "1.0"
    chunk.write_bytes(bytes(16) + b"x" * 40)
    code, text = _verify(store, capsys)
    assert code == 1 and "data/tactile chunk 1 (frames 10-19): " in text and len(text.strip().splitlines()) == 1
    code, err = _inspect(store, capsys)  # inspect reads tactile for its contact line
    assert code == 1 and "run fbi-data verify" in err and "Traceback" not in err


@pytest.mark.parametrize("edit, needle", [
    (lambda ends: ends.__setitem__(1, 5), "meta/episode_ends[1] = 5 does not increase"),
    (lambda ends: ends.__setitem__(2, 90), "meta/episode_ends[2] = 90 is beyond the 55 frames"),
])
def test_edited_episode_ends(store, capsys, edit, needle):
    edit(zarr.open_group(str(store), mode="r+")["meta/episode_ends"])
    code, text = _verify(store, capsys)
    assert code == 1 and needle in text
    code, err = _inspect(store, capsys)
    assert code == 1 and needle in err and "run fbi-data verify" in err


def test_shortened_array(store, capsys):
    zarr.open_group(str(store), mode="r+")["data/state"].resize((40, 4))
    code, text = _verify(store, capsys)
    assert code == 1 and "data/state: 40 frames, meta/episode_ends ends at 55" in text
    assert _inspect(store, capsys)[0] == 1


def test_non_finite_values(store, capsys):
    arr = zarr.open_group(str(store), mode="r+")["data/point_cloud"]
    arr[23, 2, 1] = np.nan
    arr[54, 0, 0] = np.inf
    code, text = _verify(store, capsys)
    assert code == 1
    assert f"{store}: data/point_cloud chunk 2 (frames 20-29): non-finite value at frame 23" in text
    assert "data/point_cloud chunk 5 (frames 50-54): non-finite value at frame 54" in text


def test_dtype_shape_and_provenance(store, capsys):
    root = zarr.open_group(str(store), mode="r+")
    root.attrs["keypoint_link"] = [0, 1]
    del root.attrs["source_sha256"]
    del root["data/point_flow"]
    root["data"].create_array("point_flow", data=np.zeros((55, NP + 1, 3), np.float64), chunks=(10, NP + 1, 3))
    report = verify_store(store)
    text = "\n".join(report.problems)
    assert "data/point_flow: dtype float64, expected float32" in text
    assert "data/point_flow: Np = 9, but data/point_cloud has Np = 8" in text
    assert "root attribute 'keypoint_link' says 2" in text
    assert "root attributes missing: source_sha256" in text


def test_incomplete_and_foreign_stores(tmp_path, capsys):
    w = DatasetWriter(tmp_path / "k.zarr", ATTRS)
    w.write_episode("e0", _episode(0, 5))
    w.close()  # killed
    code, text = _verify(tmp_path / "k.zarr", capsys)
    assert code == 1 and "incomplete" in text and "fbi-data replay --resume" in text
    zarr.open_group(str(tmp_path / "x.zarr"), mode="w", zarr_format=2)
    code, text = _verify(tmp_path / "x.zarr", capsys)
    assert code == 1 and "'format' is None" in text and len(text.strip().splitlines()) == 1


@pytest.mark.parametrize("which", ["store", "legacy_store"])
def test_a_flipped_episode_ends_chunk_is_one_line_in_inspect_and_verify(which, request, capsys):
    path = request.getfixturevalue(which)
    chunk = path / "meta" / "episode_ends" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    code, err = _inspect(path, capsys)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert str(path) in err and "meta/episode_ends" in err
    code, text = _verify(path, capsys)
    assert code == 1 and "meta/episode_ends" in text and "Traceback" not in text


def test_implausible_magnitudes_are_named(store, capsys):
    arr = zarr.open_group(str(store), mode="r+")["data/point_flow"]
    arr[31, 0, 0] = 1e30  # 1e30 m of flow: what a trajectory of 1e30 m positions would make
    code, text = _verify(store, capsys)
    assert code == 1 and len(text.strip().splitlines()) == 1
    assert "data/point_flow chunk 3 (frames 30-39): value 1e+30 at frame 31 is beyond the plausible +-100" in text


@pytest.mark.parametrize("blank", ["camera saw nothing", "camera missed the object"])
def test_clouds_that_miss_the_object_are_flagged(tmp_path, capsys, blank):
    """Empty clouds (all zeros) and clouds without a point on the object (segment 0) are problems with the fix."""
    eps = []
    for i, n in enumerate((17, 25)):
        ep = _episode(i, n)
        ep["point_segment"] = np.zeros((n, NP), np.int16)  # every point on the object
        eps.append((f"e{i}", ep))
    ep = eps[1][1]
    if blank == "camera saw nothing":
        ep["point_cloud"][4:9] = 0.0
    else:
        ep["point_segment"][4:] = 1  # from frame 4 of e1 on, only the hand is seen: 21 of 42 frames
    good, bad = tmp_path / "good.zarr", tmp_path / "bad.zarr"
    for path, episodes in ((good, [eps[0]]), (bad, eps)):
        with DatasetWriter(path, {**ATTRS, "segment_names": ["object", "l0", "l1"]}, chunk_frames=10) as w:
            w.write_episodes(episodes)
    assert verify_store(good).ok
    code, text = _verify(bad, capsys)
    assert code == 1 and "first at episode 'e1' frame 4" in text and "--camera" in text
    if blank == "camera saw nothing":
        assert f"{bad}: data/point_cloud: 5 of 42 frames are empty" in text
    else:
        assert f"{bad}: data/point_segment: the object (segment 0) is in no point of 21 of 42 frames" in text
