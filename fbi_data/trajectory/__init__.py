"""The ``fbi-rl`` trajectory format (HDF5): schema, reader, writer and validator.

Nothing else in the toolkit parses HDF5 trajectories; see docs/rl-format.md. Names are imported on
first use, so that ``fbi-data`` registers ``validate`` without loading h5py.
"""

from fbi_data.lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, {
    "FORMAT_NAME": "fbi_data.trajectory.format",
    "FORMAT_VERSION": "fbi_data.trajectory.format",
    "Episode": "fbi_data.trajectory.format",
    "TrajectoryHeader": "fbi_data.trajectory.format",
    "TrajectoryReader": "fbi_data.trajectory.io",
    "TrajectoryWriter": "fbi_data.trajectory.io",
    "read_trajectory": "fbi_data.trajectory.io",
    "write_trajectory": "fbi_data.trajectory.io",
    "Problem": "fbi_data.trajectory.validate",
    "ValidationReport": "fbi_data.trajectory.validate",
    "validate_file": "fbi_data.trajectory.validate",
})

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "Episode",
    "TrajectoryHeader",
    "TrajectoryReader",
    "TrajectoryWriter",
    "read_trajectory",
    "write_trajectory",
    "Problem",
    "ValidationReport",
    "validate_file",
]
