"""The bottom of the package: the state vector's named indices, the array type aliases and the angle wrap.

Every numerics module (model, sensors, estimation, guidance, control, vehicle) and everything above them
take these names from here, so that each exists once: ``x = [V, psi, x, y]`` (indices :data:`IV`,
:data:`IPSI`, :data:`IX`, :data:`IY`; speed m/s, heading rad clockwise from north, position m north and
east), ``u = [u1, u2]`` (:data:`IU1`, :data:`IU2`; forward and lateral acceleration, m/s^2), and headings
wrapped to (-pi, pi] by :func:`wrap_angles` (its numba twin is :func:`sitl_formation._state_kernels.wrap_angle`,
checked against it bit for bit in the tests). This module imports numpy only: nothing of ``sitl_formation``,
so that everything can import it without a cycle.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
"""A float64 array (shapes are given where it is used)."""
IntArray = NDArray[np.int64]
"""An int64 array (sysids, indices)."""

IV, IPSI, IX, IY = 0, 1, 2, 3
"""Indices of the state vector ``x = [V, psi, x, y]``."""
IU1, IU2 = 0, 1
"""Indices of the input vector ``u = [u1, u2]``."""
NX, NU = 4, 2
"""Sizes of the state and input vectors."""

STRAIGHT_RATE_RAD_S = 1e-12
"""Below this turn rate a path segment is flown as a straight line (by the guidance and its kernel alike)."""


def wrap_angles(a: ArrayLike) -> FloatArray:
    """Angles ``a`` (rad, any shape) wrapped elementwise to (-pi, pi]: ``pi - mod(pi - a, 2 pi)``."""
    out: FloatArray = np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2.0 * np.pi)
    return out


def wrap_angle(a: float) -> float:
    """One angle ``a`` (rad) wrapped to (-pi, pi], as a float (:func:`wrap_angles` of a scalar)."""
    return float(wrap_angles(a))
