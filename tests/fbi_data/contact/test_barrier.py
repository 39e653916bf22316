"""Barrier functions: numpy reference against IPC Toolkit, Warp against numpy, the extension's properties."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from fbi_data.contact import ContactConfig
from fbi_data.contact.barrier import (
    barrier,
    barrier_first_derivative,
    barrier_first_derivative_wp,
    barrier_force,
    barrier_gap_force,
    barrier_gap_force_wp,
    barrier_second_derivative,
    barrier_second_derivative_wp,
)
from tests.fbi_data.contact.conftest import DEVICES

ipctk = pytest.importorskip("ipctk")


@pytest.fixture(scope="module")
def samples():
    rng = np.random.default_rng(1)
    d_hat = 1e-3
    d = np.concatenate([rng.uniform(1e-6, d_hat * 0.999, 300), np.geomspace(1e-7, d_hat * 0.9999, 50)])
    return d * d, d_hat * d_hat


def test_barrier_matches_ipctk(samples):
    x, x_hat = samples
    ref = np.array([ipctk.barrier(v, x_hat) for v in x])
    ref1 = np.array([ipctk.barrier_first_derivative(v, x_hat) for v in x])
    ref2 = np.array([ipctk.barrier_second_derivative(v, x_hat) for v in x])
    np.testing.assert_allclose(barrier(x, x_hat), ref, rtol=1e-6, atol=0)
    np.testing.assert_allclose(barrier_first_derivative(x, x_hat), ref1, rtol=1e-6, atol=0)
    np.testing.assert_allclose(barrier_second_derivative(x, x_hat), ref2, rtol=1e-6, atol=0)
    outside = np.array([x_hat, 2 * x_hat, 10 * x_hat])
    assert np.all(barrier(outside, x_hat) == 0) and np.all(barrier_first_derivative(outside, x_hat) == 0)
    assert [ipctk.barrier(v, x_hat) for v in outside] == [0.0, 0.0, 0.0]


@wp.kernel
def _eval_barrier(
    x: wp.array(dtype=wp.float64),
    x_hat: wp.float64,
    d_ext: wp.float64,
    out: wp.array2d(dtype=wp.float64),
):
    i = wp.tid()
    out[i, 1] = barrier_first_derivative_wp(x[i], x_hat)
    out[i, 2] = barrier_second_derivative_wp(x[i], x_hat)
    # x doubles as a signed distance for the force (sign flipped on odd entries)
    d = wp.sqrt(x[i])
    if i % 2 == 1:
        d = -d
    out[i, 3] = barrier_gap_force_wp(d, wp.sqrt(x_hat), d_ext)


@pytest.mark.parametrize("device", DEVICES)
def test_warp_barrier_matches_numpy(samples, device):
    x, x_hat = samples
    d_ext = 1e-4
    out = wp.zeros((len(x), 4), dtype=wp.float64, device=device)
    wp.launch(_eval_barrier, dim=len(x), inputs=[wp.array(x, dtype=wp.float64, device=device), x_hat, d_ext, out], device=device)
    got = out.numpy()
    d = np.sqrt(x) * np.where(np.arange(len(x)) % 2 == 1, -1.0, 1.0)
    np.testing.assert_allclose(got[:, 1], barrier_first_derivative(x, x_hat), rtol=1e-12)
    np.testing.assert_allclose(got[:, 2], barrier_second_derivative(x, x_hat), rtol=1e-12)
    np.testing.assert_allclose(got[:, 3], barrier_gap_force(d, np.sqrt(x_hat), d_ext), rtol=1e-12)


def test_gap_force_is_chain_rule_of_barrier():
    """g(d) = -db/dd = -2 d b'(d^2) above d_ext, checked by central differences of ipctk's barrier."""
    d_hat, d_ext = 1e-3, 1e-4
    d = np.linspace(1.5e-4, 9e-4, 12)
    h = 1e-9
    fd = -np.array([(ipctk.barrier((v + h) ** 2, d_hat**2) - ipctk.barrier((v - h) ** 2, d_hat**2)) / (2 * h) for v in d])
    np.testing.assert_allclose(barrier_gap_force(d, d_hat, d_ext), fd, rtol=1e-5)


def test_extension_is_finite_monotone_and_c1():
    d_hat, d_ext = 1e-3, 1e-4
    d = np.linspace(-0.01, 2 * d_hat, 20001)
    g = barrier_gap_force(d, d_hat, d_ext)
    assert np.all(np.isfinite(g)) and np.all(g >= 0)
    assert np.all(np.diff(g) <= 0), "force must not grow with the gap"
    assert np.all(g[d >= d_hat] == 0)
    eps = 1e-10
    left, mid, right = barrier_gap_force(np.array([d_ext - eps, d_ext, d_ext + eps]), d_hat, d_ext)
    np.testing.assert_allclose(left, mid, rtol=1e-5)
    np.testing.assert_allclose((mid - left) / eps, (right - mid) / eps, rtol=1e-3)  # C1 at the join


def test_default_forces_are_tactile_scale():
    """A taxel pressed 0.5 to 1 mm into an object reads 0.1 to 5 N; the binary threshold sits near contact."""
    cfg = ContactConfig()
    f = barrier_force(np.array([-0.5e-3, -1e-3, 0.0, 0.5e-3]), cfg.d_hat, cfg.d_ext, cfg.kappa, cfg.default_area)
    assert 0.1 <= f[0] <= 5 and 0.1 <= f[1] <= 5 and f[1] > f[0]
    assert f[2] > cfg.binary_threshold > f[3]
