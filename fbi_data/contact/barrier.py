"""IPC clamped-log barrier on squared distances, and the tactile force built on it.

Both a numpy reference (for tests and host code) and Warp functions (for the
contact kernel) live here, with the same names and the same formulas; the Warp
versions end in ``_wp`` and work in float64. Conventions follow IPC Toolkit
(``ipctk.barrier``): the barrier takes a squared distance ``x = d**2`` and a
squared threshold ``x_hat = d_hat**2``. See ``docs/contact-model.md``.

    b(x)   = -(x - x_hat)^2 ln(x / x_hat)                 0 < x < x_hat, else 0
    b'(x)  = (x_hat - x) (2 ln(x / x_hat) - x_hat / x + 1)
    b''(x) = -2 ln(x / x_hat) + 2 x_hat / x + (x_hat / x)^2 - 3

The force magnitude of one taxel at signed distance ``d`` (m) is

    g(d) = -db/dd = -2 d b'(d^2)                          d_ext <= d < d_hat
    g(d) = g(d_ext) + g'(d_ext) (d - d_ext)               d < d_ext (interpenetration)
    F(d) = kappa * area * g(d)

where ``g'(d) = dg/dd = -2 b'(d^2) - 4 d^2 b''(d^2)`` (negative: the force grows
as the gap closes). The linear extension below ``d_ext > 0`` is C1, finite and
strictly increasing as ``d`` decreases, so penetrating states never give inf/NaN.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})  # no gradient flows through these kernels: forward code only

# ---------------------------------------------------------------- numpy reference


def barrier(x: np.ndarray, x_hat: float) -> np.ndarray:
    """Clamped log barrier ``b(x)`` on squared distance ``x`` (m^2), threshold ``x_hat`` (m^2); m^4."""
    x = np.asarray(x, dtype=np.float64)
    inside = (x > 0) & (x < x_hat)
    xs = np.where(inside, x, x_hat)
    return np.where(inside, -((xs - x_hat) ** 2) * np.log(xs / x_hat), 0.0)


def barrier_first_derivative(x: np.ndarray, x_hat: float) -> np.ndarray:
    """``db/dx`` (m^2) of :func:`barrier`; zero outside ``(0, x_hat)``."""
    x = np.asarray(x, dtype=np.float64)
    inside = (x > 0) & (x < x_hat)
    xs = np.where(inside, x, x_hat)
    return np.where(inside, (x_hat - xs) * (2.0 * np.log(xs / x_hat) - x_hat / xs + 1.0), 0.0)


def barrier_second_derivative(x: np.ndarray, x_hat: float) -> np.ndarray:
    """``d2b/dx2`` (dimensionless) of :func:`barrier`; zero outside ``(0, x_hat)``."""
    x = np.asarray(x, dtype=np.float64)
    inside = (x > 0) & (x < x_hat)
    xs = np.where(inside, x, x_hat)
    r = x_hat / xs
    return np.where(inside, -2.0 * np.log(xs / x_hat) + 2.0 * r + r * r - 3.0, 0.0)


def barrier_gap_force(d: np.ndarray, d_hat: float, d_ext: float) -> np.ndarray:
    """Unscaled force ``g(d) = -db/dd`` (m^3) at signed distance ``d`` (m), with the linear extension below ``d_ext``."""
    d = np.asarray(d, dtype=np.float64)
    x_hat = d_hat * d_hat
    x_ext = d_ext * d_ext
    g_ext = -2.0 * d_ext * barrier_first_derivative(x_ext, x_hat)
    slope = -2.0 * barrier_first_derivative(x_ext, x_hat) - 4.0 * x_ext * barrier_second_derivative(x_ext, x_hat)
    dc = np.maximum(d, d_ext)
    g_barrier = -2.0 * dc * barrier_first_derivative(dc * dc, x_hat)
    return np.where(d < d_ext, g_ext + slope * (d - d_ext), g_barrier)


def barrier_force(d: np.ndarray, d_hat: float, d_ext: float, kappa: float, area: np.ndarray | float) -> np.ndarray:
    """Taxel force (N) ``kappa * area * g(d)``: ``kappa`` N/m^5, ``area`` m^2, ``d`` signed m."""
    return kappa * np.asarray(area, dtype=np.float64) * barrier_gap_force(d, d_hat, d_ext)


# ---------------------------------------------------------------- Warp (float64)


@wp.func
def barrier_first_derivative_wp(x: wp.float64, x_hat: wp.float64) -> wp.float64:
    """``b'(x)`` as :func:`barrier_first_derivative`."""
    if x <= wp.float64(0.0) or x >= x_hat:
        return wp.float64(0.0)
    return (x_hat - x) * (wp.float64(2.0) * wp.log(x / x_hat) - x_hat / x + wp.float64(1.0))


@wp.func
def barrier_second_derivative_wp(x: wp.float64, x_hat: wp.float64) -> wp.float64:
    """``b''(x)`` as :func:`barrier_second_derivative`."""
    if x <= wp.float64(0.0) or x >= x_hat:
        return wp.float64(0.0)
    r = x_hat / x
    return wp.float64(-2.0) * wp.log(x / x_hat) + wp.float64(2.0) * r + r * r - wp.float64(3.0)


@wp.func
def barrier_gap_force_wp(d: wp.float64, d_hat: wp.float64, d_ext: wp.float64) -> wp.float64:
    """``g(d)`` (m^3) as :func:`barrier_gap_force`."""
    x_hat = d_hat * d_hat
    if d >= d_hat:
        return wp.float64(0.0)
    if d >= d_ext:
        return wp.float64(-2.0) * d * barrier_first_derivative_wp(d * d, x_hat)
    x_ext = d_ext * d_ext
    db = barrier_first_derivative_wp(x_ext, x_hat)
    g_ext = wp.float64(-2.0) * d_ext * db
    slope = wp.float64(-2.0) * db - wp.float64(4.0) * x_ext * barrier_second_derivative_wp(x_ext, x_hat)
    return g_ext + slope * (d - d_ext)
