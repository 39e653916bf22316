"""Real-sensor model: range, resolution, 20 Hz zero-order hold, noise, dead and stuck taxels."""

from __future__ import annotations

import numpy as np
import pytest

from fbi_data.contact import SensorModelConfig, apply_sensor_model
from fbi_data.contact.sensor_model import resample_zero_order_hold


def test_zero_order_hold_from_control_rate():
    times, frames = resample_zero_order_hold(26, source_rate_hz=25.0, target_rate_hz=20.0)  # 1 s of trajectory
    np.testing.assert_allclose(times, np.arange(21) / 20.0)
    # sample s at s/20 s holds frame floor(s * 25 / 20)
    np.testing.assert_array_equal(frames, np.floor(np.arange(21) * 1.25 + 1e-9).astype(int))
    _, up = resample_zero_order_hold(5, source_rate_hz=10.0, target_rate_hz=20.0)
    np.testing.assert_array_equal(up, [0, 0, 1, 1, 2, 2, 3, 3, 4])


def test_clamp_and_quantise_without_noise():
    force = np.array([[-0.3, 0.04, 0.06, 0.149, 0.151, 2.345, 4.97, 7.0]])
    out = apply_sensor_model(force, 20.0, SensorModelConfig(noise_std=0.0))
    np.testing.assert_allclose(out.force[0], [0.0, 0.0, 0.1, 0.1, 0.2, 2.3, 5.0, 5.0], atol=1e-6)
    assert out.time.tolist() == [0.0] and not out.dead.any() and not out.stuck.any()


def test_noise_statistics_and_seed():
    force = np.full((400, 50), 2.0)
    cfg = SensorModelConfig(noise_std=0.2, seed=7)
    a = apply_sensor_model(force, 20.0, cfg)
    b = apply_sensor_model(force, 20.0, cfg)
    c = apply_sensor_model(force, 20.0, SensorModelConfig(noise_std=0.2, seed=8))
    np.testing.assert_array_equal(a.force, b.force)
    assert not np.array_equal(a.force, c.force)
    assert abs(a.force.mean() - 2.0) < 0.01 and 0.18 < a.force.std() < 0.23
    steps = a.force / 0.1
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-4)  # on the 0.1 N grid


def test_dead_and_stuck_taxels():
    rng = np.random.default_rng(0)
    force = rng.uniform(0.0, 5.0, size=(100, 200))
    out = apply_sensor_model(force, 25.0, SensorModelConfig(noise_std=0.0, dead_fraction=0.1, stuck_fraction=0.05, seed=3))
    assert out.dead.sum() == 20 and out.stuck.sum() == 10 and not (out.dead & out.stuck).any()
    assert np.all(out.force[:, out.dead] == 0)
    stuck = out.force[:, out.stuck]
    assert np.all(stuck == stuck[0]) and np.all((stuck[0] >= 0) & (stuck[0] <= 5.0))
    healthy = ~(out.dead | out.stuck)
    np.testing.assert_allclose(out.force[:, healthy], np.round(force[out.source_frame][:, healthy] / 0.1) * 0.1, atol=1e-5)
    assert len(out.time) == int(np.floor(99 / 25 * 20 + 1e-9)) + 1


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="SensorModelConfig.resolution"):
        SensorModelConfig(resolution=0.0)
    with pytest.raises(ValueError, match="dead_fraction"):
        SensorModelConfig(dead_fraction=0.7, stuck_fraction=0.5)
