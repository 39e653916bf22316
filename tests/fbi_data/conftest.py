"""Helpers shared by the replay tests of this package."""

from __future__ import annotations

import json

#: a small camera (160 x 144) that still sees the object: replay tests stay fast
CAMERA = json.dumps({"width": 160, "height": 144, "fx": 126.0, "fy": 126.0, "cx": 80.0, "cy": 72.0})
POINTS = "256"


def replay_args(traj, out, *extra) -> list[str]:
    """``fbi-data replay`` arguments of the replay tests: the small camera, 256 points, no progress bar."""
    return ["replay", "--traj", str(traj), "--out", str(out), "--camera", CAMERA, "--points", POINTS, "--quiet", *extra]
