"""numba kernels of the point-mass model (:mod:`sitl_formation.plant.model`): the plant and the rollout.

:func:`rk4` is :func:`sitl_formation.plant.model.rk4_step` operation for operation
(``x + (0.5 dt) k1``, ``((k1 + 2 k2) + 2 k3) + k4``) on scalars instead of
4-vectors, so that one call replaces the dozens of tiny numpy operations of an
RK4 step; :func:`rollout_into` iterates the Euler model keeping each component as
``x0`` plus a running sum of its increments (the solver's rollout too). State ``x = [V, psi, x, y]``,
input ``u = [u1, u2]``, eq. (1)::

    f_c(x, u) = [u1, u2 / V, V cos(psi), V sin(psi)]

``model.plant_step`` and ``model.rollout`` call these; the kernels used in the
own-state EKF (:mod:`sitl_formation.estimation._ekf_kernels`) share :func:`rk4`. Imports
numba (through :mod:`._jit`), :mod:`.state` and :mod:`._state_kernels` only: not
:mod:`.model`, which imports this module lazily.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_formation._jit import jit_numpy_errors as jit
from sitl_formation._state_kernels import wrap_angle
from sitl_formation.state import IPSI, IU1, IU2, IV, IX, IY, NX


@jit
def _rhs(v, psi, u1, u2, w0, w1, w2, w3):  # type: ignore[no-untyped-def]
    """``f_c(x, u) + w`` of eq. (1) at ``x = [v, psi, ., .]``, as 4 scalars."""
    return u1 + w0, u2 / v + w1, v * math.cos(psi) + w2, v * math.sin(psi) + w3


@jit
def rk4(v, psi, px, py, u1, u2, dt, w0, w1, w2, w3):  # type: ignore[no-untyped-def]
    """One RK4 step of ``x_dot = f_c(x, u) + w``, ``u`` and ``w`` held over ``dt``; 4 scalars."""
    h = 0.5 * dt
    a0, a1, a2, a3 = _rhs(v, psi, u1, u2, w0, w1, w2, w3)
    b0, b1, b2, b3 = _rhs(v + h * a0, psi + h * a1, u1, u2, w0, w1, w2, w3)
    c0, c1, c2, c3 = _rhs(v + h * b0, psi + h * b1, u1, u2, w0, w1, w2, w3)
    d0, d1, d2, d3 = _rhs(v + dt * c0, psi + dt * c1, u1, u2, w0, w1, w2, w3)
    s = dt / 6.0
    return (
        v + s * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
        psi + s * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
        px + s * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
        py + s * (a3 + 2.0 * b3 + 2.0 * c3 + d3),
    )


@jit
def plant_step(x, u, h, w, substeps):  # type: ignore[no-untyped-def]
    """``substeps`` RK4 steps of length ``h`` from ``x`` (4,) under ``u`` (2,) and noise ``w`` (4,).

    Returns the new state (4,), its heading wrapped to (-pi, pi] (``model.plant_step``).
    """
    v, psi, px, py = x[IV], x[IPSI], x[IX], x[IY]
    for _ in range(substeps):
        v, psi, px, py = rk4(v, psi, px, py, u[IU1], u[IU2], h, w[0], w[1], w[2], w[3])
    out = np.empty(NX)
    out[IV] = v
    out[IPSI] = wrap_angle(psi)
    out[IX] = px
    out[IY] = py
    return out


V_FLOOR = 1e-3
"""A speed below this (m/s) is taken as this in a rollout (``u2 / V`` stays finite), and the rollout flagged."""


@jit
def rollout_into(x0, u, ts, xs):  # type: ignore[no-untyped-def]
    """States (N+1, 4) of the Euler design model f_d (eq. (2)) from ``x0`` (4,) under ``u`` (N, 2), into ``xs``.

    Each component is ``x0`` plus the running sum of its increments ``Ts u1``, ``Ts u2 / V_k``,
    ``Ts V_k cos psi_k``, ``Ts V_k sin psi_k``. Returns False when some ``V_k`` (k < N) was below
    :data:`V_FLOOR` (its increments then use ``V_FLOOR``): the solver rejects such a rollout. The one
    rollout of the package: the plant's, the peers' predictions and the solver's.
    """
    n = u.shape[0]
    v0, psi0, px0, py0 = x0[IV], x0[IPSI], x0[IX], x0[IY]
    xs[0, IV], xs[0, IPSI], xs[0, IX], xs[0, IY] = v0, psi0, px0, py0
    v, psi = v0, psi0
    sv = 0.0
    spsi = 0.0
    sx = 0.0
    sy = 0.0
    ok = True
    for k in range(n):
        if v < V_FLOOR:
            ok = False
            v = V_FLOOR
        sv += ts * u[k, IU1]
        spsi += ts * u[k, IU2] / v
        sx += ts * v * math.cos(psi)
        sy += ts * v * math.sin(psi)
        v = v0 + sv
        psi = psi0 + spsi
        xs[k + 1, IV] = v
        xs[k + 1, IPSI] = psi
        xs[k + 1, IX] = px0 + sx
        xs[k + 1, IY] = py0 + sy
    return ok


@jit
def rollout(x0, u, ts):  # type: ignore[no-untyped-def]
    """:func:`rollout_into` a new array (N+1, 4)."""
    xs = np.empty((u.shape[0] + 1, NX))
    rollout_into(x0, u, ts, xs)
    return xs


@jit
def predict_plans(x0s, plans, lengths, ages, horizon, ts):  # type: ignore[no-untyped-def]
    """``guidance.predict_from_plan`` of M peers in one call: states (M, horizon + 1, 4).

    Peer ``i``: estimate ``x0s[i]`` (4,), plan ``plans[i, :lengths[i]]`` (its last input held past its end,
    zero if it has none), ``ages[i]`` samples old. Row by row the same arithmetic as :func:`rollout`
    on the held inputs, from which the first ``ages[i]`` states are dropped.
    """
    m = x0s.shape[0]
    out = np.empty((m, horizon + 1, NX))
    for i in range(m):
        age = ages[i]
        n = lengths[i]
        held = np.zeros((age + horizon, 2))
        for k in range(age + horizon):
            if n > 0:
                j = k if k < n else n - 1
                held[k, IU1] = plans[i, j, IU1]
                held[k, IU2] = plans[i, j, IU2]
        xs = np.empty((age + horizon + 1, NX))
        rollout_into(x0s[i], held, ts, xs)
        out[i] = xs[age:]
    return out
