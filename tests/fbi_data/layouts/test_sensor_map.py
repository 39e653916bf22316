import numpy as np
import pytest

from fbi_data.layouts.sensor_map import build_sensor_map


@pytest.fixture(scope="module")
def smap(sensor_148, shadow_456):
    return build_sensor_map(sensor_148, shadow_456)


def test_shapes_and_rows_sum_to_one(smap):
    assert smap.forward.shape == (456, 148) and smap.backward.shape == (148, 456)
    np.testing.assert_allclose(smap.forward.sum(1), 1.0, atol=1e-12)
    assert np.all(smap.forward >= 0)


def test_constant_field_maps_to_constant(smap):
    np.testing.assert_allclose(smap.sensors_to_keypoints(np.full(148, 2.5)), 2.5, atol=1e-12)
    np.testing.assert_allclose(smap.keypoints_to_sensors(np.full(456, 2.5)), 2.5, atol=1e-9)


def test_linear_field_reproduced_inside_each_region(smap, sensor_148, shadow_456):
    a, b, c = 0.3, 40.0, -25.0
    sensors = a + b * sensor_148.kp_uv[:, 0] + c * sensor_148.kp_uv[:, 1]
    kp = smap.sensors_to_keypoints(sensors)
    checked = 0
    for r in np.unique(shadow_456.kp_region):
        suv = sensor_148.kp_uv[sensor_148.kp_region == r]
        sel = np.flatnonzero(shadow_456.kp_region == r)
        kuv = shadow_456.kp_uv[sel]
        lo, hi = suv.min(0), suv.max(0)
        # inside the sensor grid along every axis on which the sensors spread
        inside = np.all(((kuv >= lo - 1e-9) & (kuv <= hi + 1e-9)) | (hi - lo < 1e-9), axis=1)
        flat = hi - lo < 1e-9  # single sensor column/row: the field must be linear in the other axis only
        coef = np.array([b, c]) * ~flat
        expected = a + (kuv[inside] * coef).sum(1) + (np.array([b, c]) * flat * lo).sum()
        np.testing.assert_allclose(kp[sel[inside]], expected, atol=1e-9)
        checked += inside.sum()
    assert checked > 150


def test_round_trip_recovers_sensor_readings(smap):
    rng = np.random.default_rng(0)
    s = rng.uniform(0, 5, size=(3, 148))  # batched (T, S)
    np.testing.assert_allclose(smap.keypoints_to_sensors(smap.sensors_to_keypoints(s)), s, atol=1e-8)


def test_layouts_of_different_hands_refuse(sensor_148):
    from fbi_data.layouts.format import load_layout

    with pytest.raises(ValueError, match="different hands"):
        build_sensor_map(sensor_148, load_layout("allegro_558"))
