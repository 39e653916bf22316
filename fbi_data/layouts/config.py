"""Settings of the layout tools whose defaults the command line shares with the Python API."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AutoLayoutConfig:
    """``fbi-data layout auto`` / :func:`fbi_data.layouts.auto.auto_layout`."""

    pitch: float = 0.004
    """Keypoint spacing (m) of the grid on each link's contact-facing side."""
