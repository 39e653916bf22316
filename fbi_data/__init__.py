"""fbi_data: replay dexterous-hand trajectories into dense tactile datasets.

Units are metres, radians, seconds and newtons; quaternions are (w, x, y, z);
poses are (7,) arrays ``[x, y, z, qw, qx, qy, qz]`` in the world frame unless a
name says otherwise. See ``docs/conventions.md``.
"""

__version__ = "0.1.0"
