"""A reader written against the zarr 2 API (zarr 2.18 in its own venv) opens our format-2 store."""

from __future__ import annotations

import subprocess
import textwrap

import numpy as np

from fbi_data.dataset import DatasetWriter

READER = textwrap.dedent(
    """
    import sys
    import numpy as np
    import zarr
    assert zarr.__version__.startswith("2."), zarr.__version__
    root = zarr.open(sys.argv[1], "r")
    expected = np.load(sys.argv[2])
    np.testing.assert_array_equal(root["data/point_cloud"][:], expected["point_cloud"])
    np.testing.assert_array_equal(root["data/tactile"][:], expected["tactile"])
    np.testing.assert_array_equal(root["meta/episode_ends"][:], expected["episode_ends"])
    assert root["meta/episode_ends"].dtype == np.int64
    assert root["data/point_cloud"].chunks == (100, 16, 3)
    assert root["data/point_cloud"].filters[0].cname == "lz4" and root["data/point_cloud"].compressor.codec_id == "crc32"
    assert root.attrs["format"] == "fbi-dataset" and root.attrs["complete"] is True
    assert list(root.attrs["episode_names"]) == ["a", "b"]
    print("zarr", zarr.__version__, "ok")
    """
)


def test_zarr2_api_reads_format2_store(tmp_path, zarr2_python):
    rng = np.random.default_rng(0)
    eps = [
        {"point_cloud": rng.normal(size=(n, 16, 3)).astype(np.float32),
         "tactile": rng.integers(0, 2, size=(n, 456)).astype(np.uint8)}
        for n in (120, 95)
    ]
    path = tmp_path / "ds.zarr"
    with DatasetWriter(path, {"hand": "shadow"}) as writer:
        writer.write_episode("a", eps[0])
        writer.write_episode("b", eps[1])
    expected = tmp_path / "expected.npz"
    np.savez(expected, point_cloud=np.concatenate([e["point_cloud"] for e in eps]),
             tactile=np.concatenate([e["tactile"] for e in eps]), episode_ends=np.array([120, 215]))
    script = tmp_path / "read_with_zarr2.py"
    script.write_text(READER)
    result = subprocess.run([zarr2_python, str(script), str(path), str(expected)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.startswith("zarr 2.18")


FLIPPED = textwrap.dedent(
    """
    import sys
    import zarr
    arr = zarr.open(sys.argv[1], "r")["data/point_cloud"]
    try:
        arr[:]
    except RuntimeError as exc:
        print("refused", "checksum" in str(exc))
    else:
        print("read it")
    """
)


def test_zarr2_api_refuses_a_chunk_with_a_changed_byte(tmp_path, zarr2_python):
    path = tmp_path / "ds.zarr"
    with DatasetWriter(path, {"hand": "shadow"}) as writer:
        writer.write_episode("a", {"point_cloud": np.random.default_rng(1).normal(size=(50, 16, 3)).astype(np.float32)})
    chunk = path / "data" / "point_cloud" / "0.0.0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01
    chunk.write_bytes(bytes(data))
    script = tmp_path / "flipped.py"
    script.write_text(FLIPPED)
    result = subprocess.run([zarr2_python, str(script), str(path)], capture_output=True, text=True, timeout=120)
    assert result.stdout.strip() == "refused True", result.stdout + result.stderr
