"""Sensor models: noise statistics, range limit, shapes, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sitl_formation.plant.model import IPSI, IV, IX, IY
from sitl_formation.plant.sensors import (
    OwnSensorNoise,
    RadarConfig,
    own_measurement,
    own_measurement_cov,
    own_measurement_matrix,
    radar_measurement_cov,
    radar_measurement_matrix,
    radar_measurements,
)

N_DRAWS = 20_000
# The sample std of N Gaussian draws has a relative std of 1/sqrt(2N) = 0.5 %;
# 3 % is six of those, so only a wrong noise level fails.
STD_RTOL = 0.03


def test_own_measurement_noise_statistics() -> None:
    rng = np.random.default_rng(1)
    noise = OwnSensorNoise(gps_std_m=5.0, speed_std_mps=0.5, heading_std_rad=0.02)
    x = np.array([20.0, 0.3, 100.0, -50.0])
    z = np.array([own_measurement(x, noise, rng) for _ in range(N_DRAWS)])
    assert z.shape == (N_DRAWS, 4)
    err = z - x
    expected = np.array([0.5, 0.02, 5.0, 5.0])
    np.testing.assert_allclose(err.std(axis=0), expected, rtol=STD_RTOL)
    assert np.all(np.abs(err.mean(axis=0)) < 5.0 * expected / np.sqrt(N_DRAWS))
    corr = np.corrcoef(err.T)
    assert np.all(np.abs(corr - np.eye(4)) < 0.05)


def test_own_measurement_heading_wraps_and_keeps_its_noise() -> None:
    rng = np.random.default_rng(2)
    noise = OwnSensorNoise(heading_std_rad=0.05)
    x = np.array([20.0, np.pi - 0.01, 0.0, 0.0])
    z = np.array([own_measurement(x, noise, rng) for _ in range(N_DRAWS)])
    assert np.all(z[:, IPSI] <= np.pi) and np.all(z[:, IPSI] > -np.pi)
    assert np.any(z[:, IPSI] < 0.0), "some draws cross the seam"
    d = np.angle(np.exp(1j * (z[:, IPSI] - x[IPSI])))
    assert d.std() == pytest.approx(0.05, rel=STD_RTOL)


def test_own_measurement_cov_and_matrix() -> None:
    noise = OwnSensorNoise(gps_std_m=4.0, speed_std_mps=0.3, heading_std_rad=0.01)
    np.testing.assert_array_equal(own_measurement_cov(noise), np.diag([0.09, 0.0001, 16.0, 16.0]))
    np.testing.assert_array_equal(own_measurement_matrix(), np.eye(4))
    assert OwnSensorNoise().std()[[IV, IPSI, IX, IY]].tolist() == [0.5, 0.02, 5.0, 5.0]


def test_own_measurement_is_reproducible_from_the_seed() -> None:
    x = np.array([20.0, 0.3, 1.0, 2.0])
    a = own_measurement(x, OwnSensorNoise(), np.random.default_rng(7))
    b = own_measurement(x, OwnSensorNoise(), np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)


def test_radar_noise_statistics_over_many_targets() -> None:
    rng = np.random.default_rng(3)
    cfg = RadarConfig(std_m=10.0, range_m=1500.0)
    m = 50
    ids = np.arange(2, 2 + m, dtype=np.int64)
    pos = rng.uniform(-1000.0, 1000.0, size=(m, 2))
    errs = []
    for _ in range(N_DRAWS // m * 4):
        got_ids, z = radar_measurements(np.zeros(2), ids, pos, cfg, rng)
        np.testing.assert_array_equal(got_ids, ids)  # all within 1414 m
        errs.append(z - pos)
    e = np.concatenate(errs)
    np.testing.assert_allclose(e.std(axis=0), [10.0, 10.0], rtol=STD_RTOL)
    assert np.all(np.abs(e.mean(axis=0)) < 5.0 * 10.0 / np.sqrt(e.shape[0]))
    assert abs(np.corrcoef(e.T)[0, 1]) < 0.02


def test_radar_range_limit_is_inclusive_and_relative_to_the_observer() -> None:
    rng = np.random.default_rng(4)
    cfg = RadarConfig(std_m=1.0, range_m=1500.0)
    own = np.array([100.0, -200.0])
    offsets = np.array([[1500.0, 0.0], [0.0, -1500.0], [1500.01, 0.0], [900.0, 1200.0], [1000.0, 1200.0], [0.0, 0.0]])
    ids = np.array([5, 6, 7, 8, 9, 10], dtype=np.int64)
    got, z = radar_measurements(own, ids, own + offsets, cfg, rng)
    np.testing.assert_array_equal(got, [5, 6, 8, 10])
    assert z.shape == (4, 2)
    assert np.all(np.abs(z - (own + offsets)[[0, 1, 3, 5]]) < 6.0)


def test_radar_shapes_and_empty_returns() -> None:
    rng = np.random.default_rng(5)
    cfg = RadarConfig()
    got, z = radar_measurements(
        np.zeros(2), np.array([2, 3], dtype=np.int64), np.array([[5000.0, 0.0], [0.0, 9000.0]]), cfg, rng
    )
    assert got.shape == (0,) and got.dtype == np.int64 and z.shape == (0, 2)
    got, z = radar_measurements(np.zeros(2), np.empty(0, dtype=np.int64), np.empty((0, 2)), cfg, rng)
    assert got.shape == (0,) and z.shape == (0, 2)
    h = radar_measurement_matrix()
    np.testing.assert_array_equal(h @ np.array([1.0, 2.0, 3.0, 4.0]), [3.0, 4.0])
    np.testing.assert_array_equal(radar_measurement_cov(RadarConfig(std_m=3.0)), 9.0 * np.eye(2))


def test_radar_rejects_bad_shapes() -> None:
    rng = np.random.default_rng(6)
    cfg = RadarConfig()
    with pytest.raises(ValueError, match="own_pos"):
        radar_measurements(np.zeros(3), np.array([1]), np.zeros((1, 2)), cfg, rng)
    with pytest.raises(ValueError, match="target_pos"):
        radar_measurements(np.zeros(2), np.array([1, 2]), np.zeros((1, 2)), cfg, rng)
    with pytest.raises(ValueError, match="target_ids"):
        radar_measurements(np.zeros(2), np.array([1.5]), np.zeros((1, 2)), cfg, rng)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"std_m": 0.0}, "std_m"),
        ({"std_m": -1.0}, "std_m"),
        ({"std_m": float("nan")}, "std_m"),
        ({"range_m": 0.0}, "range_m"),
        ({"range_m": float("inf")}, "range_m"),
    ],
)
def test_radar_config_validation_names_the_field(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(ValueError, match=f"RadarConfig.{field}"):
        RadarConfig(**kwargs)


@pytest.mark.parametrize("field", ["gps_std_m", "speed_std_mps", "heading_std_rad"])
@pytest.mark.parametrize("value", [0.0, -0.1, float("nan"), True])
def test_own_noise_validation_names_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"OwnSensorNoise.{field}"):
        OwnSensorNoise(**{field: value})


def test_configs_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        RadarConfig().std_m = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        OwnSensorNoise().gps_std_m = 1.0  # type: ignore[misc]
