"""The ``fbi-rl`` trajectory format (HDF5): schema, reader, writer and validator.

Nothing else in the toolkit parses HDF5 trajectories; see docs/rl-format.md.
"""

from fbi_data.trajectory.format import FORMAT_NAME, FORMAT_VERSION, Episode, TrajectoryHeader
from fbi_data.trajectory.io import TrajectoryReader, TrajectoryWriter, read_trajectory, write_trajectory
from fbi_data.trajectory.validate import Problem, ValidationReport, validate_file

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
