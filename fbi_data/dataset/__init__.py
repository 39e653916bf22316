"""The ``fbi-dataset`` Zarr store: streaming, resumable writer and reader (docs/dataset-format.md)."""

from fbi_data.dataset.format import (
    CHUNK_FRAMES,
    FORMAT_NAME,
    FORMAT_VERSION,
    PROVENANCE_KEYS,
    DatasetError,
)
from fbi_data.dataset.reader import DatasetReader, open_dataset
from fbi_data.dataset.writer import DatasetWriter

__all__ = [
    "CHUNK_FRAMES",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "PROVENANCE_KEYS",
    "DatasetError",
    "DatasetReader",
    "DatasetWriter",
    "open_dataset",
]
