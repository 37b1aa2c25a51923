"""numba kernels of the coordinated-turn radar tracker of :mod:`sitl_formation.estimation.turn`.

The same equations as the numpy formulations there, written as loops over the 5-vectors and 5x5
covariances of ``x = [V, psi, omega, x, y]`` (indices ``JV, JPSI, JOMEGA, JX, JY`` of
:mod:`~sitl_formation.estimation.turn`, repeated here as literals so that this module needs nothing of its
numpy twin)::

    mean:     a = omega Ts / 2,  sinc(a) = sin(a) / a (1 - a^2/6 + a^4/120 near 0)
              psi' = psi + omega Ts,  x' = x + V Ts cos(psi + a) sinc(a),  y' = y + V Ts sin(psi + a) sinc(a)
    predict:  P^- = sym(F P F^T + Q),  F = d(mean)/dx
    update:   z = [x, y] + v,  S = P^-[pos, pos] + R (2x2, inverted in closed form),
              K = P^-[:, pos] S^-1,  x = x^- + K y,  P = sym((I - K H) P^- (I - K H)^T + K R K^T)

Entry points: :func:`bank_step` (the predict and update of every track of ``TurnTrackerBank.step``),
:func:`predict_turn` (the future along the estimated arc), :func:`ct_mean_jac` (one mean step and its
Jacobian, for the tests against numpy). Compiled with numpy's error model
(:data:`sitl_formation._jit.jit_numpy_errors`); nothing divides by ``V`` or ``omega``, so a target may
stand still or fly straight.

It imports numba (through :mod:`sitl_formation._jit`), the compiled angle wrap and the covariance prediction,
the speed flip and the drop count of :mod:`sitl_formation.estimation._ekf_kernels` (written for any size).
"""

from __future__ import annotations

import math

import numpy as np

from sitl_formation._jit import jit_numpy_errors as jit
from sitl_formation._state_kernels import wrap_angle
from sitl_formation.estimation._ekf_kernels import _cov_predict, _flip_negative_speed, count_stale

_NT = 5
_JV, _JPSI, _JOMEGA, _JX, _JY = 0, 1, 2, 3, 4
_SMALL_A = 1e-4
"""Below this ``|a|`` the sinc and its derivative are taken from their series (exact to rounding there)."""


@jit
def _sinc(a):  # type: ignore[no-untyped-def]
    """``(sin(a) / a, d/da sin(a) / a)``, by their Taylor series for ``|a| < 1e-4``."""
    if abs(a) < _SMALL_A:
        a2 = a * a
        return 1.0 - a2 / 6.0 + a2 * a2 / 120.0, -a / 3.0 + a * a2 / 30.0
    s, c = math.sin(a), math.cos(a)
    return s / a, (a * c - s) / (a * a)


@jit
def _mean_jac(x, ts, xn, f):  # type: ignore[no-untyped-def]
    """One coordinated-turn step of ``x`` (5,) into ``xn`` (heading wrapped) and its Jacobian into ``f`` (5, 5)."""
    v, psi, om = x[_JV], x[_JPSI], x[_JOMEGA]
    a = 0.5 * om * ts
    g, dg = _sinc(a)
    c, s = math.cos(psi + a), math.sin(psi + a)
    vt = v * ts
    f[:, :] = 0.0
    for i in range(_NT):
        f[i, i] = 1.0
    f[_JPSI, _JOMEGA] = ts
    f[_JX, _JV] = ts * c * g
    f[_JX, _JPSI] = -vt * s * g
    f[_JX, _JOMEGA] = vt * 0.5 * ts * (-s * g + c * dg)
    f[_JY, _JV] = ts * s * g
    f[_JY, _JPSI] = vt * c * g
    f[_JY, _JOMEGA] = vt * 0.5 * ts * (c * g + s * dg)
    xn[_JV] = v
    xn[_JPSI] = wrap_angle(psi + om * ts)
    xn[_JOMEGA] = om
    xn[_JX] = x[_JX] + vt * c * g
    xn[_JY] = x[_JY] + vt * s * g


@jit
def ct_mean_jac(x, ts):  # type: ignore[no-untyped-def]
    """``(mean step (5,), Jacobian (5, 5))`` of ``x`` (5,): :func:`turn.ct_step` and :func:`turn.ct_jacobian`."""
    xn = np.empty(_NT)
    f = np.empty((_NT, _NT))
    _mean_jac(x, ts, xn, f)
    return xn, f


