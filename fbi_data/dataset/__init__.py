"""The ``fbi-dataset`` Zarr store: streaming, resumable writer and reader (docs/dataset-format.md).

Names are imported on first use, so that ``fbi-data`` registers ``verify`` without loading Zarr.
"""

from fbi_data.lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, {
    "CHUNK_FRAMES": "fbi_data.dataset.format",
    "FORMAT_NAME": "fbi_data.dataset.format",
    "FORMAT_VERSION": "fbi_data.dataset.format",
    "PROVENANCE_KEYS": "fbi_data.dataset.format",
    "DatasetError": "fbi_data.dataset.format",
    "DatasetReader": "fbi_data.dataset.reader",
    "open_dataset": "fbi_data.dataset.reader",
    "DatasetWriter": "fbi_data.dataset.writer",
})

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
