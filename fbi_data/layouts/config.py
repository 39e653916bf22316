"""Settings of the layout tools whose defaults the command line shares with the Python API."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class AutoLayoutConfig:
    """``fbi-data layout auto`` / :func:`fbi_data.layouts.auto.auto_layout`."""

    pitch: float = 0.004
    """Keypoint spacing (m) of the grids on each link."""
    sides: Literal["all", "contact"] = "all"
    """Which of each link's collision surface gets keypoints: 'all' (every side, where MuJoCo's contacts
    can be) or 'contact' (the contact-facing side only, a palm-side layout)."""
