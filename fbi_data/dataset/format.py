"""Constants of the ``fbi-dataset`` Zarr layout, version 3 (docs/dataset-format.md)."""

from __future__ import annotations

import json

import numcodecs
import zarr.codecs

FORMAT_NAME = "fbi-dataset"
#: 3: every chunk carries a checksum of its stored bytes (:func:`chunk_codecs`); 2: every chunk stored (a
#: missing one is damage) and ``meta/episode_ends`` never longer than the committed episodes; 1: the same
#: arrays, written before these guarantees (1 and 2 are still read and verified, without checksums)
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
#: the first version whose chunks carry checksums
CHECKSUM_VERSION = 3
#: Frames per chunk along the time axis (whole extent along the other axes).
CHUNK_FRAMES = 100
DATA_GROUP = "data"
EPISODE_ENDS = "meta/episode_ends"
#: Root attributes that must match for a run to resume into an existing store:
#: the source, the layout and the configuration that shape the data.
PROVENANCE_KEYS = (
    "format",
    "format_version",
    "hand",
    "layout_name",
    "layout_hash",
    "hand_identity",
    "link_names",
    "keypoint_link",
    "contact",
    "contact_geometry",
    "cameras",
    "num_points",
    "control_hz",
    "source_sha256",
)

#: Root attributes that must match as well for a run to resume into an existing store (what else a replay
#: setting changes in the store: a resumed run that differed would mix two kinds of episode); not required
#: of a store by ``verify``, as older stores may lack some
RESUME_KEYS = PROVENANCE_KEYS + (
    "sensor_layout_name", "sensor_layout_hash", "segment_names", "contact_parts", "object_geometry",
    "link_contact", "sensor_model", "vision",
)
#: fields of those attributes that change only the speed of a replay (may differ on resume)
SPEED_ONLY = {"vision": ("frames_per_batch", "fps_method")}


def resume_differences(stored: dict, new: dict) -> list[tuple[str, object, object]]:
    """``(field, stored value, new value)`` for every :data:`RESUME_KEYS` field (``vision.seed`` for a
    section's field) where the store's attributes and a resuming run's differ."""
    out = []
    for key in RESUME_KEYS:
        if key not in stored and key not in new:
            continue
        a, b = stored.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [(f"{key}.{sub}", a.get(sub), b.get(sub)) for sub in sorted(set(a) | set(b))
                    if sub not in SPEED_ONLY.get(key, ()) and a.get(sub) != b.get(sub)]
        elif a != b:
            out.append((key, a, b))
    return out


class DatasetError(ValueError):
    """A store that cannot be created, resumed or read; the message names the store and field."""


def compressor(zarr_format: int):
    """Blosc lz4 level 5 with byte shuffle, as the format's codec object (docs/dataset-format.md: why lz4)."""
    if zarr_format == 2:
        return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
    if zarr_format == 3:
        return zarr.codecs.BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")
    raise DatasetError(f"zarr_format: must be 2 or 3, got {zarr_format!r}")


def chunk_codecs(zarr_format: int) -> dict:
    """``create_array`` keywords of a data array: Blosc (:func:`compressor`), then a checksum of the compressed
    bytes, so that any changed byte of a chunk file fails its read. Zarr 2: Blosc as the filter and numcodecs'
    CRC32 as the last codec (in numcodecs since 0.6, so zarr 2.12 readers decode it); zarr 3: the core
    ``crc32c`` codec after Blosc."""
    if zarr_format == 2:
        return {"filters": [compressor(2)], "compressors": numcodecs.CRC32()}
    return {"compressors": [compressor(zarr_format), zarr.codecs.Crc32cCodec()]}


def has_checksum(arr) -> bool:
    """Whether the last codec of the Zarr array ``arr`` checks its chunks' bytes (as :func:`chunk_codecs`)."""
    meta = arr.metadata
    if meta.zarr_format == 2:
        return meta.compressor is not None and meta.compressor.codec_id in ("crc32", "crc32c")
    return bool(meta.codecs) and isinstance(meta.codecs[-1], zarr.codecs.Crc32cCodec)


def json_normalized(value):
    """``value`` as it reads back from a JSON attribute (tuples -> lists, numpy -> Python)."""
    return json.loads(json.dumps(value, default=_json_default))


def _json_default(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"attribute value of type {type(obj).__name__} is not JSON serialisable")
