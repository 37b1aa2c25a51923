"""The 2-D point-mass UAV model of the paper, eq. (1)-(2).

Frames and signs (used everywhere in the package)
-------------------------------------------------
The local frame is the horizontal part of a local NED frame: ``x`` points north,
``y`` points east, both in metres from the scenario's home. The heading ``psi``
is measured from north towards east (clockwise seen from above), in radians, so
``psi = 0`` flies north and ``psi = pi/2`` flies east; it is exactly the yaw of
MAVLink's ATTITUDE message. ``V`` is the speed along the heading (m/s).

State and input
---------------
``x = [V, psi, x, y]`` (indices :data:`IV`, :data:`IPSI`, :data:`IX`, :data:`IY`)
and ``u = [u1, u2]``: forward acceleration and lateral acceleration (m/s^2,
lateral positive to the right, so a positive ``u2`` turns right and raises psi).

Continuous model, eq. (1) without the noise::

    f_c(x, u) = [u1, u2 / V, V cos(psi), V sin(psi)]

Euler design model, eq. (2): ``f_d(x, u, Ts) = x + Ts f_c(x, u)``. The plant
integrates ``f_c`` with RK4 and adds the process noise ``w(t)``, held constant
over each sample, so that ``w_k = Ts w(t)`` as eq. (2) defines it.

:func:`plant_step` and :func:`rollout`, which run every tick, do their arithmetic
in the numba kernels of :mod:`sitl_formation.plant._model_kernels` (RK4 of :func:`f_c`
as :func:`rk4_step` does it, and :func:`f_d` iterated, on scalars). They import it
when first called, so that importing this module (the scenario, the ground
station) does not load numba. The state's indices, the array type and the angle
wrap are :mod:`sitl_formation.state`'s (re-exported here). This module imports
only :mod:`.state` and :mod:`._jit`: nothing that does I/O, and no other numerics.
"""

from __future__ import annotations

import numpy as np

from sitl_formation._jit import kernel_array
from sitl_formation.state import IPSI, IU1, IU2, IV, IX, IY, NU, NX, FloatArray, wrap_angle

__all__ = [
    "IPSI",
    "IU1",
    "IU2",
    "IV",
    "IX",
    "IY",
    "NU",
    "NX",
    "FloatArray",
    "f_c",
    "f_d",
    "jac_f_d",
    "plant_step",
    "rk4_step",
    "rollout",
    "wrap_angle",
]


def f_c(x: FloatArray, u: FloatArray) -> FloatArray:
    """Continuous point-mass dynamics ``x_dot = f_c(x, u)`` of eq. (1), shape (4,)."""
    v, psi = x[IV], x[IPSI]
    return np.array([u[IU1], u[IU2] / v, v * np.cos(psi), v * np.sin(psi)])


def f_d(x: FloatArray, u: FloatArray, ts: float) -> FloatArray:
    """Euler design model ``x_{k+1} = x_k + Ts f_c(x_k, u_k)`` of eq. (2)."""
    return x + ts * f_c(x, u)


def jac_f_d(x: FloatArray, u: FloatArray, ts: float) -> tuple[FloatArray, FloatArray]:
    """Jacobians ``(A, B) = (df_d/dx, df_d/du)`` of eq. (2), shapes (4, 4) and (4, 2)."""
    v, psi = x[IV], x[IPSI]
    c, s = np.cos(psi), np.sin(psi)
    a = np.eye(NX)
    a[IPSI, IV] = -ts * u[IU2] / (v * v)
    a[IX, IV] = ts * c
    a[IX, IPSI] = -ts * v * s
    a[IY, IV] = ts * s
    a[IY, IPSI] = ts * v * c
    b = np.zeros((NX, NU))
    b[IV, IU1] = ts
    b[IPSI, IU2] = ts / v
    return a, b


def rollout(x0: FloatArray, u: FloatArray, ts: float) -> FloatArray:
    """States ``x_0..x_N`` of the design model f_d under inputs ``u`` (N, 2); shape (N+1, 4).

    Each component is ``x0`` plus the running sum of its increments ``Ts u1``,
    ``Ts u2 / V_k``, ``Ts V_k cos psi_k``, ``Ts V_k sin psi_k`` (the kernel
    :func:`sitl_formation.plant._model_kernels.rollout`); equal to iterating
    :func:`f_d` up to rounding.
    """
    from sitl_formation.plant import _model_kernels as mk

    x0a = kernel_array(x0)
    ua = kernel_array(u)
    if x0a.shape != (NX,) or ua.ndim != 2 or ua.shape[1] != NU:
        raise ValueError(f"x0 must have shape (4,) and u (N, 2), got {x0a.shape}, {ua.shape}")
    xs: FloatArray = mk.rollout(x0a, ua, float(ts))
    return xs


def rk4_step(x: FloatArray, u: FloatArray, dt: float, w: FloatArray | None = None) -> FloatArray:
    """One RK4 step of ``x_dot = f_c(x, u) + w`` with ``u`` and ``w`` held over ``dt``."""
    w_ = np.zeros(NX) if w is None else w

    def rhs(xx: FloatArray) -> FloatArray:
        return f_c(xx, u) + w_

    k1 = rhs(x)
    k2 = rhs(x + 0.5 * dt * k1)
    k3 = rhs(x + 0.5 * dt * k2)
    k4 = rhs(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def plant_step(
    x: FloatArray,
    u: FloatArray,
    ts: float,
    w_std: FloatArray,
    rng: np.random.Generator,
    substeps: int = 4,
) -> FloatArray:
    """Advance the true plant one sample ``ts`` under a held input ``u``.

    ``w(t)`` of eq. (1) is white noise held over the sample, drawn per component
    with standard deviation ``w_std`` = [m/s^2, rad/s, m/s, m/s]; ``f_c`` is
    integrated with ``substeps`` RK4 steps. The result's heading is wrapped to
    (-pi, pi].
    """
    from sitl_formation.plant import _model_kernels as mk

    w = kernel_array(w_std * rng.standard_normal(NX))
    xa = kernel_array(x)
    ua = kernel_array(u)
    if xa.shape != (NX,) or ua.shape != (NU,) or w.shape != (NX,):
        raise ValueError(f"x, u and w_std must have shapes (4,), (2,), (4,), got {xa.shape}, {ua.shape}, {w.shape}")
    xn: FloatArray = mk.plant_step(xa, ua, ts / substeps, w, int(substeps))
    return xn
