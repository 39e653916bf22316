"""Map readings of a real sensor array (e.g. the 148-taxel Shadow sensor) to dense keypoints and back.

Both layouts share region ids and region-local coordinates ``uv`` (m, lower-left origin).
Within each region the sensors form a rectilinear grid (``n_u`` x ``n_v`` distinct u and v
values); a keypoint's reading is the bilinear interpolation of the four sensors of the grid
cell it falls in (coordinates clamped to the sensor grid, so keypoints outside it take the
nearest edge's interpolation; a grid with one column or row interpolates linearly along
the other axis). The backward map (keypoints -> sensors) is the least-squares inverse of
the forward matrix: ``s = argmin ||W s - k||``, which returns the exact sensor values for
any keypoint field the forward map can produce, and a constant for a constant field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fbi_data.layouts.format import Layout


@dataclass
class SensorMap:
    """Linear maps between S sensor readings and K keypoint readings.

    forward: (K, S) bilinear weights, rows sum to 1: ``kp = forward @ sensors``.
    backward: (S, K) least-squares inverse: ``sensors = backward @ kp``.
    """

    sensor_layout: str
    keypoint_layout: str
    forward: np.ndarray
    backward: np.ndarray

    def sensors_to_keypoints(self, readings: np.ndarray) -> np.ndarray:
        """(..., S) sensor readings -> (..., K) keypoint readings (same unit)."""
        return np.asarray(readings) @ self.forward.T

    def keypoints_to_sensors(self, readings: np.ndarray) -> np.ndarray:
        """(..., K) keypoint readings -> (..., S) sensor readings (least squares)."""
        return np.asarray(readings) @ self.backward.T


def _axis_weights(grid: np.ndarray, x: float) -> list[tuple[int, float]]:
    """Linear interpolation weights of ``x`` on sorted 1D ``grid`` (clamped)."""
    if len(grid) == 1:
        return [(0, 1.0)]
    x = float(np.clip(x, grid[0], grid[-1]))
    i = int(np.clip(np.searchsorted(grid, x, side="right") - 1, 0, len(grid) - 2))
    t = (x - grid[i]) / (grid[i + 1] - grid[i])
    return [(i, 1.0 - t), (i + 1, t)]


def _unique_coords(values: np.ndarray, tol: float = 2e-4) -> np.ndarray:
    """Distinct coordinates of a grid, merging values closer than ``tol`` (m)."""
    out: list[float] = []
    for v in np.sort(values):
        if not out or v - out[-1] > tol:
            out.append(float(v))
    return np.asarray(out)


def build_sensor_map(sensors: Layout, keypoints: Layout) -> SensorMap:
    """The bilinear region map from ``sensors`` (e.g. shadow_sensor_148) to ``keypoints`` (shadow_456)."""
    if sensors.hand_identity != keypoints.hand_identity:
        raise ValueError(f"layouts are for different hands: {sensors.name} ({sensors.hand}) vs {keypoints.name} ({keypoints.hand})")
    K, S = keypoints.num_keypoints, sensors.num_keypoints
    W = np.zeros((K, S))
    for region in np.unique(keypoints.kp_region):
        s_idx = np.flatnonzero(sensors.kp_region == region)
        k_idx = np.flatnonzero(keypoints.kp_region == region)
        if len(s_idx) == 0:
            raise ValueError(f"{sensors.name}: no sensor in region {region} ({keypoints.region_name(int(region))}) that {keypoints.name} uses")
        suv = sensors.kp_uv[s_idx]
        us, vs = _unique_coords(suv[:, 0]), _unique_coords(suv[:, 1])
        if len(us) * len(vs) != len(s_idx):
            raise ValueError(f"{sensors.name}: sensors of region {region} do not form a full rectilinear grid ({len(s_idx)} sensors, {len(us)} x {len(vs)} coordinates)")
        cell = {}
        for j, (u, v) in zip(s_idx, suv):
            cell[(int(np.argmin(np.abs(us - u))), int(np.argmin(np.abs(vs - v))))] = j
        for k in k_idx:
            u, v = keypoints.kp_uv[k]
            for iu, wu in _axis_weights(us, u):
                for iv, wv in _axis_weights(vs, v):
                    W[k, cell[(iu, iv)]] += wu * wv
    missing = set(np.unique(sensors.kp_region)) - set(np.unique(keypoints.kp_region))
    if missing:
        raise ValueError(f"{keypoints.name}: has no keypoints in sensor region(s) {sorted(int(m) for m in missing)}")
    return SensorMap(sensors.name, keypoints.name, W, np.linalg.pinv(W))
