"""Contact-keypoint layouts: files in ``keypoint_layouts/``, generation from specs, validation,
the real-sensor mapping, the sparse link-wise layout, rendering and the browser editor.

Replay uses :func:`load_layout` and the :class:`Layout` arrays (see ``docs/layouts.md``).
"""

from fbi_data.layouts.format import Layout, layout_hash, list_layouts, load_layout
from fbi_data.layouts.sensor_map import SensorMap, build_sensor_map
from fbi_data.layouts.sparse import SparseLayout, sparse_from_dense

__all__ = ["Layout", "SensorMap", "SparseLayout", "build_sensor_map", "layout_hash", "list_layouts", "load_layout", "sparse_from_dense"]
