"""Sensor models: each vehicle's own GPS / speed / heading, and a position-only radar.

Both sensors are linear in the state ``x = [V, psi, x, y]`` of :mod:`sitl_formation.plant.model`
(eq. (2): ``z_k = H x_k + v_k``), so each comes with its measurement matrix and its
noise covariance ``R`` for the EKF of :mod:`sitl_formation.estimation.ekf`.

Frames and units are those of :mod:`sitl_formation.plant.model`: ``x`` north and ``y`` east
in metres, ``psi`` clockwise from north in radians, ``V`` in m/s. The paper
(Sec. V) quotes the GPS accuracy as 5 m and the radar's as 10 m; those are the defaults,
read as the standard deviation per horizontal axis.

Own sensors (the paper's "each UAV can measure its own velocity, heading angle and
position")::

    z = [V, psi, x, y] + v,   v ~ N(0, diag(speed_std^2, heading_std^2, gps_std^2, gps_std^2))
    H_own = I_4, heading wrapped to (-pi, pi]

Radar ("the capability of the sensor is restricted to the position detection")::

    z = [x, y] + v,   v ~ N(0, std^2 I_2),   H_radar = [[0, 0, 1, 0], [0, 0, 0, 1]]

for every other vehicle whose true range is ``<= range_m``. ``z`` is the target's
position in the local frame: the radar's relative measurement is taken as already
referenced to the local frame, with the observer's own position error not modelled.

Pure functions: randomness only through the ``np.random.Generator`` passed in; no I/O,
no clock.

It imports numpy and :mod:`.state` only; the random generator is passed in, and nothing here does I/O or reads
a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl_formation.state import IPSI, IX, IY, NX, FloatArray, IntArray, wrap_angle


def _check_positive(owner: str, name: str, value: object) -> None:
    """Raise ValueError naming ``owner.name`` unless ``value`` is a finite real > 0."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float, np.integer, np.floating))
        or not (math.isfinite(float(value)) and float(value) > 0.0)
    ):
        raise ValueError(f"{owner}.{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class OwnSensorNoise:
    """Noise of a vehicle's own sensors, standard deviations (1 sigma).

    ``gps_std_m``: GPS position, per axis (north and east), metres.
    ``speed_std_mps``: speed ``V``, m/s. ``heading_std_rad``: heading ``psi``, radians.
    All must be finite and > 0 (the EKF needs a positive-definite ``R``).
    """

    gps_std_m: float = 5.0
    speed_std_mps: float = 0.5
    heading_std_rad: float = 0.02

    def __post_init__(self) -> None:
        for name in ("gps_std_m", "speed_std_mps", "heading_std_rad"):
            _check_positive("OwnSensorNoise", name, getattr(self, name))

    def std(self) -> FloatArray:
        """Standard deviations in state order ``[V, psi, x, y]``, shape (4,)."""
        return np.array([self.speed_std_mps, self.heading_std_rad, self.gps_std_m, self.gps_std_m])


@dataclass(frozen=True)
class RadarConfig:
    """A position-only radar.

    ``std_m``: position noise, standard deviation per axis (north and east), metres.
    ``range_m``: detection range, metres; a target is seen iff its true range is
    ``<= range_m``. Both must be finite and > 0.
    """

    std_m: float = 10.0
    range_m: float = 1500.0

    def __post_init__(self) -> None:
        for name in ("std_m", "range_m"):
            _check_positive("RadarConfig", name, getattr(self, name))


def own_measurement_matrix() -> FloatArray:
    """``H_own = I_4``: the own sensors measure the whole state, shape (4, 4)."""
    return np.eye(NX)


def own_measurement_cov(noise: OwnSensorNoise) -> FloatArray:
    """``R_own = diag(speed_std^2, heading_std^2, gps_std^2, gps_std^2)``, shape (4, 4)."""
    return np.diag(noise.std() ** 2)


def own_measurement(x_true: FloatArray, noise: OwnSensorNoise, rng: np.random.Generator) -> FloatArray:
    """One reading of the own sensors: ``z = x_true + v``, shape (4,) = [V, psi, x, y].

    ``v`` is drawn as ``noise.std() * rng.standard_normal(4)`` (one draw of 4 values);
    the measured heading is wrapped to (-pi, pi].
    """
    x = np.asarray(x_true, dtype=np.float64)
    if x.shape != (NX,):
        raise ValueError(f"x_true must have shape (4,), got {x.shape}")
    z = x + noise.std() * rng.standard_normal(NX)
    z[IPSI] = wrap_angle(float(z[IPSI]))
    return z


def radar_measurement_matrix() -> FloatArray:
    """``H_radar = [[0, 0, 1, 0], [0, 0, 0, 1]]``: position only, shape (2, 4)."""
    h = np.zeros((2, NX))
    h[0, IX] = 1.0
    h[1, IY] = 1.0
    return h


def radar_measurement_cov(config: RadarConfig) -> FloatArray:
    """``R_radar = std_m^2 I_2`` (m^2), shape (2, 2)."""
    return (config.std_m**2) * np.eye(2)


def radar_measurements(
    own_pos: FloatArray,
    target_ids: IntArray,
    target_pos: FloatArray,
    config: RadarConfig,
    rng: np.random.Generator,
) -> tuple[IntArray, FloatArray]:
    """Radar returns of the targets in range: ``(ids_in_range (K,), z (K, 2))``.

    ``own_pos`` (2,) is the observer's true position and ``target_pos`` (M, 2) the
    targets' true positions ``[x, y]`` (north, east, metres) with ids ``target_ids``
    (M,); the caller leaves the observer itself out. A target is returned iff
    ``|target_pos - own_pos| <= config.range_m``; its reading is
    ``z = target_pos + std_m * n`` with ``n ~ N(0, I_2)`` per axis, drawn as one
    ``rng.standard_normal((K, 2))`` for the K targets in range (input order kept).
    """
    own = np.asarray(own_pos, dtype=np.float64)
    ids = np.asarray(target_ids)
    pos = np.asarray(target_pos, dtype=np.float64)
    if own.shape != (2,):
        raise ValueError(f"own_pos must have shape (2,), got {own.shape}")
    if ids.ndim != 1 or ids.dtype.kind not in "iu":  # np.issubdtype(ids.dtype, np.integer), cheaper
        raise ValueError(f"target_ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
    if pos.shape != (ids.shape[0], 2):
        raise ValueError(f"target_pos must have shape ({ids.shape[0]}, 2), got {pos.shape}")
    d = pos - own
    in_range = np.hypot(d[:, 0], d[:, 1]) <= config.range_m
    seen = pos[in_range]
    z = seen + config.std_m * rng.standard_normal(seen.shape)
    return ids[in_range].astype(np.int64), z
