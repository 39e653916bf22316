"""Constants of the ``fbi-dataset`` Zarr layout, version 2 (docs/dataset-format.md)."""

from __future__ import annotations

import json

import numcodecs
import zarr.codecs

FORMAT_NAME = "fbi-dataset"
#: 2: every chunk stored (a missing one is damage) and ``meta/episode_ends`` never longer than the
#: committed episodes; 1: the same arrays, written before these guarantees (still read)
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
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


class DatasetError(ValueError):
    """A store that cannot be created, resumed or read; the message names the store and field."""


def compressor(zarr_format: int):
    """Blosc zstd level 3 with byte shuffle, as the format's codec object."""
    if zarr_format == 2:
        return numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
    if zarr_format == 3:
        return zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
    raise DatasetError(f"zarr_format: must be 2 or 3, got {zarr_format!r}")


def json_normalized(value):
    """``value`` as it reads back from a JSON attribute (tuples -> lists, numpy -> Python)."""
    return json.loads(json.dumps(value, default=_json_default))


def _json_default(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"attribute value of type {type(obj).__name__} is not JSON serialisable")