@jit
def _update(x, p, zx, zy, r, work):  # type: ignore[no-untyped-def]
    """Joseph-form update of ``x`` (5,), ``p`` (5, 5) in place with the position ``[zx, zy]``; ``r`` (2, 2).

    Returns ``(nis, det S, ok)``; ``ok`` is False if ``S`` is singular (then nothing is changed).
    ``work`` (3, 5, 5) scratch.
    """
    s00 = p[_JX, _JX] + r[0, 0]
    s01 = p[_JX, _JY] + r[0, 1]
    s10 = p[_JY, _JX] + r[1, 0]
    s11 = p[_JY, _JY] + r[1, 1]
    det = s00 * s11 - s01 * s10
    if det == 0.0 or not math.isfinite(det):
        return math.nan, det, False
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    y0 = zx - x[_JX]
    y1 = zy - x[_JY]
    nis = y0 * (i00 * y0 + i01 * y1) + y1 * (i10 * y0 + i11 * y1)
    kmat = work[0]  # K (5, 2) in the first two columns
    for i in range(_NT):
        kmat[i, 0] = p[i, _JX] * i00 + p[i, _JY] * i10
        kmat[i, 1] = p[i, _JX] * i01 + p[i, _JY] * i11
    ikh = work[1]
    for i in range(_NT):
        for j in range(_NT):
            ikh[i, j] = 1.0 if i == j else 0.0
        ikh[i, _JX] -= kmat[i, 0]
        ikh[i, _JY] -= kmat[i, 1]
    ip = work[2]
    for i in range(_NT):
        for j in range(_NT):
            s = 0.0
            for k in range(_NT):
                s += ikh[i, k] * p[k, j]
            ip[i, j] = s
    for i in range(_NT):
        x[i] += kmat[i, 0] * y0 + kmat[i, 1] * y1
    x[_JPSI] = wrap_angle(x[_JPSI])
    for i in range(_NT):
        kr0 = kmat[i, 0] * r[0, 0] + kmat[i, 1] * r[1, 0]
        kr1 = kmat[i, 0] * r[0, 1] + kmat[i, 1] * r[1, 1]
        for j in range(_NT):
            s = 0.0
            for k in range(_NT):
                s += ip[i, k] * ikh[j, k]
            p[i, j] = s + kr0 * kmat[j, 0] + kr1 * kmat[j, 1]
    for i in range(_NT):
        for j in range(i + 1, _NT):
            m = 0.5 * (p[i, j] + p[j, i])
            p[i, j] = m
            p[j, i] = m
    return nis, det, True


@jit
def bank_step(ids, x, p, t_meas, meas_ids, z, t_s, ts, q, r, drop_s, found, nis):  # type: ignore[no-untyped-def]
    """Steps 1, 2 and the drop test of ``TurnTrackerBank.step`` on all M tracks at once, in place.

    ``ids`` (M,) ascending, ``x`` (M, 5), ``p`` (M, 5, 5), ``t_meas`` (M,): the tracks; ``meas_ids``
    (K,) distinct, ``z`` (K, 2): the radar returns at ``t_s``. Every track is predicted one sample,
    every track measured now is updated, flipped if its speed went negative and stamped ``t_meas = t_s``;
    ``found`` (K,) says which returns belong to a track and ``nis`` (K,) gets their NIS (NaN for the
    others). Returns the number of tracks with ``t_s - t_meas >= drop_s``, or -1 if some ``S`` was singular.
    """
    m = x.shape[0]
    f = np.empty((_NT, _NT))
    xn = np.empty(_NT)
    work = np.empty((3, _NT, _NT))
    for i in range(m):
        _mean_jac(x[i], ts, xn, f)
        x[i, :] = xn
        _cov_predict(f, p[i], q, p[i], work)
    for j in range(meas_ids.shape[0]):
        nis[j] = math.nan
        i = np.searchsorted(ids, meas_ids[j])
        found[j] = i < m and ids[i] == meas_ids[j]
        if not found[j]:
            continue
        nis[j], _, ok = _update(x[i], p[i], z[j, 0], z[j, 1], r, work)
        if not ok:
            return -1
        _flip_negative_speed(x[i], p[i])
        t_meas[i] = t_s
    return count_stale(t_meas, t_s, drop_s)


@jit
def predict_turn(x, n_steps, ts):  # type: ignore[no-untyped-def]
    """``turn.predict_turn`` of a batch ``x`` (M, 5): states ``[V, psi, x, y]`` (M, n_steps + 1, 4).

    Constant ``V`` and ``omega``: ``psi_k = psi + omega k Ts`` (wrapped) and, with ``a_k = omega k Ts / 2``,
    the position ``p_k = p_0 + V k Ts [cos(psi + a_k), sin(psi + a_k)] sinc(a_k)`` (the exact arc).
    """
    m = x.shape[0]
    out = np.empty((m, n_steps + 1, 4))
    for i in range(m):
        v, psi, om = x[i, _JV], x[i, _JPSI], x[i, _JOMEGA]
        for k in range(n_steps + 1):
            tk = ts * float(k)
            a = 0.5 * om * tk
            g, _ = _sinc(a)
            out[i, k, 0] = v
            out[i, k, 1] = wrap_angle(psi + om * tk)
            out[i, k, 2] = x[i, _JX] + v * tk * math.cos(psi + a) * g
            out[i, k, 3] = x[i, _JY] + v * tk * math.sin(psi + a) * g
    return out
